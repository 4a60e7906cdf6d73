"""The sweep planner and the path follower behind pause, stop, reverse and the speed factor."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.machine_util import sweep, two_axis_settings
from tether.daemon.machine import axis_spec
from tether.daemon.safety import Limiter
from tether.planners.base import JobError, JobSource, Motion
from tether.planners.sweep import SweepOptions, SweepPlanner
from tether.planners.timescale import ACCEL_MARGIN

AXES = axis_spec(two_axis_settings())
DT = 0.004


def planner(fraction: float = 0.5) -> SweepPlanner:
    return SweepPlanner(SweepOptions(speed_fraction=fraction), AXES)


def started(program: str, fraction: float = 0.5) -> SweepPlanner:
    p = planner(fraction)
    p.begin(p.prepare(JobSource(name="t", text=program)), AXES.home.copy())
    return p


def trapezoid_time(distance: float, speed: float, accel: float) -> float:
    """Closed form: rest-to-rest time of a trapezoidal (or triangular) profile."""
    if distance * accel > speed * speed:
        return distance / speed + speed / accel
    return 2 * math.sqrt(distance / accel)


def run(p: SweepPlanner, motion: Motion, ticks: int) -> list[np.ndarray]:
    out = []
    for _ in range(ticks):
        result = p.step(DT, motion, None)  # type: ignore[arg-type]
        out.append(result.position)
    return out


def test_duration_matches_the_closed_form_trapezoid() -> None:
    p = started(sweep({"x": 80.0}, {"x": 79.0, "a": -0.2}))
    # x: 80 mm at 25 mm/s, 250 mm/s^2; then the rotary axis limits the second move (0.2 rad at 1 rad/s, 10 rad/s^2).
    expected = trapezoid_time(80.0, 25.0, 250.0) + trapezoid_time(0.2, 1.0, 10.0)
    assert p.progress()[1] == pytest.approx(expected, rel=1e-9)


def test_forward_run_reaches_every_waypoint_and_ends_at_rest() -> None:
    p = started(sweep({"x": 20.0, "a": 0.3}, {"x": -10.0}))
    stream = run(p, Motion.FORWARD, int(p.progress()[1] / DT) + 5)
    assert np.allclose(stream[-1], [-10.0, 0.3])
    assert min(np.linalg.norm(s - [20.0, 0.3]) for s in stream) < 0.01  # passes the waypoint (at rest)
    assert p.step(DT, Motion.FORWARD, None).finished  # type: ignore[arg-type]


def test_pause_decelerates_within_the_limit_and_holds() -> None:
    p = started(sweep({"x": 90.0}))
    run(p, Motion.FORWARD, 250)  # cruising at 25 mm/s by now
    held = run(p, Motion.HOLD, 200)
    velocity = np.diff(np.array(held)[:, 0]) / DT
    assert np.all(np.abs(np.diff(velocity)) <= AXES.max_accel[0] * DT * 1.0001)
    assert held[-1][0] == held[-2][0]  # at rest
    assert 0.0 < held[-1][0] < 90.0


def test_reverse_retraces_and_never_passes_the_start() -> None:
    p = started(sweep({"x": 30.0, "a": 0.5}))
    run(p, Motion.FORWARD, 200)
    back = run(p, Motion.REVERSE, 2000)
    assert np.allclose(back[-1], AXES.home)
    xs = np.array(back)[:, 0]
    assert np.all(xs >= -1e-12)


def test_speed_factor_is_capped_where_the_limits_would_break() -> None:
    p = started(sweep({"x": 90.0}), fraction=0.5)
    effective = p.set_speed(5.0)
    assert effective == pytest.approx(math.sqrt(2.0 * ACCEL_MARGIN))  # planned at half the acceleration
    stream = np.array(run(p, Motion.FORWARD, 1500))[:, 0]
    velocity = np.diff(stream) / DT
    assert np.max(np.abs(velocity)) <= AXES.max_speed[0] * 1.0001


@pytest.mark.parametrize("bad", ["[[waypoints]]\nz = 1.0\n", "[[waypoints]]\nx = 500.0\n", "waypoints = 3",
                                 "not toml ["])
def test_bad_programs_are_refused_with_a_reason(bad: str) -> None:
    with pytest.raises(JobError) as caught:
        planner().prepare(JobSource(name="bad", text=bad))
    assert str(caught.value)


def test_bad_program_names_the_axis_and_waypoint() -> None:
    with pytest.raises(JobError, match=r"waypoint 2: x = 500.0 is outside \[-100.0, 100.0\]"):
        planner().prepare(JobSource(name="bad", text=sweep({"x": 1.0}, {"x": 500.0})))


commands = st.lists(st.tuples(st.sampled_from(list(Motion)), st.integers(1, 120), st.floats(0.2, 3.0)),
                    min_size=1, max_size=25)


@settings(max_examples=80, deadline=None)
@given(commands)
def test_random_commands_keep_limits_and_stay_on_the_path(script: list[tuple[Motion, int, float]]) -> None:
    """The follower's output, passed through the limits layer as in the daemon: no limit is ever broken, the
    limits layer never has to refuse anything, and every setpoint lies on the planned path."""
    a, b = np.array([60.0, 0.8]), np.array([-40.0, 0.8])
    p = started(sweep({"x": 60.0, "a": 0.8}, {"x": -40.0}))
    limits = Limiter(AXES, np.array([0.05, 0.001]))
    stream = [AXES.home.copy()]
    for motion, ticks, speed in script:
        p.set_speed(speed)
        for planned in run(p, motion, ticks):
            stream.append(limits.apply(planned, DT))  # raises LimitFault if the follower strays far
    s = np.array(stream)
    velocity = np.diff(s, axis=0) / DT
    assert np.all(np.abs(velocity) <= AXES.max_speed * (1 + 1e-6))
    assert np.all(np.abs(np.diff(velocity, axis=0)) <= AXES.max_accel * DT * (1 + 1e-6))
    for point in s:  # every setpoint lies on one of the two straight segments home -> a -> b
        assert min(_distance_to_segment(point, AXES.home, a), _distance_to_segment(point, a, b)) < 1e-3


def _distance_to_segment(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    ab = b - a
    t = np.clip(np.dot(p - a, ab) / np.dot(ab, ab), 0.0, 1.0)
    return float(np.linalg.norm(p - (a + t * ab)))
