"""Calibration's torque mode in the machine (in-process, ticking in real time against a protocol simulator with a
true cable machine behind it: printer9's winches over ODrive CAN, and over the Arduino relay): the cables held at a
tension, the limits layer watching their feedback, and every way out of torque mode holding position where the
encoders are, or cutting the drives."""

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
from tether.daemon.sim.cable_truth import TorqueWinches
from tether.daemon.sim.odrive_can import OdriveCanSimulator
from tether.daemon.sim.relay_sim import RelaySimulator
from tether.daemon.simulators import SimulatorHost
from tether.daemon.state import Event, State
from tether.daemon.tension import NoTorqueMode, TensionRefused
from tether.daemon.transports import relay_protocol as rp
from tether.planners.base import JobSource

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
CONFIG = EXAMPLES / "printer9-can.toml"
#: printer9's winches by transport kind: the settings, and what the simulator's state calls each winch's device.
TRANSPORTS = {"odrive_can": (CONFIG, "nodes"), "arduino_uart": (EXAMPLES / "printer9.toml", "slots")}
#: printer9's drums: 125.66 mm of cable a turn.
TURNS_PER_MM = 0.0079577
#: How far a held axis may be from where it was told to hold (mm): CAN's Set_Input_Pos carries an f32 of turns;
#: the relay's `p` lines 4 decimals of a turn, so a position is held to within half of 1e-4 turn (6.3 µm).
HELD_WITHIN_MM = {"odrive_can": 1e-3, "arduino_uart": 0.5 * 10.0 ** -rp.POS_DECIMALS / TURNS_PER_MM + 1e-6}
CABLES = [f"cable{i}" for i in range(1, 10)]
TENSION_N = 10.0
#: cable3's encoder reads 6 mm long: tight, the cables read otherwise than in position control at home.
TRUTH = {"zero_offset_mm": {"cable3": 6.0}, "stiffness_n_per_mm_m": 150.0}


@pytest.fixture(params=sorted(TRANSPORTS))
def kind(request: pytest.FixtureRequest) -> str:
    name: str = request.param
    return name


def settings_with(kind: str, truth: dict[str, Any] = TRUTH, **axis: dict[str, float]) -> Settings:
    config, _ = TRANSPORTS[kind]
    data = tomllib.loads(config.read_text())
    data["transports"]["winches"]["options"]["truth"] = truth
    for name, fields in axis.items():
        data["axes"][name].update(fields)
    return parse_settings(data, f"{config.name} (tension test)")


class Rig:
    """A machine against the winches' simulator, ticked at its loop rate on the running event loop."""

    def __init__(self, machine: Machine, sim: OdriveCanSimulator | RelaySimulator, devices: str) -> None:
        self.machine, self.sim, self.devices = machine, sim, devices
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
        """Each winch's axis state and control mode, as the simulated devices show them."""
        return {f"{d['state']}/{d['control_mode']}" for d in self.sim.state()[self.devices].values()}

    @property
    def winches(self) -> TorqueWinches:
        assert self.sim.winches is not None
        return self.sim.winches


@asynccontextmanager
async def rig(settings: Settings) -> AsyncIterator[Rig]:
    host = SimulatorHost()
    prepared = await host.prepare(settings)
    await host.commit(prepared)
    sim = host.running["winches"].simulator
    assert isinstance(sim, OdriveCanSimulator | RelaySimulator)
    machine = Machine(prepared.settings)
    await machine.open()
    try:
        r = Rig(machine, sim, TRANSPORTS[settings.transports["winches"].kind][1])
        await r.run(0.1)
        yield r
    finally:
        await machine.close()
        await host.stop()


def run(body: Callable[[], Awaitable[None]]) -> None:
    asyncio.run(asyncio.wait_for(body(), 30.0))


def test_tension_reads_the_tight_cables_and_release_holds_them_where_they_are(kind: str) -> None:
    async def body() -> None:
        async with rig(settings_with(kind)) as r:
            before = r.feedback()
            # The true machine's cables, tight where the effector hung (the oracle: cable_truth's model).
            truth = r.winches.truth
            expected = truth.tight_readings(truth.pose(truth.free_lengths(before)), TENSION_N)
            assert np.max(np.abs(expected - before)) > 1.0  # the true cables are not where the settings put them
            r.machine.tension(CABLES, TENSION_N, 100.0)
            await r.until("the cables tight", lambda: np.allclose(r.feedback(), expected, atol=1e-3))
            tight = r.feedback()
            assert r.modes() == {"CLOSED_LOOP_CONTROL/torque"}
            # The setpoints follow the encoders, so that going back to position control moves nothing.
            np.testing.assert_allclose(r.machine.limiter.position[:9], tight, atol=1e-9)
            assert r.machine.state.state is State.IDLE
            assert r.machine.release()
            await r.until("position control", lambda: r.modes() == {"CLOSED_LOOP_CONTROL/position"})
            await r.run(0.3)  # and it stays where it is
            np.testing.assert_allclose(r.feedback(), tight, atol=HELD_WITHIN_MM[kind])
            assert r.machine.tensioned is None and not r.machine.release()

    run(body)


