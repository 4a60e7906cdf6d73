"""Topics and subscribers. The tick's publish step only marks which subscriptions are due; they are sent right
after it, in the slack before the next tick, at the rate each client asked for.

Subscriptions of one rate fall due together on a shared time grid, and a topic's sample is built and encoded once
per tick however many clients want it, so fifty status subscribers cost about what one does. A client that reads
slowly lets its socket buffer fill; its samples are then coalesced (skipped and counted as missed) so neither the
loop nor other clients wait for it.
"""

from __future__ import annotations

import asyncio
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


class Topics:
    """Named samplers, each encoded at most once per tick: the core topics, and whatever the planner in force
    adds (looked up when used, since a settings reload may change the planner)."""

    def __init__(self, tick: Callable[[], int], planner_topics: Callable[[], dict[str, Sampler]]) -> None:
        self._tick = tick
        self._planner_topics = planner_topics
        self._samplers: dict[str, Sampler] = {}
        self._cache: dict[str, tuple[int, bytes]] = {}

    def add(self, name: str, sampler: Sampler) -> None:
        self._samplers[name] = sampler

    def _all(self) -> dict[str, Sampler]:
        return {**self._planner_topics(), **self._samplers}

    def names(self) -> list[str]:
        return sorted(self._all())

    def __contains__(self, name: str) -> bool:
        return name in self._all()

    def encoded(self, name: str) -> bytes:
        """The topic's newest sample as JSON. KeyError when the topic no longer exists."""
        tick = self._tick()
        cached = self._cache.get(name)
        if cached is not None and cached[0] == tick:
            return cached[1]
        sampler = self._samplers.get(name) or self._planner_topics()[name]
        data = json.dumps(sampler(), separators=(",", ":"), allow_nan=False).encode()
        self._cache[name] = (tick, data)
        return data


class Subscription:
    """One client's interest in some topics at a rate. Sent by the hub, never from inside a tick."""

    _ids = itertools.count(1)

    def __init__(self, hub: Hub, names: list[str], rate_hz: float, writer: asyncio.StreamWriter) -> None:
        self.id = next(self._ids)
        self.hub = hub
        self.names = names
        self.period_s = 1.0 / rate_hz
        self.writer = writer
        self.missed = dict.fromkeys(names, 0)
        self.sent = 0
        self.next_due = 0.0
        hub.subscriptions.add(self)

    def _frame(self, name: str, sample: bytes) -> bytes:
        head = (f'{{"jsonrpc":"2.0","method":"notify","params":{{"subscription":{self.id},"topic":"{name}",'
                f'"missed":{self.missed[name]},"sample":').encode()
        return head + sample + b"}}\n"

    def send(self) -> None:
        if self.writer.is_closing():
            self.cancel()
            return
        for name in self.names:
            if self.writer.transport.get_write_buffer_size() > HIGH_WATER_BYTES:
                self.missed[name] += 1
                continue
            try:
                sample = self.hub.topics.encoded(name)
            except Exception:
                log.exception("sampling topic %s", name)
                continue
            self.writer.write(self._frame(name, sample))
            self.missed[name] = 0
            self.sent += 1

    def cancel(self) -> None:
        self.hub.subscriptions.discard(self)


class Hub:
    """After every tick, hands each subscription that is due to the event loop, to be sent in the slack before
    the next tick. Subscriptions of one rate fall due on the same tick (a shared time grid), so the sample they
    share is encoded once."""

    def __init__(self, topics: Topics) -> None:
        self.topics = topics
        self.subscriptions: set[Subscription] = set()

    def after_tick(self) -> None:
        if not self.subscriptions:
            return
        now = time.monotonic()
        loop = asyncio.get_running_loop()
        for sub in self.subscriptions:
            if now >= sub.next_due:
                sub.next_due = (math.floor(now / sub.period_s) + 1) * sub.period_s
                loop.call_soon(sub.send)
