"""Look-ahead planning: every profile keeps its caps and accelerations, joins up, and stops where it must."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from tether.planners.gcode.motion import MachineLimits, Segments, distance_at, junction_caps, plan, unit_vectors

LIMITS = MachineLimits(300.0, 3000.0, 5.0, 1.0)


def segments(points: np.ndarray, feed: float | np.ndarray, accel: float = 1000.0) -> Segments:
    start, delta = points[:-1], np.diff(points, axis=0)
    length, unit = unit_vectors(delta)
    n = len(length)
    prev = np.vstack((np.zeros((1, 4)), unit[:-1]))
    acc = np.full(n, accel)
    junction = junction_caps(prev, unit, acc, LIMITS)
    junction[0] = 0.0
    feed2 = np.broadcast_to(np.asarray(feed, dtype=float) ** 2, (n,)).copy()
    return Segments(start, delta, length, feed2, np.full(n, 300.0 ** 2), acc, junction, np.zeros(n), np.arange(n,
                    dtype=float), np.zeros(n), np.arange(n, dtype=float), np.zeros(n), np.sqrt(feed2))


def check_profile(seg: Segments, v0: float, factor: float = 1.0, stop: bool = False) -> None:
    profile, _ = plan(seg, v0, speed_factor=factor, stop=stop)
    ve, vp, vx = profile.v_entry, profile.v_peak, profile.v_exit
    assert ve[0] == pytest.approx(v0)
    np.testing.assert_allclose(ve[1:], vx[:-1])  # speeds join up
    assert vx[-1] == pytest.approx(0.0, abs=1e-6)  # every window ends at rest
    # Distances add up: accelerate, cruise, decelerate cover each segment up to where the profile comes to rest.
    s_end, v_end, _ = distance_at(profile, np.arange(len(seg)), profile.duration)
    reached = profile.stall
    np.testing.assert_allclose(s_end[:reached], seg.length[:reached], atol=1e-6)
    np.testing.assert_allclose(v_end, vx, atol=1e-6)
    if stop:
        # A stop comes to rest after v0² / 2a of path, at the full deceleration.
        covered = float(np.sum(seg.length[:reached])) + (float(s_end[reached]) if reached < len(seg) else 0.0)
        brake = v0 * v0 / (2 * seg.accel[0])
        assert covered == pytest.approx(min(brake, float(np.sum(seg.length))), abs=1e-6) or seg.accel.std() > 0
    else:
        assert reached == len(seg)
    cap = np.sqrt(np.minimum(seg.cruise2 * factor * factor, seg.axis_cap2)) if not stop else np.zeros(len(seg))
    over = vp > cap + 1e-9
    # Above a cap only while braking from v0 at full acceleration: v² = v0² - 2 a s along the path.
    if over.any():
        travelled = np.concatenate(([0.0], np.cumsum(seg.length)))[:-1]
        braking = np.sqrt(np.maximum(v0 * v0 - 2 * seg.accel * travelled, 0.0))
        assert np.all(vp[over] <= braking[over] + 1e-6)
    # Junction caps hold (from the second segment: the first starts where the machine is).
    assert np.all(ve[1:] ** 2 <= seg.junction2[1:] * (1 + 1e-9) + 1e-9)
    # Sampled: the speed never jumps by more than a * dt.
    total = float(profile.t0[-1] + profile.duration[-1])
    dt = max(1e-3, total / 5000)
    t = np.arange(0.0, total, dt)
    index = np.clip(np.searchsorted(profile.t0, t, side="right") - 1, 0, len(seg) - 1)
    _, v, a = distance_at(profile, index, t - profile.t0[index])
    assert np.all(np.abs(a) <= seg.accel[index] * (1 + 1e-9))
    within = index[1:] == index[:-1]
    assert np.all(np.abs(np.diff(v))[within] <= seg.accel[index[1:]][within] * dt * (1 + 1e-6) + 1e-9)


point_lists = st.lists(st.tuples(st.floats(-200, 200), st.floats(-200, 200), st.floats(0, 50)), min_size=2,
                       max_size=40, unique=True)


@settings(max_examples=150, deadline=None)
@given(point_lists, st.floats(1.0, 250.0), st.floats(0.0, 400.0), st.floats(0.2, 3.0), st.booleans())
# Found by hypothesis: braking from 260 mm/s takes the whole segment, and rounding left a speed at its end.
@example([(0.0, 0.0, 0.0), (0.0, 1.0, 33.75)], 1.0, 260.0, 1.0, False)
def test_profiles_keep_caps_accelerations_and_junctions(points: list[tuple[float, float, float]], feed: float,
                                                        v0: float, factor: float, stop: bool) -> None:
    xyz = np.array(points)
    seg = segments(np.hstack((xyz, np.zeros((len(xyz), 1)))), feed)
    keep = seg.length > 1e-6
    seg = seg.take(np.flatnonzero(keep)) if keep.any() else seg
    if len(seg) == 0:
        return
    seg.junction2[0] = 0.0
    # The start speed is one the machine could have: within what braking to the first junction allows.
    v0 = min(v0, math.sqrt(2 * seg.accel[0] * seg.length[0]))
    check_profile(seg, v0, factor, stop)


def test_a_straight_line_of_short_segments_cruises_through() -> None:
    x = np.linspace(0.0, 100.0, 101)
    seg = segments(np.column_stack((x, 0 * x, 0 * x, 0 * x)), 50.0)
    profile, final = plan(seg, 0.0)
    assert profile.v_peak[50] == pytest.approx(50.0)  # collinear junctions put no cap on the speed
    assert final < len(seg)  # the tail, within a stop of the window's end, is not final
    # Stopping distance from 50 mm/s at 1000 mm/s² is 1.25 mm: everything before that is final.
    assert final == pytest.approx(100 - 2, abs=1)


def test_a_right_angle_corner_takes_the_junction_deviation_speed() -> None:
    pts = np.array([[0, 0, 0, 0], [50, 0, 0, 0], [50, 50, 0, 0]], dtype=float)
    seg = segments(pts, 100.0)
    profile, _ = plan(seg, 0.0)
    # 90 degrees: v² = a * R with R = scv² (√2 - 1) / a * sin/(1 - sin), sin(45°): v = scv exactly.
    assert profile.v_exit[0] == pytest.approx(LIMITS.square_corner_velocity_mm_s)


def test_stop_now_brakes_at_full_acceleration_and_goes_no_further() -> None:
    x = np.linspace(0.0, 100.0, 11)
    seg = segments(np.column_stack((x, 0 * x, 0 * x, 0 * x)), 50.0)
    profile, final = plan(seg, 40.0, stop=True)
    # 40 mm/s at 1000 mm/s²: at rest after 0.8 mm and 0.04 s, inside the first segment.
    assert profile.stall == 0 and final == 0
    s, v, _ = distance_at(profile, np.array([0]), np.array([1.0]))
    assert s[0] == pytest.approx(0.8) and v[0] == 0.0
    assert profile.duration[0] == pytest.approx(0.04)


def test_extruder_only_moves_start_from_rest() -> None:
    pts = np.array([[0, 0, 0, 0], [10, 0, 0, 1], [10, 0, 0, 0], [20, 0, 0, 1]], dtype=float)
    seg = segments(pts, 40.0)
    profile, _ = plan(seg, 0.0)
    assert profile.v_exit[0] == 0.0 and profile.v_exit[1] == 0.0  # a retract is taken from rest, as Klipper does
