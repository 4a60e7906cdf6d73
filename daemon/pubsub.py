"""Topics and subscribers. The tick publishes nothing itself: each subscription has its own task on the event loop
that takes the newest sample at the rate the client asked for.

Subscriptions of one rate wake together on a shared time grid, and a topic's sample is built and encoded once per
tick however many clients want it, so fifty status subscribers cost about what one does. A client that reads
slowly lets its socket buffer fill; its samples are then coalesced (skipped and counted as missed) so neither the
loop nor other clients wait for it.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import json
import logging
import math
import time
from collections.abc import Callable
from typing import Any

log = logging.getLogger(__name__)

Sampler = Callable[[], dict[str, Any]]

#: A subscriber whose socket holds more unsent bytes than this is slow: its samples are coalesced.
HIGH_WATER_BYTES = 256 * 1024
MIN_SLEEP_S = 0.001


class Topics:
    """Named samplers (core topics and whatever the planner adds), each encoded at most once per tick."""

    def __init__(self, tick: Callable[[], int]) -> None:
        self._tick = tick
        self._samplers: dict[str, Sampler] = {}
        self._cache: dict[str, tuple[int, bytes]] = {}

    def add(self, name: str, sampler: Sampler) -> None:
        self._samplers[name] = sampler

    def names(self) -> list[str]:
        return sorted(self._samplers)

    def __contains__(self, name: str) -> bool:
        return name in self._samplers

    def encoded(self, name: str) -> bytes:
        """The topic's newest sample as JSON."""
        tick = self._tick()
        cached = self._cache.get(name)
        if cached is not None and cached[0] == tick:
            return cached[1]
        data = json.dumps(self._samplers[name](), separators=(",", ":"), allow_nan=False).encode()
        self._cache[name] = (tick, data)
        return data


class Subscription:
    _ids = itertools.count(1)

    def __init__(self, topics: Topics, names: list[str], rate_hz: float, writer: asyncio.StreamWriter) -> None:
        self.id = next(self._ids)
        self.topics = topics
        self.names = names
        self.period_s = 1.0 / rate_hz
        self.writer = writer
        self.missed = dict.fromkeys(names, 0)
        self.sent = 0
        self.task = asyncio.get_running_loop().create_task(self._run(), name=f"subscription-{self.id}")

    def _frame(self, name: str, sample: bytes) -> bytes:
        head = (f'{{"jsonrpc":"2.0","method":"notify","params":{{"subscription":{self.id},"topic":"{name}",'
                f'"missed":{self.missed[name]},"sample":').encode()
        return head + sample + b"}}\n"

    async def _run(self) -> None:
        # Samples are due at the points of a grid shared by every subscription of this rate, so they wake in the
        # same loop iteration. time.monotonic, not loop.time: uvloop's clock moves in whole milliseconds.
        last_slot = -1
        while not self.writer.is_closing():
            now = time.monotonic()
            slot = math.floor(now / self.period_s)
            if slot > last_slot:
                last_slot = slot
                self._send_due()
            # Timers round to the millisecond: never ask for less, or an early wake-up would spin.
            await asyncio.sleep(max((slot + 1) * self.period_s - now, MIN_SLEEP_S))

    def _send_due(self) -> None:
        for name in self.names:
            if self.writer.transport.get_write_buffer_size() > HIGH_WATER_BYTES:
                self.missed[name] += 1
                continue
            try:
                sample = self.topics.encoded(name)
            except Exception:
                log.exception("sampling topic %s", name)
                continue
            self.writer.write(self._frame(name, sample))
            self.missed[name] = 0
            self.sent += 1

    def cancel(self) -> None:
        self.task.cancel()

    async def wait_closed(self) -> None:
        with contextlib.suppress(asyncio.CancelledError):
            await self.task
