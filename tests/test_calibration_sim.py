"""The ODrive CAN simulator with a true cable machine behind it: torque mode, as a calibration collects in it.

The host side here is plain python-can on the simulator's virtual bus, frames as devices.md documents them: each
node to closed loop, Set_Controller_Mode(torque, passthrough), Set_Input_Torque; the encoder estimates then show
each cable's length, tight at the tension the torque makes, with the effector held where it hung. A winch pulls with
the torque that reels in: negative on printer9, whose motors turn forward as they pay out."""

from __future__ import annotations

import asyncio
import math
from pathlib import Path

import can
import numpy as np
import pytest

from tether.daemon.plugins import transport_class
from tether.daemon.settings import load_settings
from tether.daemon.sim.cable_truth import TrueMachine
from tether.daemon.sim.odrive_can import OdriveCanSimulator
from tether.daemon.sim.truth_options import TruthOptions
from tether.daemon.transports import cansimple as cs
from tether.daemon.transports.base import TransportError, bound_axes
from tether.daemon.transports.odrive_can import OdriveCanOptions, OdriveCanTransport
from tether.planners.gcode.options import GcodeOptions

CONFIG = Path(__file__).resolve().parent.parent / "examples" / "printer9-can.toml"
TENSION_N = 10.0
TRUTH = {"anchor_error_mm": {"cable1": [30.0, -20.0, 10.0], "cable8": [-25.0, 15.0, 35.0]},
         "zero_offset_mm": {"cable3": 12.5, "cable9": -7.0}, "stiffness_n_per_mm_m": 150.0}


def simulator(truth: dict[str, object] | None = TRUTH) -> tuple[OdriveCanSimulator, list[str]]:
    settings = load_settings(CONFIG)
    section = settings.transports["winches"]
    options = OdriveCanOptions.model_validate({**section.options, "truth": truth})
    axes = [b for _, b in bound_axes(settings.axes, "winches")]
    sim = OdriveCanTransport.simulator("winches", options, axes, settings)
    assert isinstance(sim, OdriveCanSimulator)
    return sim, [a.name for a in axes]


async def torque_readings(sim: OdriveCanSimulator, torque_nm: list[float]) -> dict[int, float]:
    options = await sim.start()
    bus = can.Bus(interface="virtual", channel=options.channel)
    try:
        for node in sim.nodes:
            bus.send(can.Message(arbitration_id=cs.can_id(node.node_id, cs.Cmd.SET_AXIS_STATE),
                                 data=cs.encode_axis_state(cs.AxisState.CLOSED_LOOP_CONTROL), is_extended_id=False))
        for node, torque in zip(sim.nodes, torque_nm, strict=True):
            bus.send(can.Message(arbitration_id=cs.can_id(node.node_id, cs.Cmd.SET_CONTROLLER_MODE),
                                 data=cs.encode_controller_mode(cs.ControlMode.TORQUE, cs.InputMode.PASSTHROUGH),
                                 is_extended_id=False))
            bus.send(can.Message(arbitration_id=cs.can_id(node.node_id, cs.Cmd.SET_INPUT_TORQUE),
                                 data=cs.encode_input_torque(torque), is_extended_id=False))
        await asyncio.sleep(0.1)
        while bus.recv(0.0) is not None:  # what was sent before the torque took hold
            pass
        await asyncio.sleep(0.05)
        turns: dict[int, float] = {}
        while (msg := bus.recv(0.0)) is not None:
            node_id, cmd = cs.split_id(msg.arbitration_id)
            if cmd == cs.Cmd.GET_ENCODER_ESTIMATES:
                turns[node_id] = cs.decode_estimates(bytes(msg.data))[0]
        return turns
    finally:
        bus.shutdown()
        await sim.stop()


