"""The extruder and the way back onto the path: a resume from the journal pushes no filament and comes from above,
reverse never runs the filament back over the printed length nor extrudes twice over it, a job's live overrides
end with it, and M808 loops run (and resume) like the rest of the program. In-process, on printer9."""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from tests.gcode_util import HOME, SQUARE, Recorder, new_driver
from tests.machine_util import Driver
from tether.daemon.state import Event, State
from tether.planners.base import JobError
from tether.planners.gcode.planner import GcodePlanner

#: The tower's footprint in the machine frame: G-code (105..145, 85..125) around the bed centre.
FOOTPRINT_MM = 20.0
BED_Z_MM = 300.0
EXTRUDER = 9


def tower(layers: int = 12, layer_mm: float = 0.3) -> tuple[str, float]:
    """A 40 mm square printed layer on layer (absolute E), and its total extrusion."""
    lines = ["G21", "G90", "M82", "G92 E0", "G1 Z5 F3000", "G1 X105 Y85 F6000"]
    e = 0.0
    for k in range(1, layers + 1):
        lines.append(f"G1 Z{k * layer_mm:.2f} F600")
        for x, y in [(145, 85), (145, 125), (105, 125), (105, 85)]:
            e += 1.5
            lines.append(f"G1 X{x} Y{y} E{e:.3f} F3000")
    lines.append("G1 Z20 F600")
    return "\n".join(lines) + "\n", e


def run_to_end(driver: Driver, ticks: int = 60000) -> None:
    for _ in range(ticks):
        driver.tick()
        if driver.machine.state.state not in (State.RUNNING, State.STOPPING, State.REVERSING):
            return


def planner_of(driver: Driver) -> GcodePlanner:
    planner = driver.machine.planner
    assert isinstance(planner, GcodePlanner)
    return planner


def interrupted(program: str, ticks: int, reverse_ticks: int = 0, **options: object) -> dict[str, Any]:
    """The journal's planner record of ``program`` run for ``ticks`` (then reversed for ``reverse_ticks``), as it
    comes back from the file (JSON)."""
    driver = new_driver(**options)
    driver.load(program)
    driver.machine.fire(Event.START)
    driver.tick(ticks)
    if reverse_ticks:
        driver.machine.fire(Event.REVERSE)
        driver.tick(reverse_ticks)
    record: dict[str, Any] = json.loads(json.dumps(planner_of(driver).snapshot(), allow_nan=False))
    return record


def restarted(program: str, record: dict[str, Any], at_mm: tuple[float, float, float] | None = None,
              **options: object) -> tuple[Driver, Recorder]:
    """A fresh machine (the extruder back at 0, the nozzle at ``at_mm`` or home) resumed from ``record``."""
    driver = new_driver(**options)
    recorder = Recorder(driver)
    if at_mm is not None:
        position = driver.machine.limiter.position.copy()
        position[:9] = recorder.planner._geometry.lengths(np.array([at_mm]))[0]
        driver.machine.limiter.reset(position)
    driver.load(program)
    job = recorder.planner.job
    assert job is not None
    recorder.planner.restore(job, driver.machine.limiter.position.copy(), record)
    driver.machine.fire(Event.START)
    return driver, recorder


def nozzle(recorder: Recorder, rows: slice = slice(None)) -> np.ndarray:
    geometry = recorder.planner._geometry
    return np.array([geometry.position_of(q[:9], HOME) for q in np.array(recorder.requested)[rows]])


# ----- resume after a power loss ---------------------------------------------------------------------------------

def test_a_resume_takes_e_where_it_is_and_comes_back_from_above() -> None:
    program, total_e = tower()
    record = interrupted(program, 6000)
    *target, resume_e = record["resume"]["point_mm"]
    top = target[2]  # the layer being printed is the part's top
    assert 8.0 < resume_e < total_e - 8.0 and top > BED_Z_MM + 0.5  # mid-print, layers up
    # The nozzle comes back beside the part and lower than its top (it sagged, or was moved by hand).
    beside = (60.0, 0.0, BED_Z_MM + 0.5)
    driver, rec = restarted(program, record, at_mm=beside)
    run_to_end(driver)
    assert driver.machine.state.state is State.IDLE and driver.machine.state.reason is None
    requested = np.array(rec.requested)
    moving = np.flatnonzero(np.abs(np.diff(requested[:, EXTRUDER])) > 0)
    assert len(moving)
    before_print = slice(0, int(moving[0]) + 1)
    # Not one step of the extruder until the print goes on: it stays where the restarted axis was (0) ...
    assert np.all(requested[before_print, EXTRUDER] == 0.0)
    # ... and it then extrudes exactly what was left of the program, never the journal's absolute E.
    assert requested[-1, EXTRUDER] == pytest.approx(total_e - resume_e, abs=1e-6)
    assert requested[:, EXTRUDER].min() >= -1e-9
    # The way back: up from where the nozzle was, over at a safe height, down onto the resume point; never
    # inside the part's footprint below its top.
    way = nozzle(rec, before_print)
    safe = top + 10.0  # resume_clearance_mm
    over_part = np.all(np.abs(way[:, :2]) <= FOOTPRINT_MM + 1.0, axis=1)
    assert np.all(way[over_part, 2] >= top - 1e-3)
    near_start = np.linalg.norm(way[:, :2] - beside[:2], axis=1) < 0.05
    near_target = np.linalg.norm(way[:, :2] - target[:2], axis=1) < 0.05
    assert np.all(near_start | near_target | (np.abs(way[:, 2] - safe) < 0.05))
    assert way[:, 2].max() == pytest.approx(safe, abs=0.05)
    np.testing.assert_allclose(way[-1], target, atol=0.05)


