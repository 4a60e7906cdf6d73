"""The motion loop: deadline grid, skipping, rate changes, errors, garbage collection, stats, timer, fallback.

Where the logic is deterministic (the grid, skip counts given the observed clock, counters) the assertions are
exact; only the precision test compares timings, with a generous bound.
"""

from __future__ import annotations

import asyncio
import gc
import itertools
import logging
import math
import os
import select
import time
import tracemalloc
import weakref
from collections.abc import Callable, Coroutine
from typing import Any, TypeVar

import pytest
import uvloop

from tether.daemon import timer
from tether.daemon.loop import LATE_FRACTION, MotionLoop, TickInfo
from tether.daemon.tickstats import Ring, TickStats

T = TypeVar("T")
Runner = Callable[[Coroutine[Any, Any, T]], T]
Body = Callable[[MotionLoop, TickInfo], None]

LOOP_FACTORIES: dict[str, Callable[[], asyncio.AbstractEventLoop]] = {
    "asyncio": asyncio.new_event_loop,
    "uvloop": uvloop.new_event_loop,
}
#: Seconds before a test gives up on a loop that never stops (each run takes at most ~2 s).
WATCHDOG_S = 30.0


@pytest.fixture(params=sorted(LOOP_FACTORIES))
def event_loop_name(request: pytest.FixtureRequest) -> str:
    name: str = request.param
    return name


@pytest.fixture
def run(event_loop_name: str) -> Runner[Any]:
    def run_coro(coro: Coroutine[Any, Any, T]) -> T:
        with asyncio.Runner(loop_factory=LOOP_FACTORIES[event_loop_name]) as runner:
            return runner.run(asyncio.wait_for(coro, WATCHDOG_S))

    return run_coro


def period_ns(rate_hz: float) -> int:
    return round(1e9 / rate_hz)


def run_ticks(run: Runner[Any], rate_hz: float, ticks: int, body: Body | None = None,
              **kwargs: Any) -> tuple[MotionLoop, list[TickInfo]]:
    """Run a MotionLoop until it has executed `ticks` ticks; `body` runs inside each tick."""
    infos: list[TickInfo] = []

    def tick(info: TickInfo) -> None:
        infos.append(info)
        if body is not None:
            body(loop, info)
        if len(infos) == ticks:
            loop.stop()

    loop = MotionLoop(rate_hz, tick, **kwargs)
    run(loop.run())
    return loop, infos


def skips_if_decided_at(now_ns: int, next_deadline_ns: int, period: int) -> int:
    """How many deadlines the loop drops when it wakes for `next_deadline_ns` at `now_ns` (the spec's rule)."""
    behind = now_ns - next_deadline_ns
    return 0 if behind <= period else behind // period + 1


def assert_on_grid(infos: list[TickInfo], period: int) -> None:
    """After the first tick (which may belong to the grid before a rate change), deadlines sit exactly on
    origin + index * period, and each tick starts at or after its deadline but not a period later."""
    origin = infos[0].deadline_ns - infos[0].index * period
    for prev, info in itertools.pairwise(infos):
        assert info.deadline_ns == origin + info.index * period
        assert info.index == prev.index + 1 + info.skipped
        assert info.dt_s == (1 + info.skipped) * period / 1e9
        assert 0 <= info.started_ns - info.deadline_ns <= period


# ----- rate validation -----------------------------------------------------------------------------------------


@pytest.mark.parametrize("rate", [0.0, 49.9, 1000.5, -250.0, math.nan, math.inf])
def test_rate_out_of_range_is_refused_with_the_value(rate: float) -> None:
    with pytest.raises(ValueError, match=repr(rate)):
        MotionLoop(rate, lambda info: None)
    loop = MotionLoop(250.0, lambda info: None)
    with pytest.raises(ValueError, match=repr(rate)):
        loop.request_rate(rate)
    assert loop.rate_hz == 250.0


def test_rate_limits_are_inclusive() -> None:
    assert MotionLoop(50, lambda info: None).rate_hz == 50.0
    assert MotionLoop(1000, lambda info: None).rate_hz == 1000.0


# ----- timing ----------------------------------------------------------------------------------------------------