def test_torque_mode_reads_the_true_cables_tight_at_their_tension() -> None:
    sim, names = simulator()
    settings = load_settings(CONFIG)
    radius_m = [1.0 / (2 * math.pi * settings.axes[n].turns_per_unit()) / 1000.0 for n in names]
    turns = asyncio.run(torque_readings(sim, [-TENSION_N * r for r in radius_m]))
    assert sorted(turns) == sorted(n.node_id for n in sim.nodes)
    read_mm, _ = sim.turns.from_turns(np.array([turns[n.node_id] for n in sim.nodes]), np.zeros(len(names)))
    truth = TrueMachine(GcodeOptions.model_validate(settings.planner.options), TruthOptions.model_validate(TRUTH))
    # Held where it hung from the cables at home when the winches let go of position control.
    held = truth.pose(truth.free_lengths(np.array([settings.axes[n].home_mm for n in names])))  # type: ignore[union-attr]
    assert sim.winches is not None and sim.winches.held is not None
    np.testing.assert_allclose(sim.winches.held, held, atol=1e-6)
    expected = truth.tight_readings(held, TENSION_N)
    np.testing.assert_allclose(read_mm, expected, atol=1e-3)
    # cable3's reading: its free length (the distance, less the stretch at 10 N) plus its encoder's zero error.
    free = truth.geometry.lengths(held[None, :])[0][2] / (1.0 + TENSION_N / (1000.0 * 150.0))
    assert read_mm[2] - free == pytest.approx(12.5, abs=1e-3)


@pytest.mark.parametrize("config", [CONFIG, CONFIG.parent / "printer9.toml"], ids=["odrive_can", "arduino_uart"])
def test_a_truth_without_the_gcode_planner_or_with_unknown_cables_is_refused(config: Path) -> None:
    settings = load_settings(config)
    section = settings.transports["winches"]
    cls = transport_class(section.kind)
    axes = [b for _, b in bound_axes(settings.axes, "winches")]
    unknown = cls.Options.model_validate({**section.options, "truth": {"zero_offset_mm": {"cable10": 1.0}}})
    with pytest.raises(TransportError, match=r"^transports\.winches\.options\.truth: truth names cables the "
                                             "planner does not have: cable10$"):
        cls.simulator("winches", unknown, axes, settings)
    options = cls.Options.model_validate({**section.options, "truth": {}})
    with pytest.raises(TransportError, match="a true machine needs the G-code planner's settings"):
        cls.simulator("winches", options, axes, None)
    with pytest.raises(ValueError, match=r"^winches: a true machine needs every cable on this transport \(cable9 "
                                         r"are not\)$"):
        cls.simulator("winches", options, axes[:8], settings)


def test_the_transport_holds_tension_then_position_without_moving() -> None:
    """OdriveCanTransport.hold_tension / hold_position against the simulator: in torque mode the axes' feedback is
    the cables' tight lengths; back in position control they stay where the encoders were."""
    sim, names = simulator()
    settings = load_settings(CONFIG)
    truth = TrueMachine(GcodeOptions.model_validate(settings.planner.options), TruthOptions.model_validate(TRUTH))
    axes = [b for _, b in bound_axes(settings.axes, "winches")]

    async def run() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        options = await sim.start()
        transport = OdriveCanTransport("winches", options, axes)
        try:
            await transport.open()
            before, _ = transport.feedback()
            transport.hold_tension(np.full(len(names), TENSION_N))
            await asyncio.sleep(0.2)
            tight, _ = transport.feedback()
            transport.hold_position(tight)
            await asyncio.sleep(0.2)
            after, _ = transport.feedback()
            assert transport.reason is None
            return before, tight, after
        finally:
            await transport.close()
            await sim.stop()

    before, tight, after = asyncio.run(run())
    held = truth.pose(truth.free_lengths(before))
    np.testing.assert_allclose(tight, truth.tight_readings(held, TENSION_N), atol=1e-3)
    assert np.max(np.abs(tight - before)) > 1.0  # the true cables are not where the settings put them
    np.testing.assert_allclose(after, tight, atol=1e-3)
    assert all(n.control_mode == cs.ControlMode.POSITION for n in sim.nodes)
