"""The fixed-rate motion loop: one tick per deadline on an absolute CLOCK_MONOTONIC grid.

Deadlines are ``origin + n * period`` on ``time.monotonic_ns``, so lateness never accumulates into drift.
A tick that would start more than a period late is not run: every deadline already passed is dropped (counted
as skipped) and the loop waits for the next one on the same grid. Ticks run straight from the waker's callback
(see tether.daemon.timer), without a task switch between wake-up and tick.

Garbage collection is kept out of the ticks: with ``gc_in_slack`` the automatic collector is off while the
loop runs and the loop collects in the slack after a tick instead, when the allocation counts call for it and
at least half a period remains before the next deadline.
"""

from __future__ import annotations

import asyncio
import gc
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from tether.daemon.tickstats import TickStats
from tether.daemon.timer import Waker, make_waker
from tether.protocol.messages import LoopStats

logger = logging.getLogger(__name__)

MIN_RATE_HZ = 50.0
MAX_RATE_HZ = 1000.0
#: A tick is late when it starts this fraction of a period (or more) after its deadline.
LATE_FRACTION = 0.25
#: Slack collections need this fraction of a period left before the next deadline.
GC_SLACK_FRACTION = 0.5
#: Auto spin: where it starts, how often it is re-learnt (in ticks), from how many wake-ups, with what margin.
AUTO_SPIN_START_NS = 400_000
AUTO_SPIN_EVERY = 256
AUTO_SPIN_SAMPLES = 256
AUTO_SPIN_MARGIN = 1.5
AUTO_SPIN_FLOOR_NS = 50_000
#: A young collection runs without slack once allocations reach this many times the threshold.
GC_FORCE_FACTOR = 20


@dataclass(frozen=True, slots=True)
class TickInfo:
    index: int  # deadline number since the loop started (skipped deadlines count)
    deadline_ns: int  # the deadline this tick serves
    started_ns: int  # when the tick callback began
    dt_s: float  # seconds since the previous executed tick's deadline (period * (1 + skipped)); first: period
    skipped: int  # deadlines dropped just before this tick


def _check_rate(rate_hz: float) -> float:
    if not MIN_RATE_HZ <= rate_hz <= MAX_RATE_HZ:
        raise ValueError(f"loop rate {rate_hz!r} Hz is outside {MIN_RATE_HZ:g}..{MAX_RATE_HZ:g} Hz")
    return float(rate_hz)


def _period_ns(rate_hz: float) -> int:
    return round(1e9 / rate_hz)