def test_no_drift_n_deadlines_take_n_periods(run: Runner[Any]) -> None:
    rate, n = 500.0, 500
    period = period_ns(rate)
    loop, infos = run_ticks(run, rate, n)

    assert len(infos) == n
    assert infos[0].index == infos[0].skipped  # deadline 0 is the start (a loaded machine may skip it)
    assert infos[0].dt_s == (1 + infos[0].skipped) * period / 1e9
    assert 0 <= infos[0].started_ns - infos[0].deadline_ns <= period
    assert_on_grid(infos, period)
    # Lateness is bounded by a period (anything later is skipped), so the time the ticks start at stays within
    # one period of index * period however long the loop runs.
    elapsed = infos[-1].started_ns - infos[0].started_ns
    assert abs(elapsed - (infos[-1].index - infos[0].index) * period) <= period
    stats = loop.stats()
    assert stats.ticks == n
    assert stats.skipped_ticks == sum(info.skipped for info in infos) == infos[-1].index + 1 - n


def test_typical_tick_is_not_late(run: Runner[Any]) -> None:
    # Millisecond event-loop timers would put the median near half a period at 500 Hz; the timerfd keeps it
    # far below the late threshold. The bound is loose on purpose: the median survives a noisy machine.
    loop, _ = run_ticks(run, 500.0, 1000)
    assert loop.stats().lateness_p50_us < LATE_FRACTION * 2000.0


def test_overrun_skips_passed_deadlines_and_a_smaller_overrun_is_late(run: Runner[Any]) -> None:
    rate = 50.0  # a long period keeps the sleeps far from the skip and late thresholds on a noisy machine
    period = period_ns(rate)
    late_ns = math.ceil(period * LATE_FRACTION)
    sleeps = {3: 2.5, 9: 1.5}  # executed-tick number (from 0) -> periods past its deadline to run until
    ends: dict[int, int] = {}  # executed-tick number -> when its sleep ended
    executed = [0]

    def overrunning(loop: MotionLoop, info: TickInfo) -> None:
        number = executed[0]
        executed[0] += 1
        if number in sleeps:
            target = info.deadline_ns + round(sleeps[number] * period)
            time.sleep(max(0.0, (target - time.monotonic_ns()) / 1e9))
            ends[number] = time.monotonic_ns()

    loop, infos = run_ticks(run, rate, 16, overrunning)
    assert_on_grid(infos, period)

    sleeper, after = infos[3], infos[4]
    expected = skips_if_decided_at(ends[3], sleeper.deadline_ns + period, period)
    assert expected >= 2  # 2 unless the machine stalled another half period
    assert after.skipped == expected
    assert after.deadline_ns == sleeper.deadline_ns + (1 + expected) * period
    assert after.deadline_ns > ends[3]  # the first deadline still ahead, not one already passed

    sleeper, after = infos[9], infos[10]
    expected = skips_if_decided_at(ends[9], sleeper.deadline_ns + period, period)
    assert after.skipped == expected
    if expected == 0:  # the usual case: half a period behind is run at once, and counted late
        assert after.deadline_ns == sleeper.deadline_ns + period
        assert after.started_ns - after.deadline_ns >= late_ns

    stats = loop.stats()
    assert stats.skipped_ticks == sum(info.skipped for info in infos)
    assert stats.late_ticks == sum(info.started_ns - info.deadline_ns >= late_ns for info in infos)


def test_skips_are_told_apart_by_whether_the_process_ran_or_was_off_the_cpu(run: Runner[Any]) -> None:
    """A tick that computes past its deadlines is the loop's own doing; one that waits in a system call (as a
    process the host does not schedule) is not: `skipped_off_cpu` counts only the second kind."""
    rate = 50.0
    period = period_ns(rate)
    executed = [0]

    def body(loop: MotionLoop, info: TickInfo) -> None:
        number = executed[0]
        executed[0] += 1
        if number == 3:  # three periods of CPU time: the process' own work
            until = time.process_time_ns() + 3 * period
            while time.process_time_ns() < until:
                pass
        elif number == 8:  # three periods asleep in the kernel
            time.sleep(3 * period / 1e9)

    loop, infos = run_ticks(run, rate, 14, body)
    own, away = infos[4].skipped, infos[9].skipped
    assert own >= 2 and away >= 2
    stats = loop.stats()
    # Other ticks a loaded machine skips only add to one count or the other.
    assert stats.skipped_ticks - stats.skipped_off_cpu >= own
    assert stats.skipped_off_cpu >= away