def test_a_resume_reads_only_the_driven_part_of_its_line_in_the_core() -> None:
    """restore runs between two ticks in the real-time core: it reads the program only as far as the part of
    the interrupted line already driven (4 planning windows took 50 ms there on a Benchy: a dozen skipped ticks),
    and the job still resumes and runs to its end."""
    from tether.planners.gcode.planner import RUNTIME_BATCH_SEGMENTS

    program, _ = tower(layers=100)  # 500 segments, most of them still ahead after 6000 ticks
    record = interrupted(program, 6000)
    driver, rec = restarted(program, record)
    store = rec.planner._store
    assert 0 < store.count <= RUNTIME_BATCH_SEGMENTS and store.length_mm > record["resume"]["done_mm"]
    driver.tick(3000)  # the way back and a few layers on: the read-ahead after each tick keeps it fed
    assert driver.machine.state.state is State.RUNNING and driver.machine.state.reason is None
    # Back on the path (the way back is done) and printing on: the extruder has moved forward since.
    assert rec.planner._travel is None and store.count > 4 * RUNTIME_BATCH_SEGMENTS
    requested = np.array(rec.requested)
    assert requested[-1, EXTRUDER] > requested[0, EXTRUDER] + 1.0


def test_a_fault_on_the_way_back_continues_the_way_after_clear() -> None:
    program, total_e = tower()
    record = interrupted(program, 6000)
    *target, resume_e = record["resume"]["point_mm"]
    beside = (60.0, 0.0, BED_Z_MM + 0.5)
    driver, rec = restarted(program, record, at_mm=beside)
    driver.tick(250)  # up, and over the part
    assert rec.planner._travel is not None
    driver.machine.fault("a test fault on the way back")
    driver.tick(300)
    driver.machine.fire(Event.CLEAR)
    assert driver.machine.state.state is State.READY
    driver.machine.fire(Event.RESUME)  # continue (start would run the job again from its first line)
    run_to_end(driver)
    assert driver.machine.state.state is State.IDLE and driver.machine.state.reason is None
    way = nozzle(rec)
    over_part = np.all(np.abs(way[:, :2]) <= FOOTPRINT_MM + 1.0, axis=1)
    before_print = np.arange(len(way)) < int(np.argmax(np.abs(np.diff(np.array(rec.requested)[:, EXTRUDER])) > 0))
    assert np.all(way[over_part & before_print, 2] >= target[2] - 1e-3)  # still never through the part
    assert driver.written()[EXTRUDER] == pytest.approx(total_e - resume_e, abs=1e-6)


def test_a_way_back_the_cables_cannot_hold_is_refused_before_anything_moves() -> None:
    program, _ = tower()
    record = interrupted(program, 6000, tension_max_n=100.0)
    driver = new_driver(tension_max_n=100.0, resume_clearance_mm=5000.0)  # over it at the volume's top: 3.2 m
    driver.load(program)
    planner = planner_of(driver)
    assert planner.job is not None
    held = driver.written()
    with pytest.raises(JobError, match=r"the way back onto the path .* where the cables cannot hold the effector"):
        planner.restore(planner.job, driver.machine.limiter.position.copy(), record)
    assert driver.written() == held


# ----- reverse -----------------------------------------------------------------------------------------------

def reverse_and_resume(driver: Driver, rec: Recorder, reverse_ticks: int) -> tuple[int, int]:
    """Reverse for ``reverse_ticks``, then resume and run to the end; the tick indices of reverse and resume."""
    reversed_at = len(rec.requested)
    driver.machine.fire(Event.REVERSE)
    driver.tick(reverse_ticks)
    resumed_at = len(rec.requested)
    driver.machine.fire(Event.RESUME)
    run_to_end(driver)
    assert driver.machine.state.state is State.IDLE and driver.machine.state.reason is None
    return reversed_at, resumed_at