class MotionLoop:
    """Calls `tick` once per period until `stop`. Use from the event loop's thread only."""

    def __init__(self, rate_hz: float, tick: Callable[[TickInfo], None], *, gc_in_slack: bool = True,
                 spin_us: float | None = 0.0) -> None:
        self._rate_hz = _check_rate(rate_hz)
        self._idle = False
        self.spin_us = spin_us  # None: learn it from the measured wake-up latency
        self._spin_ns = AUTO_SPIN_START_NS if spin_us is None else int(spin_us * 1e3)
        self._armed_ns = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._requested_rate: float | None = None
        self._tick = tick
        self._gc_in_slack = gc_in_slack
        self._stats = TickStats()
        self._event_loop = "none"
        self._stop_requested = False
        self._done: asyncio.Future[None] | None = None
        self._waker: Waker | None = None
        self._in_tick = False
        # Set by _gc_begin when gc_in_slack takes the collector over.
        self._gc_was_enabled = True
        self._gc_threshold = gc.get_threshold()
        # The deadline grid; run() starts it, the tick boundary advances it.
        self._period = _period_ns(self._rate_hz)
        self._late_ns = math.ceil(self._period * LATE_FRACTION)
        self._index = 0
        self._deadline = 0
        self._prev_deadline = 0
        self._pending_skipped = 0
        self._step_cpu_ns = 0  # the process's CPU time at the last step: what a fall behind is judged by

    @property
    def rate_hz(self) -> float:
        """The rate in force (a requested rate shows here from the tick boundary that applies it)."""
        return self._rate_hz

    @property
    def idle(self) -> bool:
        return self._idle

    def rest(self, rate_hz: float) -> None:
        """Tick at ``rate_hz`` (at most the rate in force), without spinning, from the next deadline on: nothing
        is moving. ``wake`` ends it."""
        if self._waker is None:
            return
        self._idle = True
        self._set_period(_period_ns(min(rate_hz, self._rate_hz)))

    def wake(self) -> None:
        """Back to the full rate at once: the next tick is due now and the grid restarts from it."""
        if not self._idle:
            return
        self._idle = False
        self._set_period(_period_ns(self._rate_hz))
        if self._waker is not None and not self._in_tick:
            now = time.monotonic_ns()
            if self._deadline > now:
                self._deadline = now
                self._prev_deadline = now - self._period
                self._arm()

    def _set_period(self, period_ns: int) -> None:
        self._period = period_ns
        self._late_ns = math.ceil(period_ns * LATE_FRACTION)

    def request_rate(self, rate_hz: float) -> None:
        """Change the rate after the current tick, or after the next one when called between ticks.

        The grid is re-based on the deadline of the last tick at the old rate, so the first interval at the
        new rate is one new period long.
        """
        self._requested_rate = _check_rate(rate_hz)

    def stop(self) -> None:
        """Make run() return after the current tick (at once between ticks; a run() not yet started too)."""
        self._stop_requested = True
        if not self._in_tick:
            self._finish(None)

    async def run(self) -> None:
        if self._done is not None:
            raise RuntimeError("this MotionLoop is already running")
        loop = asyncio.get_running_loop()
        self._event_loop = type(loop).__module__.split(".")[0]
        self._loop = loop
        if self._stop_requested:
            self._stop_requested = False
            return
        self._done = loop.create_future()
        self._gc_begin()
        try:
            self._waker = make_waker(loop, self._on_wake)
            self._apply_requested_rate()
            self._index = 0
            self._pending_skipped = 0
            self._step_cpu_ns = time.process_time_ns()
            self._deadline = time.monotonic_ns()
            self._prev_deadline = self._deadline - self._period
            self._arm()
            logger.info("motion loop running at %g Hz on %s (%s)", self._rate_hz, self._event_loop,
                        type(self._waker).__name__)
            await self._done
        finally:
            if self._waker is not None:
                self._waker.close()
                self._waker = None
            self._gc_end()
            self._done = None
            self._stop_requested = False

    def stats(self) -> LoopStats:
        s = self._stats
        lateness = s.lateness.summary()
        work = s.work.summary()
        return LoopStats(
            rate_hz=self._rate_hz,
            period_us=self._period / 1e3,
            resting=self._idle,
            ticks=s.ticks,
            late_ticks=s.late_ticks,
            skipped_ticks=s.skipped_ticks,
            skipped_off_cpu=s.skipped_off_cpu,
            lateness_p50_us=lateness.p50_ns / 1e3,
            lateness_p99_us=lateness.p99_ns / 1e3,
            lateness_max_us=lateness.max_ns / 1e3,
            work_p50_us=work.p50_ns / 1e3,
            work_p99_us=work.p99_ns / 1e3,
            work_max_us=work.max_ns / 1e3,
            gc_collections=s.gc_collections,
            gc_in_tick=s.gc_in_tick,
            event_loop=self._event_loop,
            wake_p99_us=s.wake.summary().p99_ns / 1e3,
            spin_us=min(self._spin_ns, self._period // 2) / 1e3,
        )

    def counts(self) -> dict[str, int]:
        """The tick counters alone: cheap enough for every tick (stats() sorts for percentiles)."""
        s = self._stats
        return {"ticks": s.ticks, "late_ticks": s.late_ticks, "skipped_ticks": s.skipped_ticks,
                "skipped_off_cpu": s.skipped_off_cpu}

    def reset_stats(self) -> None:
        self._stats.reset()

    # ----- the tick -----------------------------------------------------------------------------------------

    def _arm(self) -> None:
        """Arm the waker for the next deadline, early by the spin time (at most half a period)."""
        assert self._waker is not None
        if self.spin_us is not None:
            self._spin_ns = int(self.spin_us * 1e3)
        # Resting, the precision of the wake-up is not worth the CPU time of a spin.
        spin_ns = 0 if self._idle else min(self._spin_ns, self._period // 2)
        self._armed_ns = self._deadline - spin_ns
        self._waker.arm_at(self._armed_ns)

    def _learn_spin(self) -> None:
        """Auto spin: wake early by this machine's p99 wake-up latency with a margin, so a host that wakes
        promptly spends little CPU and one that wakes late (a VM) still starts its ticks on time."""
        if self.spin_us is None and self._stats.wake.count >= AUTO_SPIN_SAMPLES:
            p99 = self._stats.wake.summary().p99_ns
            self._spin_ns = int(min(p99 * AUTO_SPIN_MARGIN + AUTO_SPIN_FLOOR_NS, self._period // 2))

    def _on_wake(self) -> None:
        if self._done is None or self._done.done():
            return  # stopped between arming and this wake-up
        now = time.monotonic_ns()
        if self._armed_ns:
            self._stats.wake.push(now - self._armed_ns)
            self._armed_ns = 0  # the polls that follow are not wake-ups
        if now < self._deadline:
            # Woken early on purpose: poll from the event loop's ready queue until the deadline. Each pass lets
            # the loop serve sockets in between, so clients are not held up, at the cost of CPU time.
            assert self._loop is not None
            self._loop.call_soon(self._on_wake)
            return
        try:
            self._step()
        except Exception as exc:
            logger.exception("motion loop stopped: tick %d failed", self._index)
            self._finish(exc)

    def _step(self) -> None:
        now = time.monotonic_ns()
        cpu_ns, self._step_cpu_ns = self._step_cpu_ns, time.process_time_ns()
        deadline = self._deadline
        period = self._period
        behind = now - deadline
        if behind > period:
            # Too late to be useful: drop every deadline already passed and wait for the next on the grid.
            missed = behind // period + 1
            self._stats.skipped_ticks += missed
            # Own work since the last step (a long tick, a long callback between ticks) shows as CPU time at
            # least as long as the delay; a process that was not running when it should have used little.
            if (self._step_cpu_ns - cpu_ns) * 2 < behind:
                self._stats.skipped_off_cpu += missed
            self._pending_skipped += missed
            self._index += missed
            self._deadline = deadline + missed * period
            self._arm()
            return

        dt_s = (deadline - self._prev_deadline) / 1e9
        info = TickInfo(self._index, deadline, now, dt_s, self._pending_skipped)
        self._in_tick = True
        try:
            self._tick(info)
        finally:
            self._in_tick = False
        self._stats.record_tick(behind, time.monotonic_ns() - now, behind >= self._late_ns)

        # The tick boundary.
        if self._stop_requested:
            self._finish(None)
            return
        self._prev_deadline = deadline
        self._pending_skipped = 0
        self._apply_requested_rate()
        self._index += 1
        self._deadline = deadline + self._period
        if self._index % AUTO_SPIN_EVERY == 0:
            self._learn_spin()
        self._arm()
        if self._gc_in_slack:
            self._collect_in_slack()

    def _apply_requested_rate(self) -> None:
        if self._requested_rate is None:
            return
        if self._requested_rate != self._rate_hz:
            logger.info("motion loop rate %g -> %g Hz", self._rate_hz, self._requested_rate)
        self._rate_hz = self._requested_rate
        self._requested_rate = None
        if not self._idle:
            self._set_period(_period_ns(self._rate_hz))

    def _finish(self, exc: Exception | None) -> None:
        if self._done is None or self._done.done():
            return
        if exc is None:
            self._done.set_result(None)
        else:
            self._done.set_exception(exc)

    # ----- garbage collection -------------------------------------------------------------------------------

    def _gc_begin(self) -> None:
        if self._gc_in_slack:
            self._gc_was_enabled = gc.isenabled()
            # Collect first so that freeze() does not pin today's garbage for the life of the loop.
            gc.collect()
            # Frozen objects are never traversed again: slack collections only walk what the loop allocates.
            gc.freeze()
            gc.disable()
            self._gc_threshold = gc.get_threshold()
        gc.callbacks.append(self._on_gc)

    def _gc_end(self) -> None:
        gc.callbacks.remove(self._on_gc)
        if self._gc_in_slack:
            gc.unfreeze()
            if self._gc_was_enabled:
                gc.enable()

    def _collect_in_slack(self) -> None:
        # Mirrors the automatic collector: a collection is due when generation 0 is over its threshold, and it
        # takes the oldest generation whose count is over its threshold too.
        count0, count1, count2 = gc.get_count()
        threshold0, threshold1, threshold2 = self._gc_threshold
        if count0 < threshold0:
            return
        short_of_slack = self._deadline - time.monotonic_ns() < self._period * GC_SLACK_FRACTION
        # Ticks that never leave half a period free must not let garbage grow without bound: far over the
        # threshold, a young collection (cheap) runs anyway, still between ticks.
        if short_of_slack and count0 < GC_FORCE_FACTOR * threshold0:
            return
        if short_of_slack:
            gc.collect(0)
            return
        generation = 2 if count2 >= threshold2 else 1 if count1 >= threshold1 else 0
        gc.collect(generation)

    def _on_gc(self, phase: str, info: dict[str, Any]) -> None:
        if phase != "start":
            return
        if self._in_tick:
            self._stats.gc_in_tick += 1
        else:
            self._stats.gc_collections += 1
