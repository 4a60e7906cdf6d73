"""Cable kinematics and the static tension check, against independent computations."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from tether.planners.gcode.cables import CableGeometry
from tether.planners.gcode.tension import GRAVITY_MM_S2, TensionCheck, TensionLimits

ANGLES = np.radians(np.arange(6) * 60.0)
TOP = np.radians(30.0 + np.arange(3) * 120.0)
ANCHORS = np.vstack([np.c_[1500 * np.cos(ANGLES), 1500 * np.sin(ANGLES), np.zeros(6)],
                     np.c_[1500 * np.cos(TOP), 1500 * np.sin(TOP), np.full(3, 4000.0)]])
OFFSETS = np.c_[60 * np.cos(np.r_[ANGLES, TOP]), 60 * np.sin(np.r_[ANGLES, TOP]), np.r_[np.full(6, -20.0),
                np.full(3, 40.0)]]

points = st.tuples(st.floats(-700, 700), st.floats(-700, 700), st.floats(300, 3000)).map(np.array)


@given(st.lists(points, min_size=1, max_size=20))
def test_lengths_are_the_distances_from_attach_points_to_anchors(pts: list[np.ndarray]) -> None:
    geometry = CableGeometry(ANCHORS, OFFSETS)
    p = np.array(pts)
    direct = np.array([[np.linalg.norm(ANCHORS[i] - (q + OFFSETS[i])) for i in range(9)] for q in p])
    np.testing.assert_allclose(geometry.lengths(p), direct, rtol=1e-9, atol=1e-6)


@given(points, points)
def test_rates_are_the_derivative_of_the_lengths(p: np.ndarray, v: np.ndarray) -> None:
    geometry = CableGeometry(ANCHORS, OFFSETS)
    h = 1e-4
    numeric = (geometry.lengths((p + h * v)[None]) - geometry.lengths((p - h * v)[None])) / (2 * h)
    rates = geometry.rates(p[None], v[None], geometry.lengths(p[None]))
    np.testing.assert_allclose(rates, numeric, rtol=1e-5, atol=1e-5)


@given(points)
def test_forward_kinematics_round_trips(p: np.ndarray) -> None:
    geometry = CableGeometry(ANCHORS, OFFSETS)
    found = geometry.position_of(geometry.lengths(p[None])[0], np.array([0.0, 0.0, 1000.0]))
    np.testing.assert_allclose(found, p, atol=1e-6)


def test_three_vertical_cables_share_the_weight_equally() -> None:
    # Oracle: a point mass under three symmetric vertical-ish cables; by symmetry each carries m g / (3 cos a).
    anchors = np.array([[100 * np.cos(a), 100 * np.sin(a), 2000.0] for a in np.radians([0, 120, 240])])
    check = TensionCheck(CableGeometry(anchors, np.zeros((3, 3))), TensionLimits(3.0, 0.0, 1000.0))
    result = check.solve(np.array([0.0, 0.0, 1000.0]))
    cos_a = 1000.0 / np.hypot(100.0, 1000.0)
    assert result.feasible
    np.testing.assert_allclose(result.tensions_n, 3.0 * GRAVITY_MM_S2 / 1000 / (3 * cos_a), rtol=1e-6)
    # Above the anchors nothing can pull it up: infeasible.
    assert not check.solve(np.array([0.0, 0.0, 2500.0])).feasible
    # The same weight with a 5 N ceiling per cable is too much.
    tight = TensionCheck(CableGeometry(anchors, np.zeros((3, 3))), TensionLimits(3.0, 0.0, 5.0))
    assert not tight.solve(np.array([0.0, 0.0, 1000.0])).feasible


@given(st.lists(points, min_size=1, max_size=30))
def test_the_batch_test_agrees_with_the_exact_one(pts: list[np.ndarray]) -> None:
    check = TensionCheck(CableGeometry(ANCHORS, OFFSETS), TensionLimits(4.0, 20.0, 150.0, (0.0, 0.0, -30.0)))
    p = np.array(pts)
    flagged = set(check.infeasible(p).tolist())
    exact = {i for i, q in enumerate(p) if not check.solve(q).feasible}
    assert flagged == exact


def test_feasible_tensions_balance_gravity_and_the_moments() -> None:
    limits = TensionLimits(4.0, 20.0, 2500.0, (0.0, 0.0, -30.0))
    check = TensionCheck(CableGeometry(ANCHORS, OFFSETS), limits)
    p = np.array([100.0, -50.0, 900.0])
    result = check.solve(p)
    assert result.feasible
    t = result.tensions_n
    assert np.all(t >= 20.0 - 1e-6) and np.all(t <= 2500.0 + 1e-6)
    u = CableGeometry(ANCHORS, OFFSETS).directions(p)
    force = (t[:, None] * u).sum(axis=0)
    np.testing.assert_allclose(force, [0, 0, 4.0 * GRAVITY_MM_S2 / 1000], atol=1e-4)
    arms = (OFFSETS - np.array(limits.com_offset_mm)) / 1000
    np.testing.assert_allclose(np.cross(arms, t[:, None] * u).sum(axis=0), 0.0, atol=1e-5)


def test_unreachable_geometry_is_not_feasible_at_any_tension() -> None:
    # All cables from below: nothing holds the effector up.
    check = TensionCheck(CableGeometry(ANCHORS[:6], np.zeros((6, 3))), TensionLimits(1.0, 0.0, 1e6))
    assert not check.solve(np.array([0.0, 0.0, 500.0])).feasible
    assert check.infeasible(np.array([[0.0, 0.0, 500.0], [10.0, 0.0, 600.0]])).tolist() == [0, 1]


@pytest.mark.parametrize("mass", [0.5, 4.0, 20.0])
def test_heavier_effectors_need_more_tension(mass: float) -> None:
    check = TensionCheck(CableGeometry(ANCHORS, np.zeros((9, 3))), TensionLimits(mass, 0.0, 1e6))
    result = check.solve(np.array([0.0, 0.0, 1000.0]))
    assert result.feasible
    top = result.tensions_n[6:]
    u = CableGeometry(ANCHORS, np.zeros((9, 3))).directions(np.array([0.0, 0.0, 1000.0]))
    assert (top[:, None] * u[6:]).sum(axis=0)[2] >= mass * GRAVITY_MM_S2 / 1000 - 1e-6


def test_the_quick_tension_set_never_runs_the_exact_test_and_says_when_it_found_none() -> None:
    """The real-time core's print sample (``exact=False``): at a feasible point the same set as with the exact
    fallback; at calibration's poses near the volume's edge, where the quick solve finds no set in bounds, a set
    within the bounds marked not feasible, and the exact test (scipy, whose import stalls the core) not called."""
    from tests.machine_util import printer9
    from tether.planners.gcode.calibration import collect_pattern
    from tether.planners.gcode.options import GcodeOptions

    options = GcodeOptions.model_validate(printer9().planner.options)
    check = TensionCheck(options.geometry(), options.tension())
    home = np.array(options.home_mm)
    assert check.lightest(home).feasible
    np.testing.assert_allclose(check.lightest(home, exact=False).tensions_n, check.lightest(home).tensions_n)
    exact_calls: list[np.ndarray] = []
    solve = check.solve
    check.solve = lambda point: (exact_calls.append(point), solve(point))[1]  # type: ignore[method-assign]
    quick = [check.lightest(np.array(pose), exact=False) for pose in collect_pattern(options)]
    assert exact_calls == []
    missed = [r for r in quick if not r.feasible]
    assert missed, "every pose was cleared by the quick solve: the case is not exercised"
    low, high = options.tension().min_n, options.tension().max_n
    assert all(np.all((r.tensions_n >= low - 1e-9) & (r.tensions_n <= high + 1e-9)) for r in missed)