def test_reverse_retracts_once_and_resume_extrudes_only_past_what_was_printed() -> None:
    driver = new_driver()  # reverse_retract_mm = 1 mm
    rec = Recorder(driver)
    driver.load(SQUARE)
    driver.machine.fire(Event.START)
    driver.tick(900)  # extruding along the square
    reversed_at, resumed_at = reverse_and_resume(driver, rec, 600)
    e = np.array(rec.requested)[:, EXTRUDER]
    path_e = np.array(rec.points)[:, 3]  # the program's E where the nozzle is on the path
    held = e[resumed_at - 1]
    # Reversing: the nozzle went back over millimetres of printed E, the filament only by one retraction.
    assert path_e[reversed_at:resumed_at].max() - path_e[resumed_at - 1] > 2.0
    assert e[reversed_at:resumed_at].min() >= e[reversed_at - 1] - 1.0 - 1e-9  # braking, it still extrudes
    assert e[reversed_at:resumed_at].max() <= held + 1.0 + 1e-9
    # Forward again: the prime of 1.0 mm, then E holds over the path already printed (the nozzle goes forward,
    # the filament does not); extrusion goes on only past it, and the job ends with the program's net
    # extrusion, as without the reverse: nothing laid twice.
    after = e[resumed_at:]
    primed = int(np.argmax(after >= held + 1.0 - 1e-12))
    assert np.all(np.diff(after[:primed + 1]) >= 0) and after[primed] == pytest.approx(held + 1.0, abs=1e-12)
    retrace = slice(resumed_at + primed, resumed_at + primed + 100)
    assert path_e[retrace][-1] > path_e[retrace][0] + 0.5 and np.all(e[retrace] == after[primed])
    assert e[-1] == pytest.approx(8.0, abs=1e-9)  # 2 + 2 + 3 + 2 - 1


commands = st.lists(st.tuples(st.integers(1, 400), st.sampled_from(["pause", "resume", "reverse", "reverse", "speed"]),
                              st.floats(0.3, 3.0)), min_size=1, max_size=10)


#: Three laps of a 10 mm square right under home, extruding from the start (1 mm of E a side): no retraction of
#: its own, so E only ever grows.
LAPS = "G21\nG90\nM83\nG1 Z690 F3000\n" + 3 * (
    "G1 X135 Y105 E1 F3000\nG1 X135 Y115 E1\nG1 X125 Y115 E1\nG1 X125 Y105 E1\n")


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(commands)
@example([(150, "reverse", 1.0), (100, "resume", 1.0)])
@example([(1, "speed", 1.125), (294, "reverse", 1.0), (49, "resume", 1.0), (304, "resume", 1.0), (107, "reverse", 1.0),
          (4, "pause", 1.0)])  # reversed in the last segment: forward again primes there, which is not its end
def test_any_reverses_retract_at_most_once_and_extrude_the_program_once(sequence: list[tuple[int, str, float]]) -> None:
    driver = new_driver()
    rec = Recorder(driver)
    driver.load(LAPS)
    m = driver.machine
    m.fire(Event.START)
    reverses = 0
    for ticks, command, value in sequence:
        driver.tick(ticks)
        if command == "speed":
            rec.planner.set_speed(value)
        elif command in ("pause", "resume", "reverse"):
            event = {"pause": Event.PAUSE, "resume": Event.RESUME, "reverse": Event.REVERSE}[command]
            if m.state.can(event):
                reverses += event is Event.REVERSE and m.state.state is not State.REVERSING
                m.fire(event)
    for _ in range(5):
        if m.state.can(Event.RESUME):
            m.fire(Event.RESUME)
        run_to_end(driver)
    assert m.state.state is State.IDLE and m.state.reason is None
    step = np.diff(np.array(rec.requested)[:, EXTRUDER])
    # Each reverse retracts 1 mm once and primes it back: nothing more goes back, nor forward twice.
    assert -step[step < 0].sum() <= 1.0 * reverses + 1e-9
    assert step[step > 0].sum() <= 12.0 + 1.0 * reverses + 1e-9
    assert step.sum() == pytest.approx(12.0, abs=1e-9)  # laid once, whatever was reversed


def test_a_resume_after_a_crash_while_reversing_primes_and_does_not_print_twice() -> None:
    program, total_e = tower(layers=4)
    record = interrupted(program, 3000, reverse_ticks=300)
    extruder = record["extruder"]
    assert extruder["retracted_mm"] == pytest.approx(1.0)  # the default reverse_retract_mm
    assert extruder["front_mm"] > record["path_done_mm"]  # it was behind the printed front
    driver, rec = restarted(program, record)
    run_to_end(driver)
    e = np.array(rec.requested)[:, EXTRUDER]
    assert np.all(np.diff(e) >= -1e-12)  # only forward: the prime, then the rest of the print
    # The axis came back at 0 with the filament 1 mm retracted: the prime makes that good, and the rest of the
    # program is extruded once, from where the printed front was.
    assert e[-1] == pytest.approx(1.0 + total_e - extruder["front_e_mm"], abs=1e-6)


