"""Timing statistics of the motion loop, cheap to record inside the loop and summarised only on request.

Recording writes into preallocated int64 rings and bumps plain int counters; sorting for percentiles happens
in `Ring.summary`, which the status handler calls between ticks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

#: Samples the percentiles are taken over: about 4 s at 1 kHz, 16 s at 250 Hz.
WINDOW = 4096


@dataclass(frozen=True, slots=True)
class Summary:
    """Percentiles are nearest-rank over the window (each is an observed sample); max is since reset."""

    p50_ns: int
    p99_ns: int
    max_ns: int


class Ring:
    """The last `capacity` samples of one int quantity, plus the largest sample since reset."""

    __slots__ = ("_buf", "_len", "_pos", "max_ns")

    def __init__(self, capacity: int = WINDOW) -> None:
        if capacity < 1:
            raise ValueError(f"ring capacity must be at least 1, not {capacity}")
        self._buf: npt.NDArray[np.int64] = np.zeros(capacity, dtype=np.int64)
        self._pos = 0
        self._len = 0
        self.max_ns = 0

    def push(self, value_ns: int) -> None:
        self._buf[self._pos] = value_ns
        self._pos += 1
        if self._pos == len(self._buf):
            self._pos = 0
        if self._len < len(self._buf):
            self._len += 1
        # The max covers every sample since reset: a rare spike stays visible after it leaves the window.
        if value_ns > self.max_ns:
            self.max_ns = value_ns

    @property
    def count(self) -> int:
        """Samples in the window."""
        return self._len

    def summary(self) -> Summary:
        if self._len == 0:
            return Summary(0, 0, 0)
        p50, p99 = np.percentile(self._buf[: self._len], [50, 99], method="inverted_cdf")
        return Summary(int(p50), int(p99), self.max_ns)

    def reset(self) -> None:
        self._pos = 0
        self._len = 0
        self.max_ns = 0


class TickStats:
    """Counters since reset and the lateness and work-time rings of the executed ticks."""

    def __init__(self, capacity: int = WINDOW) -> None:
        self.lateness = Ring(capacity)
        self.work = Ring(capacity)
        self.wake = Ring(capacity)  # how long after it was armed the timer's callback ran
        self.ticks = 0
        self.late_ticks = 0
        self.skipped_ticks = 0
        self.skipped_off_cpu = 0  # of skipped_ticks: behind while the process was not running
        self.gc_collections = 0
        self.gc_in_tick = 0

    def record_tick(self, lateness_ns: int, work_ns: int, late: bool) -> None:
        self.lateness.push(lateness_ns)
        self.work.push(work_ns)
        self.ticks += 1
        if late:
            self.late_ticks += 1

    def reset(self) -> None:
        self.lateness.reset()
        self.work.reset()
        self.wake.reset()
        self.ticks = 0
        self.late_ticks = 0
        self.skipped_ticks = 0
        self.skipped_off_cpu = 0
        self.gc_collections = 0
        self.gc_in_tick = 0