def test_request_rate_inside_a_tick_applies_from_the_next_tick(run: Runner[Any]) -> None:
    rates: list[float] = []

    def body(loop: MotionLoop, info: TickInfo) -> None:
        rates.append(loop.rate_hz)
        if len(rates) == 6:
            loop.request_rate(200.0)
            assert loop.rate_hz == 100.0  # still the rate of the tick in progress

    loop, infos = run_ticks(run, 100.0, 20, body)
    assert rates == [100.0] * 6 + [200.0] * 14
    assert_on_grid(infos[:6], period_ns(100.0))
    # Re-based on the deadline of the last 100 Hz tick: the new grid starts there, one new period on.
    assert_on_grid(infos[5:], period_ns(200.0))
    assert infos[6].dt_s == (1 + infos[6].skipped) * 0.005
    stats = loop.stats()
    assert (stats.rate_hz, stats.period_us) == (200.0, 5000.0)


def test_request_rate_between_ticks_applies_after_the_next_tick(run: Runner[Any]) -> None:
    infos: list[TickInfo] = []
    loop = MotionLoop(100.0, infos.append)

    async def main() -> int:
        task = asyncio.create_task(loop.run())
        while len(infos) < 5:
            await asyncio.sleep(0.001)
        last_before = len(infos) - 1
        loop.request_rate(250.0)
        while len(infos) < last_before + 10:
            await asyncio.sleep(0.001)
        loop.stop()
        await task
        return last_before

    last_before = run(main())
    # The deadline after `last_before` was already set at 100 Hz; the boundary after it applies 250 Hz.
    assert_on_grid(infos[: last_before + 2], period_ns(100.0))
    assert_on_grid(infos[last_before + 1 :], period_ns(250.0))
    assert loop.rate_hz == 250.0


# ----- stopping and errors ---------------------------------------------------------------------------------------


def test_stop_inside_a_tick_makes_it_the_last(run: Runner[Any]) -> None:
    loop, infos = run_ticks(run, 200.0, 3)
    assert len(infos) == 3
    assert loop.stats().ticks == 3


def test_stop_between_ticks_returns_without_another_tick(run: Runner[Any]) -> None:
    infos: list[TickInfo] = []
    loop = MotionLoop(200.0, infos.append)

    async def main() -> int:
        task = asyncio.create_task(loop.run())
        while len(infos) < 3:
            await asyncio.sleep(0.001)
        loop.stop()
        ticks_at_stop = len(infos)
        await task
        await asyncio.sleep(0.05)  # ten periods: a timer left armed would have ticked by now
        return ticks_at_stop

    assert run(main()) == len(infos)


def test_stop_before_run_starts_returns_at_once(run: Runner[Any]) -> None:
    infos: list[TickInfo] = []
    loop = MotionLoop(200.0, infos.append)

    async def main() -> None:
        task = asyncio.create_task(loop.run())
        loop.stop()
        await task

    run(main())
    assert infos == []


def test_tick_exception_is_logged_and_raised_from_run_and_cleans_up(
    run: Runner[Any], caplog: pytest.LogCaptureFixture
) -> None:
    fds_before = len(os.listdir("/proc/self/fd"))
    callbacks_before = list(gc.callbacks)
    assert gc.isenabled()

    ticks = [0]

    def body(loop: MotionLoop, info: TickInfo) -> None:
        ticks[0] += 1
        if ticks[0] == 3:
            raise RuntimeError("axis 3 encoder lost")

    with caplog.at_level(logging.ERROR, logger="tether.daemon.loop"), \
            pytest.raises(RuntimeError, match="axis 3 encoder lost"):
        run_ticks(run, 200.0, 100, body)
    assert ticks == [3]  # no tick after the failed one

    [record] = [r for r in caplog.records if r.name == "tether.daemon.loop"]
    assert record.levelno == logging.ERROR
    assert record.exc_info is not None and "axis 3 encoder lost" in str(record.exc_info[1])
    # Nothing leaks into the rest of the process: the timerfd is closed, the collector is back as it was.
    assert len(os.listdir("/proc/self/fd")) == fds_before
    assert gc.callbacks == callbacks_before
    assert gc.isenabled()
    assert gc.get_freeze_count() == 0


def test_loop_runs_again_after_a_failed_run(run: Runner[Any]) -> None:
    fail = [True]
    infos: list[TickInfo] = []

    def tick(info: TickInfo) -> None:
        infos.append(info)
        if fail[0]:
            raise ValueError("first run fails")
        if len(infos) == 4:
            loop.stop()

    loop = MotionLoop(200.0, tick)
    with pytest.raises(ValueError):
        run(loop.run())
    fail[0] = False
    run(loop.run())
    assert len(infos) == 4
    assert infos[1].index == infos[1].skipped  # the second run starts a new grid at deadline 0
    assert loop.stats().ticks == 3  # the failed tick is not recorded


