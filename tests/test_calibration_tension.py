"""Calibration's torque mode in the machine (in-process, ticking in real time against the ODrive CAN simulator with
a true cable machine behind it): the cables held at a tension, the limits layer watching their feedback, and every
way out of torque mode holding position where the encoders are, or cutting the drives."""

from __future__ import annotations

import asyncio
import time
import tomllib
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.machine_util import printer9
from tether.daemon.loop import TickInfo
from tether.daemon.machine import Machine
from tether.daemon.settings import Settings, parse_settings
from tether.daemon.sim.odrive_can import OdriveCanSimulator
from tether.daemon.simulators import SimulatorHost
from tether.daemon.state import Event, State
from tether.daemon.tension import NoTorqueMode, TensionRefused
from tether.daemon.transports import cansimple as cs
from tether.planners.base import JobSource

CONFIG = Path(__file__).resolve().parent.parent / "examples" / "printer9-can.toml"
CABLES = [f"cable{i}" for i in range(1, 10)]
TENSION_N = 10.0
#: cable3's encoder reads 6 mm long: tight, the cables read otherwise than in position control at home.
TRUTH = {"zero_offset_mm": {"cable3": 6.0}, "stiffness_n_per_mm_m": 150.0}


def settings_with(truth: dict[str, Any] = TRUTH, **axis: dict[str, float]) -> Settings:
    data = tomllib.loads(CONFIG.read_text())
    data["transports"]["winches"]["options"]["truth"] = truth
    for name, fields in axis.items():
        data["axes"][name].update(fields)
    return parse_settings(data, "printer9-can (tension test)")


