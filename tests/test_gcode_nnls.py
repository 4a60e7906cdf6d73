"""The tension check's NNLS (numpy, so that the real-time core never imports scipy) against scipy's as the oracle,
and against the optimality conditions that define the solution."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.optimize import nnls as scipy_nnls

from tests.machine_util import printer9
from tether.planners.gcode.nnls import nnls
from tether.planners.gcode.options import GcodeOptions
from tether.planners.gcode.tension import RESIDUAL_N, TensionCheck

#: Entries on a 0.1 grid: zeros, repeats and rank-deficient matrices come often; values far below the others'
#: (1e-295 beside 1) make a problem whose infimum needs an x of 1e294, which is no tension.
finite = st.integers(-1000, 1000).map(lambda k: k / 10.0)


@st.composite
def problems(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray]:
    rows, cols = draw(st.integers(1, 12)), draw(st.integers(1, 12))
    return draw(arrays(float, (rows, cols), elements=finite)), draw(arrays(float, rows, elements=finite))


@settings(max_examples=300, deadline=None)
@given(problems())
def test_the_solution_is_scipys_and_meets_the_optimality_conditions(problem: tuple[np.ndarray, np.ndarray]) -> None:
    a, b = problem
    x, residual = nnls(a, b, max_iter=50 * a.shape[1])
    _, expected_residual = scipy_nnls(a, b, maxiter=50 * a.shape[1])
    scale = 1.0 + float(np.abs(a).sum()) * (1.0 + float(np.abs(b).max()))
    assert np.all(x >= 0.0)
    assert residual == np.linalg.norm(a @ x - b)
    assert residual <= expected_residual + 1e-9 * scale
    # Karush-Kuhn-Tucker: no held variable would lower the residual, the free ones are at a stationary point.
    gradient = a.T @ (b - a @ x)
    assert np.all(gradient <= 1e-8 * scale)
    assert np.all(np.abs(gradient[x > 0.0]) <= 1e-8 * scale)


def test_the_exact_tension_test_agrees_with_scipy_on_printer9() -> None:
    """Over the build volume of printer9 (points near its edges too), the same feasibility and tensions as
    scipy's NNLS gave."""
    options = GcodeOptions.model_validate(printer9().planner.options)
    check = TensionCheck(options.geometry(), options.tension())
    rng = np.random.default_rng(3)
    volume = options.build_volume
    points = rng.uniform(np.array(volume.min_mm) * 1.4, np.array(volume.max_mm) * 1.1, size=(300, 3))
    for point in points:
        ours = check.solve(point)
        a = check._matrix(point)
        low, high = check.limits.min_n, check.limits.max_n
        n = a.shape[1]
        big = np.block([[a, np.zeros_like(a)], [np.eye(n), np.eye(n)]])
        rhs = np.concatenate((check._wrench - a @ np.full(n, low), np.full(n, high - low)))
        _, residual = scipy_nnls(big, rhs, maxiter=50 * n)
        feasible = residual <= RESIDUAL_N * max(1.0, check._wrench[2])
        assert ours.feasible == feasible, (point, ours.residual, residual)
        if feasible:
            balance = a @ ours.tensions_n - check._wrench
            assert np.abs(balance).max() <= RESIDUAL_N * max(1.0, check._wrench[2])
            assert np.all(ours.tensions_n >= low - 1e-9) and np.all(ours.tensions_n <= high + 1e-9)