# ----- garbage collection ----------------------------------------------------------------------------------------


class Cyclic:
    __slots__ = ("__weakref__", "other")

    def __init__(self) -> None:
        self.other: Cyclic | None = None


def make_cycles(count: int) -> Cyclic:
    """Leave `count` unreachable two-object cycles behind; returns one of them."""
    for _ in range(count):
        a, b = Cyclic(), Cyclic()
        a.other, b.other = b, a
    return a


def test_gc_runs_in_the_slack_never_in_a_tick(run: Runner[Any]) -> None:
    refs: list[weakref.ref[Cyclic]] = []
    collector_enabled: list[bool] = []
    alive_at_end: list[int] = []

    def body(loop: MotionLoop, info: TickInfo) -> None:
        collector_enabled.append(gc.isenabled())
        refs.append(weakref.ref(make_cycles(200)))
        if len(refs) == 200:
            alive_at_end.append(sum(ref() is not None for ref in refs[:100]))

    loop, _ = run_ticks(run, 200.0, 200, body, gc_in_slack=True)
    stats = loop.stats()
    assert not any(collector_enabled)  # the automatic collector is off while the loop runs
    assert stats.gc_in_tick == 0
    assert stats.gc_collections > 0
    assert alive_at_end == [0]  # and the slack collections still reclaim the garbage the ticks leave
    assert gc.isenabled()
    assert gc.get_freeze_count() == 0


def test_ticks_without_slack_still_get_their_garbage_collected(run: Runner[Any]) -> None:
    refs: list[weakref.ref[Cyclic]] = []
    alive_at_end: list[int] = []

    def body(loop: MotionLoop, info: TickInfo) -> None:
        refs.append(weakref.ref(make_cycles(500)))
        time.sleep(0.7 / 200)  # 70 % of the period: never half a period of slack
        if len(refs) == 150:
            alive_at_end.append(sum(ref() is not None for ref in refs[:50]))

    loop, _ = run_ticks(run, 200.0, 150, body, gc_in_slack=True)
    assert loop.stats().gc_in_tick == 0
    assert alive_at_end == [0]  # early garbage was reclaimed all the same, between ticks


def test_without_gc_in_slack_the_collector_is_left_alone_and_measured(run: Runner[Any]) -> None:
    collector_enabled: list[bool] = []

    def body(loop: MotionLoop, info: TickInfo) -> None:
        collector_enabled.append(gc.isenabled())
        make_cycles(500)  # 1000 objects: past the generation-0 threshold every tick

    loop, _ = run_ticks(run, 200.0, 20, body, gc_in_slack=False)
    assert all(collector_enabled)
    assert loop.stats().gc_in_tick > 0  # what gc_in_slack exists to prevent, and the counter sees it


# ----- stats -----------------------------------------------------------------------------------------------------


def test_ring_percentiles_are_nearest_rank_on_known_input() -> None:
    ring = Ring(capacity=1000)
    for value in range(100, 0, -1):  # 100 .. 1, order must not matter
        ring.push(value)
    s = ring.summary()
    assert (s.p50_ns, s.p99_ns, s.max_ns) == (50, 99, 100)

    ring = Ring(capacity=1000)
    for value in [10] * 980 + [5000] * 20:
        ring.push(value)
    s = ring.summary()
    assert (s.p50_ns, s.p99_ns, s.max_ns) == (10, 5000, 5000)  # 2 % slow samples show in p99


def test_ring_keeps_the_last_window_and_the_max_since_reset() -> None:
    ring = Ring(capacity=10)
    ring.push(1_000_000)
    for value in range(100):
        ring.push(value)
    s = ring.summary()
    assert (s.p50_ns, s.p99_ns) == (94, 99)  # window holds 90..99
    assert s.max_ns == 1_000_000  # the spike left the window but not the max
    ring.reset()
    assert ring.summary() == Ring(capacity=10).summary()
    s = ring.summary()
    assert (s.p50_ns, s.p99_ns, s.max_ns) == (0, 0, 0)