def test_tension_is_refused_while_a_job_runs_and_moves_are_refused_while_tensioned(kind: str) -> None:
    async def body() -> None:
        async with rig(settings_with(kind)) as r:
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
            assert r.modes() == {"CLOSED_LOOP_CONTROL/torque"}

    run(body)


def test_a_transport_without_torque_mode_is_refused_by_name() -> None:
    with pytest.raises(NoTorqueMode, match=r"transport winches \(sim\) has no torque mode") as caught:
        Machine(printer9()).tension(CABLES, TENSION_N, 100.0)
    assert caught.value.field == "transports.winches.kind"
    assert "over CAN or the Arduino relay: odrive_can, arduino_uart" in str(caught.value)
    # The relay has torque mode: printer9's winches are refused only while their link is down.
    relay = tomllib.loads((CONFIG.parent / "printer9.toml").read_text())
    with pytest.raises(TensionRefused, match=r"^transport winches is closed$") as refused:
        Machine(parse_settings(relay, "printer9")).tension(CABLES, TENSION_N, 100.0)
    assert not isinstance(refused.value, NoTorqueMode)


def test_feedback_past_a_limit_while_tensioned_faults_and_holds_position_there(kind: str) -> None:
    async def body() -> None:
        home = settings_with(kind).axes["cable3"].limits().home
        async with rig(settings_with(kind, cable3={"max_mm": home + 2.0})) as r:
            r.machine.tension(CABLES, TENSION_N, 100.0)
            await r.until("a fault", lambda: r.machine.state.state is State.FAULT)
            reason = r.machine.state.reason or ""
            assert reason.startswith("calibration: cable3: feedback 18") and "above the maximum" in reason, reason
            assert "while tensioned" in reason
            await r.run(0.2)
            assert r.modes() == {"CLOSED_LOOP_CONTROL/position"}  # held, not pulling, not cut
            held = r.feedback()
            assert held[2] > home + 2.0  # where the encoder is: not yanked back inside the limit
            np.testing.assert_allclose(r.machine.limiter.position[:9], held, atol=HELD_WITHIN_MM[kind])
            await r.run(0.2)
            np.testing.assert_allclose(r.feedback(), held, atol=HELD_WITHIN_MM[kind])

    run(body)


def test_a_cable_faster_than_the_bound_while_tensioned_faults(kind: str) -> None:
    async def body() -> None:
        async with rig(settings_with(kind, {**TRUTH, "encoder_noise_mm": 0.05})) as r:
            r.machine.tension(CABLES, TENSION_N, 0.2)  # 0.05 mm of noise at 100 readings a second is faster
            await r.until("a fault", lambda: r.machine.state.state is State.FAULT)
            assert "while tensioned (calibration.max_speed_mm_s 0.2)" in (r.machine.state.reason or "")
            await r.until("position control", lambda: r.modes() == {"CLOSED_LOOP_CONTROL/position"})

    run(body)


def test_estop_while_tensioned_cuts_the_drives_and_clear_starts_from_where_the_axes_are(kind: str) -> None:
    async def body() -> None:
        async with rig(settings_with(kind)) as r:
            r.machine.tension(CABLES, TENSION_N, 100.0)
            await r.run(0.2)
            r.machine.estop("test")
            assert r.machine.tensioned is None
            await r.until("every winch idle", lambda: r.modes() == {"IDLE/torque"})  # nothing pulls
            await r.machine.recover_transports()
            r.machine.fire(Event.CLEAR)
            await r.run(0.2)
            assert r.modes() == {"CLOSED_LOOP_CONTROL/position"}
            np.testing.assert_allclose(r.machine.limiter.position[:9], r.feedback(), atol=HELD_WITHIN_MM[kind])

    run(body)


def test_closing_while_tensioned_leaves_no_winch_pulling(kind: str) -> None:
    async def body() -> None:
        async with rig(settings_with(kind)) as r:
            r.machine.tension(CABLES, TENSION_N, 100.0)
            await r.run(0.2)
            await r.machine.close()
            end = time.monotonic() + 3.0
            while r.modes() != {"IDLE/position"}:  # closed: nothing ticks now, the devices are watched
                assert time.monotonic() < end, f"the winches are {r.modes()}, not idle in position control"
                await asyncio.sleep(0.01)

    run(body)
