"""The live extrude factor (M221, ``set extrude_factor``): it scales the filament laid from when it is set on, never
what already ran; the extruder axis stays continuous and within its limits; reverse and the way forward again lay
nothing twice; a resume from the journal keeps the factor; values beyond the bounds are refused naming the bound.
In-process, on printer9 (whose extruder axis moves 150 mm/s against the path's E limit of 120 mm/s: factors up to
1.25)."""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from tests.gcode_util import new_driver
from tests.machine_util import Driver
from tests.test_gcode_resume import EXTRUDER, LAPS, planner_of, restarted, run_to_end, tower
from tether.daemon.state import Event, State
from tether.planners.base import JobError, StepResult
from tether.planners.gcode.planner import GcodePlanner
from tether.protocol.messages import SetParams

#: LAPS lays 12 mm of the program's E (1 mm a side, three laps of a square), E only ever growing.
LAPS_E_MM = 12.0
#: printer9's bound: the extruder axis' 150 mm/s over the path's E limit of 120 mm/s.
PRINTER9_MAX = 1.25


class Trace:
    """Per tick: the extruder axis' request, the program's E where the nozzle is, and the factor in force."""

    def __init__(self, driver: Driver) -> None:
        self.planner = planner_of(driver)
        self.axis_e: list[float] = []
        self.path_e: list[float] = []
        self.factor: list[float] = []
        original = self.planner.step

        def step(*args: Any) -> StepResult:
            result = original(*args)
            self.axis_e.append(float(result.position[EXTRUDER]))
            self.path_e.append(float(self.planner._runner.point()[3]))
            self.factor.append(self.planner._extruding.factor)
            return result

        self.planner.step = step  # type: ignore[method-assign]

    def first_pass_integral(self) -> float:
        """The oracle: each millimetre of the program's E laid for the first time, times the factor in force
        when it was laid (LAPS' E only grows along its path, so its first pass is where E passes its maximum)."""
        total, laid = 0.0, 0.0
        for e, f in zip(self.path_e, self.factor, strict=True):
            if e > laid:
                total += f * (e - laid)
                laid = e
        return total


def start(program: str = LAPS, **options: object) -> tuple[Driver, Trace]:
    driver = new_driver(**options)
    trace = Trace(driver)
    driver.load(program)
    driver.machine.fire(Event.START)
    return driver, trace


def finish(driver: Driver) -> None:
    m = driver.machine
    for _ in range(5):
        if m.state.can(Event.RESUME):
            m.fire(Event.RESUME)
        run_to_end(driver)
    assert m.state.state is State.IDLE and m.state.reason is None  # no limit fault on the way


commands = st.lists(st.tuples(st.integers(1, 300), st.sampled_from(["pause", "resume", "reverse", "factor", "factor"]),
                              st.floats(0.5, PRINTER9_MAX)), min_size=1, max_size=10)


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(commands)
@example([(200, "factor", 1.25), (150, "reverse", 0.0), (100, "factor", 0.5), (50, "resume", 0.0)])
@example([(1, "factor", 1.125), (294, "reverse", 0.0), (49, "resume", 0.0), (304, "resume", 0.0),
          (107, "reverse", 0.0), (4, "pause", 0.0)])  # reversed back to the start: the job ends there
def test_any_factor_changes_keep_e_continuous_and_lay_the_factor_times_the_program(
        sequence: list[tuple[int, str, float]]) -> None:
    driver, trace = start()
    m = driver.machine
    for ticks, command, value in sequence:
        driver.tick(ticks)
        if command == "factor":
            assert trace.planner.set_extrude(value) == value
        else:
            event = {"pause": Event.PAUSE, "resume": Event.RESUME, "reverse": Event.REVERSE}[command]
            if m.state.can(event):
                m.fire(event)
    finish(driver)
    e = np.array(trace.axis_e)
    axes = trace.planner.axes
    # Continuous: no tick moves the filament further than the axis' speed allows (and the limits layer, which
    # faults on anything it cannot follow, let every tick through: finish checked that).
    assert np.abs(np.diff(e)).max() <= axes.max_speed[EXTRUDER] * driver.period_s * (1 + 1e-9)
    # The factor ramps while filament is laid: it never jumps between two ticks that both lay new filament
    # (that would be a step in the extruder's speed); it changes at once only while none is laid.
    path_e = np.array(trace.path_e)
    laying = path_e > np.maximum.accumulate(np.concatenate(([-np.inf], path_e[:-1])))
    jumped = np.abs(np.diff(trace.factor)) > trace.planner._opts.extrude_factor_rate_per_s * driver.period_s * (
        1 + 1e-9)
    assert not np.any(jumped & laying[:-1] & laying[1:])
    # What reached the filament: the program's E, each part at the factor it was first laid with (reverse
    # retracts and primes the same amount, and lays nothing twice). A job reversed back to its start ends there,
    # possibly still retracted: the retraction held is not filament laid.
    held_back = trace.planner._extruding.record()["retracted_mm"]
    assert e[-1] + held_back - e[0] == pytest.approx(trace.first_pass_integral(), abs=1e-9)


