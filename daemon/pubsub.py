"""Topics and subscribers, on tetherd's soft side: each snapshot the core publishes sends the subscriptions that are
due, at the rate each client asked for; none is ever sent the same sample twice.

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

#: A topic's source: (stamp, sample). The stamp names the sample (the snapshot or tick it was taken from): a
#: subscriber is never sent the same stamp twice.
Source = Callable[[], tuple[int, dict[str, Any]]]

#: A subscriber whose socket holds more unsent bytes than this is slow: its samples are coalesced.
HIGH_WATER_BYTES = 256 * 1024


class Topics:
    """Named sources, each encoded once per stamp: the core topics, and whatever the planner in force adds
    (looked up when used, since a settings reload may change the planner)."""

    def __init__(self, planner_topics: Callable[[], dict[str, Source]]) -> None:
        self._planner_topics = planner_topics
        self._sources: dict[str, Source] = {}
        self._cache: dict[str, tuple[int, bytes]] = {}

    def add(self, name: str, source: Source) -> None:
        self._sources[name] = source

    def _all(self) -> dict[str, Source]:
        return {**self._planner_topics(), **self._sources}

    def names(self) -> list[str]:
        return sorted(self._all())

    def __contains__(self, name: str) -> bool:
        return name in self._all()

    def stamp(self, name: str) -> int | None:
        """The stamp of the topic's newest sample; None when it has none yet, or no longer exists."""
        try:
            return self.encoded(name)[0]
        except LookupError:  # KeyError too
            return None

    def encoded(self, name: str) -> tuple[int, bytes]:
        """The topic's newest sample as (stamp, JSON). KeyError when the topic no longer exists, LookupError
        when it has no sample yet."""
        source = self._sources.get(name) or self._planner_topics()[name]
        stamp, sample = source()
        cached = self._cache.get(name)
        if cached is not None and cached[0] == stamp:
            return cached
        data = json.dumps(sample, separators=(",", ":"), allow_nan=False).encode()
        self._cache[name] = (stamp, data)
        return stamp, data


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
        # The newest sample of each topic now counts as sent: a subscriber's first sample is one taken after it
        # subscribed, never one from before a command it has just had answered.
        self._sent_stamp = {name: stamp for name in names if (stamp := hub.topics.stamp(name)) is not None}
        self.sent = 0
        self.next_due = 0.0
        hub.add(self)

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
                stamp, sample = self.hub.topics.encoded(name)
            except LookupError:
                continue  # nothing sampled yet
            except Exception:
                log.exception("sampling topic %s", name)
                continue
            if self._sent_stamp.get(name) == stamp:
                continue  # nothing new since the last one sent
            self._sent_stamp[name] = stamp
            self.writer.write(self._frame(name, sample))
            self.missed[name] = 0
            self.sent += 1

    def cancel(self) -> None:
        self.hub.discard(self)


class Hub:
    """After every tick, hands each subscription that is due to the event loop, to be sent in the slack before
    the next tick. Subscriptions of one rate fall due on the same tick (a shared time grid), so the sample they
    share is encoded once."""

    def __init__(self, topics: Topics, on_change: Callable[[], None] | None = None) -> None:
        self.topics = topics
        self.subscriptions: set[Subscription] = set()
        self._on_change = on_change  # told when a subscription comes or goes

    def add(self, sub: Subscription) -> None:
        self.subscriptions.add(sub)
        if self._on_change is not None:
            self._on_change()

    def discard(self, sub: Subscription) -> None:
        if sub in self.subscriptions:
            self.subscriptions.discard(sub)
            if self._on_change is not None:
                self._on_change()

    def after_tick(self) -> None:
        """Send every subscription that is due, from the snapshot of the tick just received."""
        if not self.subscriptions:
            return
        now = time.monotonic()
        for sub in list(self.subscriptions):
            if now >= sub.next_due:
                sub.next_due = (math.floor(now / sub.period_s) + 1) * sub.period_s
                sub.send()