class Rig:
    """A machine over CAN against the simulator, ticked at its loop rate on the running event loop."""

    def __init__(self, machine: Machine, sim: OdriveCanSimulator) -> None:
        self.machine, self.sim = machine, sim
        self.index = 0
        self.period_s = 1.0 / machine.rate_hz

    async def run(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.index += 1
            ns = time.monotonic_ns()
            self.machine.tick(TickInfo(self.index, ns, ns, self.period_s, 0))
            await asyncio.sleep(self.period_s)

    async def until(self, what: str, done: Callable[[], bool], timeout_s: float = 3.0) -> None:
        end = time.monotonic() + timeout_s
        while not done():
            assert time.monotonic() < end, f"not within {timeout_s} s: {what} ({self.machine.state.reason})"
            await self.run(self.period_s)

    def feedback(self) -> np.ndarray:
        return self.machine.feedback.position[:9].copy()

    def modes(self) -> set[str]:
        return {f"{cs.state_name(n.state)}/{cs.ControlMode(n.control_mode).name}" for n in self.sim.nodes}


@asynccontextmanager
async def rig(settings: Settings) -> AsyncIterator[Rig]:
    host = SimulatorHost()
    prepared = await host.prepare(settings)
    await host.commit(prepared)
    sim = host.running["winches"].simulator
    assert isinstance(sim, OdriveCanSimulator)
    machine = Machine(prepared.settings)
    await machine.open()
    try:
        r = Rig(machine, sim)
        await r.run(0.1)
        yield r
    finally:
        await machine.close()
        await host.stop()


def run(body: Callable[[], Awaitable[None]]) -> None:
    asyncio.run(asyncio.wait_for(body(), 30.0))


def test_tension_reads_the_tight_cables_and_release_holds_them_where_they_are() -> None:
    async def body() -> None:
        async with rig(settings_with()) as r:
            before = r.feedback()
            r.machine.tension(CABLES, TENSION_N, 100.0)
            await r.run(0.3)
            tight = r.feedback()
            assert r.modes() == {"CLOSED_LOOP_CONTROL/TORQUE"}
            # The true machine's cables, tight where the effector hung (the oracle: cable_truth's model).
            assert r.sim.winches is not None
            truth = r.sim.winches.truth
            held = truth.pose(truth.free_lengths(before))
            np.testing.assert_allclose(tight, truth.tight_readings(held, TENSION_N), atol=1e-3)
            assert np.max(np.abs(tight - before)) > 1.0
            # The setpoints follow the encoders, so that going back to position control moves nothing.
            np.testing.assert_allclose(r.machine.limiter.position[:9], tight, atol=1e-9)
            assert r.machine.state.state is State.IDLE
            assert r.machine.release()
            await r.run(0.3)
            assert r.modes() == {"CLOSED_LOOP_CONTROL/POSITION"}
            np.testing.assert_allclose(r.feedback(), tight, atol=1e-3)
            assert r.machine.tensioned is None and not r.machine.release()

    run(body)


def test_tension_is_refused_while_a_job_runs_and_moves_are_refused_while_tensioned() -> None:
    async def body() -> None:
        async with rig(settings_with()) as r:
            machine = r.machine
            machine.begin(machine.planner.prepare(JobSource(name="lift", text="G1 Z700 F600\nG1 Z710\n")))
            machine.fire(Event.START)
            await r.run(0.05)
            with pytest.raises(TensionRefused, match="cannot tension the cables while running: only from idle or "
                                                     "ready, with no job running"):
                machine.tension(CABLES, TENSION_N, 100.0)
            machine.fire(Event.STOP)
            await r.until("the job stopped", lambda: machine.state.state is State.IDLE)
            machine.tension(CABLES, TENSION_N, 100.0)
            with pytest.raises(TensionRefused, match="cannot load while the cables are tensioned"):
                machine.begin(machine.planner.prepare(JobSource(name="lift", text="G1 Z600\n")))
            with pytest.raises(TensionRefused, match="already tensioned"):
                machine.tension(CABLES, TENSION_N, 100.0)
            await r.run(0.1)
            assert r.modes() == {"CLOSED_LOOP_CONTROL/TORQUE"}

    run(body)


def test_a_transport_without_torque_mode_is_refused_by_name() -> None:
    with pytest.raises(NoTorqueMode, match=r"transport winches \(sim\) has no torque mode") as caught:
        Machine(printer9()).tension(CABLES, TENSION_N, 100.0)
    assert caught.value.field == "transports.winches.kind"
    relay = tomllib.loads((CONFIG.parent / "printer9.toml").read_text())
    with pytest.raises(NoTorqueMode, match=r"transport winches \(arduino_uart\) has no torque mode"):
        Machine(parse_settings(relay, "printer9")).tension(CABLES, TENSION_N, 100.0)


def test_feedback_past_a_limit_while_tensioned_faults_and_holds_position_there() -> None:
    async def body() -> None:
        home = settings_with().axes["cable3"].limits().home
        async with rig(settings_with(cable3={"max_mm": home + 2.0})) as r:
            r.machine.tension(CABLES, TENSION_N, 100.0)
            await r.until("a fault", lambda: r.machine.state.state is State.FAULT)
            reason = r.machine.state.reason or ""
            assert reason.startswith("calibration: cable3: feedback 18") and "above the maximum" in reason, reason
            assert "while tensioned" in reason
            await r.run(0.2)
            assert r.modes() == {"CLOSED_LOOP_CONTROL/POSITION"}  # held, not pulling, not cut
            held = r.feedback()
            assert held[2] > home + 2.0  # where the encoder is: not yanked back inside the limit
            np.testing.assert_allclose(r.machine.limiter.position[:9], held, atol=1e-3)
            await r.run(0.2)
            np.testing.assert_allclose(r.feedback(), held, atol=1e-3)

    run(body)


def test_a_cable_faster_than_the_bound_while_tensioned_faults() -> None:
    async def body() -> None:
        async with rig(settings_with({**TRUTH, "encoder_noise_mm": 0.05})) as r:
            r.machine.tension(CABLES, TENSION_N, 0.2)  # 0.05 mm of noise at 100 estimates a second is faster
            await r.until("a fault", lambda: r.machine.state.state is State.FAULT)
            assert "while tensioned (calibration.max_speed_mm_s 0.2)" in (r.machine.state.reason or "")
            await r.run(0.1)
            assert r.modes() == {"CLOSED_LOOP_CONTROL/POSITION"}

    run(body)


def test_estop_while_tensioned_cuts_the_drives_and_clear_starts_from_where_the_axes_are() -> None:
    async def body() -> None:
        async with rig(settings_with()) as r:
            r.machine.tension(CABLES, TENSION_N, 100.0)
            await r.run(0.2)
            r.machine.estop("test")
            assert r.machine.tensioned is None
            await r.run(0.1)
            assert {n.state for n in r.sim.nodes} == {cs.AxisState.IDLE}  # nothing pulls
            await r.machine.recover_transports()
            r.machine.fire(Event.CLEAR)
            await r.run(0.2)
            assert r.modes() == {"CLOSED_LOOP_CONTROL/POSITION"}
            np.testing.assert_allclose(r.machine.limiter.position[:9], r.feedback(), atol=1e-3)

    run(body)


def test_closing_while_tensioned_leaves_no_winch_pulling() -> None:
    async def body() -> None:
        async with rig(settings_with()) as r:
            r.machine.tension(CABLES, TENSION_N, 100.0)
            await r.run(0.2)
            await r.machine.close()
            await asyncio.sleep(0.05)
            assert r.modes() == {"IDLE/POSITION"}

    run(body)