def test_a_factor_set_while_paused_applies_at_once_to_what_is_still_to_lay() -> None:
    driver, trace = start()
    driver.tick(400)
    driver.machine.fire(Event.PAUSE)
    driver.tick(200)
    assert driver.machine.state.state is State.PAUSED
    e_paused, path_e_paused = trace.axis_e[-1], trace.path_e[-1]
    assert 0.0 < path_e_paused < LAPS_E_MM
    trace.planner.set_extrude(1.2)
    assert trace.planner.snapshot()["extrude_factor"] == 1.2  # what status shows
    finish(driver)
    assert trace.axis_e[-1] == pytest.approx(e_paused + 1.2 * (LAPS_E_MM - path_e_paused), abs=1e-9)


def test_reverse_after_a_factor_change_comes_back_to_the_same_e_and_lays_the_rest_at_the_new_factor() -> None:
    driver, trace = start()
    planner = trace.planner
    driver.tick(300)
    planner.set_extrude(1.2)  # while extruding: ramped
    driver.tick(150)
    m = driver.machine
    m.fire(Event.REVERSE)
    driver.tick(300)
    assert m.state.state is State.REVERSING
    record = planner.snapshot()["extruder"]
    # Extrusion stopped where reverse began; the filament is held there less the one retraction.
    held = float(driver.written()[EXTRUDER]) + record["retracted_mm"]
    assert record["retracted_mm"] == pytest.approx(1.0)
    planner.set_extrude(0.8)  # while the filament stands: at once, for what is laid past the printed front
    reversed_at = len(trace.axis_e)
    m.fire(Event.PAUSE)
    driver.tick(100)
    m.fire(Event.RESUME)
    finish(driver)
    after = np.array(trace.axis_e[reversed_at:])
    path_e = np.array(trace.path_e[reversed_at:])
    assert after.max() > held  # it went on printing past the front
    # Forward again: the prime lands exactly on where extrusion stopped, and E holds there over the path already
    # printed (the nozzle moves, the filament not) until the printed front.
    back = int(np.argmax(after >= held - 1e-12))
    assert after[back] == pytest.approx(held, abs=1e-12)
    behind = path_e[back:] < record["front_e_mm"]
    assert np.all(after[back:][behind] == after[back])
    assert trace.axis_e[-1] == pytest.approx(held + 0.8 * (LAPS_E_MM - record["front_e_mm"]), abs=1e-9)


def test_a_resume_from_the_journal_keeps_the_factor() -> None:
    program, total_e = tower(layers=4)
    driver = new_driver()
    planner = planner_of(driver)
    driver.load(program)
    driver.machine.fire(Event.START)
    driver.tick(200)
    planner.set_extrude(1.2)
    driver.tick(2800)
    record: dict[str, Any] = json.loads(json.dumps(planner.snapshot(), allow_nan=False))  # as the journal keeps it
    assert record["extrude_factor"] == 1.2 and record["extruder"]["factor"] == 1.2
    driver, rec = restarted(program, record)
    assert planner_of(driver).extrude_factor == 1.2
    run_to_end(driver)
    assert driver.machine.state.state is State.IDLE and driver.machine.state.reason is None
    e = np.array(rec.requested)[:, EXTRUDER]
    # The axis came back at 0: the rest of the program, from the printed front, at the factor the job had.
    assert e[-1] == pytest.approx(1.2 * (total_e - record["extruder"]["front_e_mm"]), abs=1e-6)
    record["extrude_factor"] = 3.0  # a record beyond this machine's bound is refused before anything moves
    with pytest.raises(JobError, match=r"above the largest, 1\.25"):
        restarted(program, record)


@pytest.mark.parametrize(("options", "factor", "words"), [
    ({}, 1.5, r"above the largest, 1.25 \(axis extruder moves 150 mm/s, the path's E up to 120 mm/s"),
    ({"max_extrude_factor": 1.1}, 1.2, r"above the largest, 1.1 \(planner.options.max_extrude_factor\)"),
    ({"axis_max_speed_mm_s": {"x": 300, "y": 300, "z": 50, "e": 50}}, 1.999, "axis extruder accelerates 20000"),
    ({}, 0.3, r"below the least, 0.5 \(planner.options.min_extrude_factor\)"),
    ({}, math.nan, "extrude factor must be a number"),
])
def test_factors_beyond_the_bounds_are_refused_naming_the_bound(options: dict[str, object], factor: float,
                                                                  words: str) -> None:
    driver, trace = start(**options)
    driver.tick(100)
    with pytest.raises(JobError, match=words):
        trace.planner.set_extrude(factor)
    assert trace.planner.extrude_factor == 1.0
    assert trace.planner.set_extrude(1.0) == 1.0  # the program's own extrusion is always allowed


def test_set_extrude_factor_must_be_a_number() -> None:
    assert SetParams(path="extrude_factor", value=1).value == 1.0
    for bad in ("lots", True, None):
        with pytest.raises(ValidationError, match="extrude_factor must be a number"):
            SetParams(path="extrude_factor", value=bad)


def test_a_planner_without_extruder_refuses_the_factor() -> None:
    driver = new_driver(extruder_axis=None)
    planner = driver.machine.planner
    assert isinstance(planner, GcodePlanner)
    with pytest.raises(JobError, match="no extruder axis"):
        planner.set_extrude(1.1)
