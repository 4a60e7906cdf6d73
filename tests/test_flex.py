"""Flex compensation: the cables are paid out short by their stretch, so the true (elastic) machine holds the nozzle
on the programmed path. The oracle is a direct static-equilibrium solve: scipy minimizing the potential energy."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import minimize

from tests.gcode_util import Recorder, new_driver
from tests.machine_util import printer9
from tether.daemon.sim.cable_truth import TrueMachine, TruthOptions
from tether.daemon.state import Event
from tether.planners.gcode.flex import FlexCompensation
from tether.planners.gcode.options import GcodeOptions
from tether.planners.gcode.tension import GRAVITY_MM_S2, TensionCheck

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "examples"))
from vase import vase

STIFFNESS = 150.0
PRINTER9 = GcodeOptions.model_validate(printer9().planner.options)


def equilibrium(anchors: np.ndarray, free: np.ndarray, stiffness: np.ndarray, weight_n: float,
                guess: np.ndarray) -> np.ndarray:
    def energy(p: np.ndarray) -> float:
        stretch = np.maximum(np.linalg.norm(anchors - p, axis=1) - free, 0.0)
        return float(0.5 * np.sum(1000.0 * stiffness / free * stretch ** 2) + weight_n * p[2])

    return np.asarray(minimize(energy, guess, method="Nelder-Mead",
                               options={"xatol": 1e-7, "fatol": 1e-12, "maxiter": 20000}).x)


@settings(max_examples=25, deadline=None)
@given(st.floats(-500, 500), st.floats(-500, 500), st.floats(400, 2500), st.floats(50.0, 400.0),
       st.floats(1.0, 10.0))
def test_compensated_lengths_hold_the_effector_where_it_was_asked(x: float, y: float, z: float, stiffness: float,
                                                                  mass_kg: float) -> None:
    options = PRINTER9.model_copy(update={"effector_mass_kg": mass_kg})
    geometry = options.geometry()
    point = np.array([[x, y, z]])
    flex = FlexCompensation(TensionCheck(geometry, options.tension()), np.full(9, stiffness), options.pretension_n)
    tensions = flex.tensions(point)[0]
    if np.any(tensions <= options.tension_min_n + 1e-9):
        return  # clipped: not an exact equilibrium there (the module says so)
    free = flex.commanded(point, geometry.lengths(point))[0]
    found = equilibrium(geometry.anchors, free, np.full(9, stiffness), mass_kg * GRAVITY_MM_S2 / 1000.0, point[0])
    assert np.linalg.norm(found - point[0]) < 1e-3
    np.testing.assert_allclose(flex.stretched(point, free[None, :]), geometry.lengths(point), rtol=1e-12)


def vase_error(flex: bool) -> float:
    driver = new_driver(flex_compensation=flex, stiffness_n_per_mm_m=STIFFNESS)
    planner = driver.machine.planner
    truth = TrueMachine(planner._opts, TruthOptions(stiffness_n_per_mm_m=STIFFNESS))
    recorder = Recorder(driver)
    driver.load("\n".join(vase(20.0, 0.6)) + "\n")
    driver.machine.fire(Event.START)
    cables = planner._cables
    worst, guess = 0.0, None
    for i in range(8000):
        driver.tick()
        if planner.job is None:
            break
        if i % 25 == 0:
            guess = truth.pose(truth.free_lengths(np.array(driver.written())[cables]), guess)
            worst = max(worst, float(np.linalg.norm(guess - recorder.points[-1][:3])))
    return worst


def test_flex_compensation_keeps_the_true_vase_path_within_0_2_mm() -> None:
    with_flex = vase_error(True)
    without = vase_error(False)
    print(f"true path off the program: {with_flex:.3f} mm compensated, {without:.3f} mm without")
    assert with_flex < 0.2
    assert without > 0.3


@pytest.mark.parametrize(("update", "message"), [
    ({"flex_compensation": True}, "flex_compensation needs stiffness_n_per_mm_m"),
    ({"stiffness_n_per_mm_m": {"cable1": 100.0}}, "stiffness_n_per_mm_m must name every cable"),
    ({"stiffness_n_per_mm_m": -1.0}, "stiffness_n_per_mm_m must be above 0"),
])
def test_bad_flex_settings_get_a_specific_error(update: dict[str, object], message: str) -> None:
    data = PRINTER9.model_dump(mode="python") | update
    with pytest.raises(ValueError, match=message):
        GcodeOptions.model_validate(data)
