"""The G-code planner in the machine: jobs on printer9, live speed and trims, pause, reverse, stop, M112, and
programs that are refused at load."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.gcode_util import HOME, SQUARE, Recorder, distance_to_path, new_driver, square_path
from tests.machine_util import Driver
from tether.daemon.settings import SettingsError
from tether.daemon.state import Event, State
from tether.planners.base import JobError, JobSource


def run_job(driver: Driver, program: str = SQUARE, ticks: int = 20000) -> None:
    driver.load(program)
    driver.machine.fire(Event.START)
    for _ in range(ticks):
        driver.tick()
        if driver.machine.state.state not in (State.RUNNING, State.PAUSED, State.REVERSING, State.STOPPING):
            return


def effector_points(rec: Recorder) -> np.ndarray:
    return np.array(rec.points)[:, :3]


def test_a_job_runs_to_its_end_on_the_path_within_the_limits() -> None:
    driver = new_driver()
    rec = Recorder(driver)
    run_job(driver)
    m = driver.machine
    assert m.state.state is State.IDLE and m.state.reason is None
    requested = np.array(rec.requested)
    written = np.array(m.limiter.position)
    np.testing.assert_allclose(requested[-1], written, atol=1e-9)
    # The cables' setpoints are the cable lengths of points on the program's path (FK as the oracle).
    geometry = rec.planner._geometry
    fk = np.array([geometry.position_of(q[:9], HOME) for q in requested[::10]])
    assert distance_to_path(fk, square_path()).max() < 0.05
    # Each cable within its speed and acceleration limits, from the requests (the limiter had nothing to fix).
    dt = driver.period_s
    v = np.diff(requested[:, :9], axis=0) / dt
    assert np.abs(v).max() <= 400.0
    acc = np.diff(v, axis=0) / dt
    assert np.percentile(np.abs(acc).max(axis=1), 99) <= 3000.0
    # The extruder ends at the program's net extrusion: 2 + 2 + 3 + 2 - 1.
    assert written[9] == pytest.approx(8.0)


def test_begin_reads_nothing_and_the_job_starts_on_its_path_once_pump_has_read_it() -> None:
    """begin runs between two ticks in the real-time core: it reads no line of the program (the first lines of a
    slicer's file took 2-4 ms there, a skipped tick at every job's start); the job holds at its start until the
    read-ahead after the next tick has its first segment, then runs from the start of its path to its end."""
    driver = new_driver()
    rec = Recorder(driver)
    driver.load(SQUARE)
    planner = rec.planner
    assert planner._store.count == 0
    m = driver.machine
    m.fire(Event.START)
    driver.tick()
    assert planner._store.count > 0
    # The path starts where the job held: the first segment's start is the origin the cursor stood on.
    np.testing.assert_allclose(planner._store.row(0).start[0], planner._store.origin, atol=1e-9)
    for _ in range(20000):
        driver.tick()
        if m.state.state is not State.RUNNING:
            break
    assert m.state.state is State.IDLE and m.state.reason is None
    fk = np.array([planner._geometry.position_of(q[:9], HOME) for q in np.array(rec.requested)[::10]])
    assert distance_to_path(fk, square_path()).max() < 0.05
    assert m.limiter.position[9] == pytest.approx(8.0)


def test_windows_are_planned_between_ticks_and_the_path_is_kept(monkeypatch: pytest.MonkeyPatch) -> None:
    """A window of 16 segments on a job of about 60: each next window is planned in the slack after a tick, not
    inside it (a re-plan costs about 1 ms of a 4 ms tick), and the path and the limits are the same."""
    from tether.planners.gcode import runner

    driver = new_driver(lookahead_segments=16)
    rec = Recorder(driver)
    in_tick = [False]
    plans = {"tick": 0, "slack": 0}
    segments = [0]
    real_plan, real_step = runner.plan, rec.planner.step

    def counted_plan(*args: object, **kwargs: object) -> object:
        plans["tick" if in_tick[0] else "slack"] += 1
        return real_plan(*args, **kwargs)  # type: ignore[arg-type]

    def step(*args: object) -> object:
        in_tick[0] = True
        segments[0] = max(segments[0], rec.planner._store.count)
        try:
            return real_step(*args)  # type: ignore[arg-type]
        finally:
            in_tick[0] = False

    monkeypatch.setattr(runner, "plan", counted_plan)
    rec.planner.step = step  # type: ignore[method-assign]
    run_job(driver)
    assert driver.machine.state.state is State.IDLE and driver.machine.state.reason is None
    assert segments[0] > 3 * 16  # the job spans several windows
    assert plans["tick"] == 1  # the first window, when the job starts
    assert plans["slack"] >= 3
    assert distance_to_path(effector_points(rec), square_path()).max() < 0.05
    requested = np.array(rec.requested)
    v = np.diff(requested[:, :9], axis=0) / driver.period_s
    assert np.abs(v).max() <= 400.0 * (1 + 1e-9)


def test_speed_factor_takes_effect_at_the_next_tick_and_is_capped() -> None:
    driver = new_driver()
    rec = Recorder(driver)
    driver.load(SQUARE)
    driver.machine.fire(Event.START)
    driver.tick(150)  # on the first side of the square, cruising at F3000 (50 mm/s)
    planner = rec.planner
    before = planner._runner.cursor.speed_mm_s
    assert planner.set_speed(100.0) == planner._opts.max_speed_factor
    driver.tick(1)
    after = planner._runner.cursor.speed_mm_s
    assert after != before  # the new plan is followed from the very next tick
    driver.tick(20000)
    assert driver.machine.state.state is State.IDLE and driver.machine.state.reason is None
    with pytest.raises(JobError, match="positive"):
        planner.set_speed(0.0)


def test_trim_is_ramped_and_lands_exactly() -> None:
    driver = new_driver()
    rec = Recorder(driver)
    driver.load(SQUARE + "G4 S3\n")
    driver.machine.fire(Event.START)
    driver.tick(100)
    rec.planner.trim("cable3", 2.5)
    rec.planner.trim("cable3", 0.5)  # relative: 3.0 in all
    steps = []
    for _ in range(4000):
        driver.tick()
        steps.append(rec.planner._trims.value[2])
    trims = np.array(steps)
    assert trims[-1] == pytest.approx(3.0)
    assert np.abs(np.diff(trims)).max() / driver.period_s <= rec.planner._opts.trim_speed_mm_s * (1 + 1e-9)
    with pytest.raises(JobError, match="beyond the limit"):
        rec.planner.trim("cable3", 50.0)
    with pytest.raises(JobError, match="no cable named"):
        rec.planner.trim("cable99", 1.0)


def test_pause_holds_and_resume_continues_on_the_path() -> None:
    driver = new_driver()
    rec = Recorder(driver)
    driver.load(SQUARE)
    driver.machine.fire(Event.START)
    driver.tick(500)
    driver.machine.fire(Event.PAUSE)
    driver.tick(300)
    assert driver.machine.state.state is State.PAUSED
    held = driver.written()
    driver.tick(50)
    assert driver.written() == held
    driver.machine.fire(Event.RESUME)
    driver.tick(20000)
    assert driver.machine.state.state is State.IDLE and driver.machine.state.reason is None
    assert distance_to_path(effector_points(rec), square_path()).max() < 0.05


def test_reverse_retraces_the_path_and_stops_at_the_start() -> None:
    driver = new_driver()
    rec = Recorder(driver)
    driver.load(SQUARE)
    driver.machine.fire(Event.START)
    driver.tick(900)
    done_before = rec.planner._done_mm()
    driver.machine.fire(Event.REVERSE)
    driver.tick(200)
    assert rec.planner._done_mm() < done_before  # going back along the path
    driver.tick(20000)
    assert driver.machine.state.state is State.PAUSED  # reverse at the job's start pauses there
    assert rec.planner._done_mm() == pytest.approx(0.0, abs=1e-6)
    np.testing.assert_allclose(rec.planner._runner.point()[:3], HOME, atol=1e-3)  # home_mm has 3 decimals
    assert distance_to_path(effector_points(rec), square_path()).max() < 0.05
    driver.machine.fire(Event.RESUME)
    driver.tick(20000)
    assert driver.machine.state.state is State.IDLE


def test_stop_decelerates_and_ends_the_job() -> None:
    driver = new_driver()
    driver.load(SQUARE)
    driver.machine.fire(Event.START)
    driver.tick(600)
    driver.machine.fire(Event.STOP)
    driver.tick(500)
    assert driver.machine.state.state is State.IDLE and driver.machine.planner.job is None


def test_m112_in_the_program_is_an_estop_naming_its_line() -> None:
    driver = new_driver()
    run_job(driver, "G1 Z10 F3000\nM112\nG1 Z50\n")
    assert driver.machine.state.state is State.ESTOP
    assert driver.machine.state.reason == "M112 at line 2"


@pytest.mark.parametrize(("program", "line", "words"), [
    ("G1 X0 Y0 Z1\nG1 X2000\n", 2, "outside the build volume"),
    ("G1 X0 Y0 Z1\nG1 X1 Y1 W3\n", 2, "unknown axis word 'W'"),
    ("G1 X10\nG1 X20 F-5\n", 2, "F must be a positive number"),
    ("G1 Z10\nG1 X" + "9" * 400 + "\n", 2, "column 4: X 99999999999999999999999… is too large a number"),
    ("G1 Z10\nG1 Xnan\n", 2, "column 4: X is not a number: 'NAN'"),
])
def test_bad_programs_are_refused_at_load_naming_the_line(program: str, line: int, words: str) -> None:
    driver = new_driver()
    with pytest.raises(JobError) as caught:
        driver.load(program)
    assert caught.value.line == line and words in str(caught.value)
    assert driver.machine.state.state is State.IDLE  # nothing was loaded; the machine is as it was


def test_a_program_that_moves_nothing_is_refused_at_load() -> None:
    driver = new_driver()
    with pytest.raises(JobError, match="the program moves nothing"):
        driver.load("; heat up only\nM104 S200\nM109 S200\n")
    assert driver.machine.state.state is State.IDLE  # it used to load, then fault at the first tick


def test_points_the_cables_cannot_hold_are_refused_or_reported() -> None:
    # 2.9 m up, 0.8 m under the top anchors, the bottom cables pull down so steeply that 100 N each cannot hold
    # 4 kg against their pull; at 1 m (the home) they can.
    program = "G1 X125 Y105 Z700 F3000\nG1 Z2880\nG1 Z700\n"
    driver = new_driver(tension_max_n=100.0)
    with pytest.raises(JobError, match="line 2: the cables cannot hold the effector"):
        driver.load(program)
    driver = new_driver(tension_max_n=100.0, tension_check="warn")
    driver.load(program)
    job = driver.machine.planner.job
    assert job is not None and job.summary()["warnings"] == {"tension": 1}


commands = st.lists(st.tuples(st.integers(1, 150), st.sampled_from(
    ["speed", "pause", "resume", "reverse", "trim", "nothing"]), st.floats(0.2, 3.0)), min_size=1, max_size=12)


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(commands)
def test_random_commands_keep_the_limits_and_the_path(sequence: list[tuple[int, str, float]]) -> None:
    driver = new_driver()
    rec = Recorder(driver)
    driver.load(SQUARE)
    driver.machine.fire(Event.START)
    m = driver.machine
    for ticks, command, value in sequence:
        driver.tick(ticks)
        state = m.state.state
        if command == "speed":
            rec.planner.set_speed(value)
        elif command == "pause" and m.state.can(Event.PAUSE):
            m.fire(Event.PAUSE)
        elif command == "resume" and m.state.can(Event.RESUME) and state is not State.REVERSING:
            m.fire(Event.RESUME)
        elif command == "reverse" and m.state.can(Event.REVERSE):
            m.fire(Event.REVERSE)
        elif command == "trim":
            rec.planner.trim("cable5", value - 1.5)
        assert m.state.state not in (State.FAULT, State.ESTOP), m.state.reason
    driver.tick(100)
    requested = np.array(rec.requested)
    dt = driver.period_s
    v = np.diff(requested[:, :9], axis=0) / dt
    assert np.abs(v).max() <= 400.0 * (1 + 1e-9)
    assert distance_to_path(effector_points(rec), square_path()).max() < 0.05


@pytest.mark.parametrize(("options", "field", "words"), [
    ({"max_speed_mm_s": 450.0}, "planner.options.max_speed_mm_s", "can move 400 mm/s"),
    ({"home_mm": [0.0, 0.0, 1100.0]}, "planner.options.home_mm", "at the effector's home"),
    ({"extruder_axis": "nozzle"}, "planner.options.extruder_axis", "no axis named 'nozzle'"),
])
def test_settings_the_cables_cannot_follow_are_refused_naming_the_field(options: dict[str, object], field: str,
                                                                      words: str) -> None:
    with pytest.raises(SettingsError) as caught:
        new_driver(**options)
    assert any(path == field and words in reason for path, reason in caught.value.errors), caught.value.errors


def test_the_job_runs_from_the_file_its_preflight_read(tmp_path: Path) -> None:
    """A member of the tether group renamed a refused program over a checked one while it was preflighted, and
    `start` ran the refused one. The job now runs from the very file that was checked, or not at all."""
    driver = new_driver()
    checked, refused = tmp_path / "checked.gcode", tmp_path / "refused.gcode"
    checked.write_text(SQUARE, encoding="utf-8")
    refused.write_text("G1 X0 Y0 Z-250 F600\n", encoding="utf-8")  # far below the build volume
    planner = driver.machine.planner
    job = planner.prepare(JobSource(name="checked", path=str(checked)))
    os.replace(refused, checked)
    with pytest.raises(JobError, match="changed since its preflight"):
        driver.machine.begin(job)
    assert driver.machine.state.state is State.IDLE and planner.job is None

    checked.write_text(SQUARE, encoding="utf-8")
    job = planner.prepare(JobSource(name="checked", path=str(checked)))
    with checked.open("a", encoding="utf-8") as f:
        f.write("G1 X0 Y0 Z-250\n")  # written to in place after its preflight
    with pytest.raises(JobError, match="changed since its preflight"):
        driver.machine.begin(job)

    link = tmp_path / "link.gcode"
    link.symlink_to(checked)
    with pytest.raises(JobError, match="cannot read"):  # never through a symbolic link
        planner.prepare(JobSource(name="link", path=str(link)))
