"""The machine in-process: faults stop motion in a controlled way, say why, and lose no job."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from tests.machine_util import Driver, printer9_sweep, sweep, two_axis_settings
from tether.daemon.machine import NotAtRest
from tether.daemon.sim.transport import SimTransport
from tether.daemon.state import Event, IllegalTransition, State

PROGRAM = sweep({"x": 80.0, "a": 0.9}, {"x": -80.0, "a": -0.9}, repeat=3)


def running(program: str = PROGRAM) -> Driver:
    driver = Driver(two_axis_settings())
    driver.load(program)
    driver.machine.fire(Event.START)
    driver.tick(150)  # well under way
    return driver


def sim(driver: Driver) -> SimTransport:
    transport = driver.machine.slots[0].transport
    assert isinstance(transport, SimTransport)
    return transport


def test_a_vanished_device_faults_brakes_and_keeps_the_job() -> None:
    driver = running()
    moving = np.abs(driver.machine.limiter.velocity).max()
    assert moving > 0
    sim(driver).vanish("serial port closed")
    driver.tick()
    machine = driver.machine
    assert machine.state.state is State.FAULT
    assert machine.state.reason == "sim: serial port closed"
    with pytest.raises(NotAtRest):  # still braking
        machine.fire(Event.CLEAR)
    driver.tick(200)
    assert machine.limiter.at_rest
    asyncio.run(machine.recover_transports())
    assert machine.fire(Event.CLEAR)[1] is State.READY  # the job survived the fault
    machine.fire(Event.RESUME)
    before = driver.written()
    driver.tick(50)
    assert driver.written() != before  # and runs again


def _fault_and_clear(driver: Driver) -> None:
    machine = driver.machine
    sim(driver).vanish("cable unplugged")
    driver.tick(300)
    asyncio.run(machine.recover_transports())
    assert machine.fire(Event.CLEAR)[1] is State.READY


def test_in_ready_after_a_fault_resume_continues_and_start_runs_from_the_start() -> None:
    driver = running()
    machine = driver.machine
    whole = machine.planner.progress()[1]
    driver.tick(1500)  # a few waypoints done
    _fault_and_clear(driver)
    rest = machine.planner.progress()[1]
    assert rest < whole - 2.0  # the planner rejoined the rest of the job
    machine.fire(Event.RESUME)
    driver.tick(10)
    assert machine.planner.progress()[1] == rest  # what was done stays done

    _fault_and_clear(driver)
    machine.fire(Event.START)
    reached, duration, _ = machine.planner.progress()
    assert reached == 0.0 and duration > rest + 2.0  # the whole job again, from its first move
    driver.tick(10)
    assert machine.state.state is State.RUNNING


def test_a_planner_error_is_a_fault_not_a_crash(monkeypatch: pytest.MonkeyPatch) -> None:
    driver = running()

    def broken(*args: object) -> None:
        raise ZeroDivisionError("bad maths")

    monkeypatch.setattr(driver.machine.planner, "step", broken)
    driver.tick()
    assert driver.machine.state.state is State.FAULT
    assert driver.machine.state.reason == "planner error: bad maths"


def test_a_setpoint_out_of_range_is_refused_naming_the_axis(monkeypatch: pytest.MonkeyPatch) -> None:
    driver = running()
    real_step = driver.machine.planner.step

    def overshoot(*args: object) -> object:
        result = real_step(*args)  # type: ignore[arg-type]
        result.position[1] = 1.5  # the rotary axis' range ends at 1 rad
        return result

    monkeypatch.setattr(driver.machine.planner, "step", overshoot)
    before = driver.written()
    driver.tick()
    assert driver.machine.state.state is State.FAULT
    assert driver.machine.state.reason is not None
    assert driver.machine.state.reason.startswith("limit: a: setpoint above the maximum 1 rad")
    assert driver.written()[1] <= 1.0 and driver.written() != before  # braking, within range


def test_estop_cuts_the_drives_at_once_and_freezes_setpoints() -> None:
    driver = running()
    driver.machine.estop("button")
    assert not sim(driver).powered
    frozen = driver.written()
    driver.tick(20)
    assert driver.written() == frozen
    with pytest.raises(IllegalTransition):
        driver.machine.fire(Event.START)
    asyncio.run(driver.machine.recover_transports())
    assert sim(driver).powered
    assert driver.machine.fire(Event.CLEAR)[1] is State.READY


def test_stop_decelerates_then_ends_the_job() -> None:
    driver = running()
    driver.machine.fire(Event.STOP)
    assert driver.machine.state.state is State.STOPPING
    driver.tick(400)
    assert driver.machine.state.state is State.IDLE
    assert driver.machine.planner.job is None


def test_a_job_runs_to_its_end_on_the_thesis_printer() -> None:
    driver = Driver(printer9_sweep())
    cables = {f"cable{i}": 2000.0 + 10 * i for i in range(1, 10)}
    driver.load(sweep(cables))
    driver.machine.fire(Event.START)
    driver.tick(3000)
    assert driver.machine.state.state is State.IDLE
    assert driver.written()[:9] == pytest.approx(list(cables.values()))
    feedback = driver.machine.feedback.position[:9]  # the simulated winches followed
    assert feedback == pytest.approx(list(cables.values()), abs=0.01)


def test_start_without_a_job_is_illegal() -> None:
    driver = Driver(two_axis_settings())
    with pytest.raises(IllegalTransition, match="cannot start while idle"):
        driver.machine.fire(Event.START)


def test_clear_after_estop_keeps_the_progress_of_the_job() -> None:
    waypoints = [{"x": 40.0 + i, "a": 0.1 * (i % 3)} for i in range(8)]
    driver = Driver(two_axis_settings())
    driver.load(sweep(*waypoints))
    machine = driver.machine
    machine.fire(Event.START)
    total = machine.planner.progress()[1]
    driver.tick(int(0.6 * total / driver.period_s))
    reached_before, _, _ = machine.planner.progress()
    machine.estop("button")
    asyncio.run(machine.recover_transports())
    machine.fire(Event.CLEAR)
    reached_after, duration_after, _ = machine.planner.progress()
    # Only the move that was under way starts again; everything before it stays done.
    assert reached_after > 0.5 * reached_before
    assert duration_after < 1.1 * total
    machine.fire(Event.START)
    driver.tick(int(total / driver.period_s))
    assert machine.state.state is State.IDLE
    assert driver.written() == pytest.approx([waypoints[-1]["x"], waypoints[-1]["a"]])


def test_an_error_outside_the_planner_cuts_the_drives_and_the_tick_goes_on(monkeypatch: pytest.MonkeyPatch) -> None:
    driver = running()
    driver.machine.fault("test")

    def broken(dt_s: float) -> None:
        raise RuntimeError("brake bug")

    monkeypatch.setattr(driver.machine.limiter, "brake", broken)
    driver.tick()  # does not raise
    assert driver.machine.state.state is State.ESTOP
    assert driver.machine.state.reason == "test; then e-stop: internal error in the tick: brake bug"
    assert not sim(driver).powered
    driver.tick(5)