# ----- live overrides belong to one job -------------------------------------------------------------------------

def test_speed_factor_and_trims_end_with_their_job() -> None:
    driver = new_driver()
    planner = planner_of(driver)
    driver.load(SQUARE)
    driver.machine.fire(Event.START)
    driver.tick(300)
    planner.set_speed(1.5)
    planner.trim("cable3", 2.5)
    driver.tick(600)
    driver.machine.fire(Event.STOP)
    driver.tick(500)
    assert driver.machine.state.state is State.IDLE
    trimmed = driver.written()[2]
    rec = Recorder(driver)
    driver.load(SQUARE)
    assert planner.speed_factor == 1.0
    assert planner.trims() == {f"cable{i}": 0.0 for i in range(1, 10)}
    assert planner.snapshot()["trims_mm"]["cable3"] == 0.0  # what status shows
    driver.machine.fire(Event.START)
    run_to_end(driver)
    assert driver.machine.state.state is State.IDLE and driver.machine.state.reason is None
    # The cable went back to its untrimmed length before the job moved on, within its limits.
    first = np.array(rec.requested[:400])
    geometry = planner._geometry
    untrimmed = geometry.lengths(geometry.position_of(first[-1, :9], HOME)[None, :])[0]
    assert abs(first[-1, 2] - untrimmed[2]) < 1e-6 and abs(trimmed - untrimmed[2]) > 2.0
    assert np.abs(np.diff(first[:, 2])).max() / driver.period_s <= 400.0


# ----- M808 loops in a job ---------------------------------------------------------------------------------------

LOOPED = """G21
G90
M83
G1 Z0.3 F3000
G1 X105 Y85 F6000
M808 L5
G1 X145 Y85 E1 F3000
G1 X145 Y125 E1
G1 X105 Y125 E1
G1 X105 Y85 E1
G91
G1 Z0.3 F600
G90
M808
G1 Z20 F600
"""


def test_an_m808_loop_runs_its_block_and_resumes_inside_it() -> None:
    driver = new_driver()
    rec = Recorder(driver)
    driver.load(LOOPED)
    job = planner_of(driver).job
    assert job is not None and job.summary()["moves"] == 2 + 5 * 5 + 1 and job.summary()["unsupported"] == {}
    driver.machine.fire(Event.START)
    run_to_end(driver)
    assert driver.machine.state.state is State.IDLE and driver.machine.state.reason is None
    assert driver.written()[EXTRUDER] == pytest.approx(20.0)  # 4 mm a pass, five passes
    extruding = np.flatnonzero(np.diff(np.array(rec.requested)[:, EXTRUDER]) > 0)[::25]
    layers = {round(float(z), 3) for z in nozzle(rec, extruding)[:, 2]}
    assert layers == {300.3, 300.6, 300.9, 301.2, 301.5}  # one layer a pass
    # Interrupted in the third pass, resumed: the loop goes on with the passes it had left.
    record = interrupted(LOOPED, 6000)
    assert record["resume"]["modal"]["loops"] and record["resume"]["modal"]["loops"][0]["remaining"] == 2
    resume_e = record["resume"]["point_mm"][3]
    driver, rec = restarted(LOOPED, record)
    run_to_end(driver)
    assert driver.machine.state.state is State.IDLE and driver.machine.state.reason is None
    assert driver.written()[EXTRUDER] == pytest.approx(20.0 - resume_e, abs=1e-6)
    np.testing.assert_allclose(nozzle(rec, slice(-1, None))[0], [-20.0, -20.0, BED_Z_MM + 20.0], atol=1e-3)


@pytest.mark.parametrize(("edit", "message"), [
    (lambda r: r["resume"].update(offset=10**12), "not in its"),
    (lambda r: r["resume"].update(position=[0.0, 0.0, -700.0, 0.0]), "outside the build volume"),
    (lambda r: r["resume"].update(position=[float("nan"), 0.0, 300.0, 0.0]), "outside the build volume"),
])
def test_a_journal_record_that_does_not_fit_the_job_is_refused_before_anything_moves(
        edit: Callable[[dict[str, Any]], None], message: str) -> None:
    program, _ = tower()
    record = interrupted(program, 3000)
    edit(record)
    with pytest.raises(JobError, match=message):
        restarted(program, record)