def test_recording_does_not_grow_memory() -> None:
    stats = TickStats()
    for i in range(10_000):
        stats.record_tick(i * 1000, i * 7000, i % 3 == 0)
    tracemalloc.start()
    try:
        before, _ = tracemalloc.get_traced_memory()
        for i in range(100_000):
            stats.record_tick(i * 1000, i * 7000, i % 3 == 0)
        after, _ = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert after - before < 1024
    assert stats.ticks == 110_000
    assert stats.late_ticks == 3334 + 33_334


def test_stats_fill_every_field_and_reset(run: Runner[Any], event_loop_name: str) -> None:
    loop, infos = run_ticks(run, 250.0, 50, lambda loop, info: time.sleep(0.001))
    stats = loop.stats()
    assert stats.event_loop == event_loop_name
    assert (stats.rate_hz, stats.period_us, stats.ticks) == (250.0, 4000.0, 50)
    assert stats.late_ticks == sum(info.started_ns - info.deadline_ns >= 1_000_000 for info in infos)
    assert stats.skipped_ticks == sum(info.skipped for info in infos)
    assert 0 <= stats.lateness_p50_us <= stats.lateness_p99_us <= stats.lateness_max_us <= 4000.0
    assert 1000.0 <= stats.work_p50_us <= stats.work_p99_us <= stats.work_max_us  # each tick sleeps 1 ms
    assert stats.lateness_max_us == max(info.started_ns - info.deadline_ns for info in infos) / 1e3

    loop.reset_stats()
    stats = loop.stats()
    assert (stats.ticks, stats.late_ticks, stats.skipped_ticks, stats.gc_collections, stats.gc_in_tick) == (
        0, 0, 0, 0, 0)
    assert (stats.lateness_max_us, stats.work_max_us) == (0.0, 0.0)
    assert (stats.rate_hz, stats.event_loop) == (250.0, event_loop_name)


# ----- timer and fallback ----------------------------------------------------------------------------------------


def test_timerfd_expires_at_the_absolute_deadline() -> None:
    tfd = timer.TimerFd()
    try:
        deadline = time.monotonic_ns() + 20_000_000
        tfd.arm_at(deadline)
        assert tfd.read_expirations() == 0  # not yet, and the read does not block
        assert select.select([tfd], [], [], 1.0)[0] == [tfd]
        assert time.monotonic_ns() >= deadline
        assert tfd.read_expirations() == 1
        tfd.arm_at(time.monotonic_ns() - 1_000_000)  # already passed: expires at once
        assert select.select([tfd], [], [], 0.0)[0] == [tfd]
        assert tfd.read_expirations() == 1
    finally:
        tfd.close()
    tfd.close()  # closing twice is harmless


def test_fallback_without_timerfd_keeps_the_grid_and_never_ticks_early(
    run: Runner[Any], monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    class NoTimerFd:
        def __init__(self) -> None:
            raise OSError("no timerfd here")

    monkeypatch.setattr(timer, "TimerFd", NoTimerFd)
    monkeypatch.setattr(timer, "_fallback_warned", False)
    with caplog.at_level(logging.WARNING, logger="tether.daemon.timer"):
        # Enough ticks for uvloop's millisecond timers to fire early now and then (they do, a few per 1000).
        _, first = run_ticks(run, 500.0, 1000)
        _, second = run_ticks(run, 500.0, 10)
    for infos in (first, second):
        assert_on_grid(infos, period_ns(500.0))  # includes started_ns >= deadline_ns
    warnings = [r for r in caplog.records if r.name == "tether.daemon.timer"]
    assert len(warnings) == 1 and "no timerfd here" in warnings[0].getMessage()


# ----- spin before the deadline ----------------------------------------------------------------------------------


def test_a_fixed_spin_is_capped_at_half_a_period(run: Runner[Any]) -> None:
    loop, infos = run_ticks(run, 500.0, 50, spin_us=5000.0)
    assert loop.stats().spin_us == 1000.0  # half of the 2 ms period
    assert all(info.started_ns >= info.deadline_ns for info in infos)  # early wake-ups never start a tick early


def test_auto_spin_learns_from_the_wake_up_latency(run: Runner[Any]) -> None:
    loop, infos = run_ticks(run, 1000.0, 1200, spin_us=None)
    stats = loop.stats()
    assert stats.wake_p99_us > 0
    # Re-learnt from the measured latency: above the floor, at most half a period, and covering the p99 wake-up.
    assert 50.0 <= stats.spin_us <= 500.0
    assert stats.spin_us >= min(stats.wake_p99_us, 500.0)
    assert all(info.started_ns >= info.deadline_ns for info in infos)
