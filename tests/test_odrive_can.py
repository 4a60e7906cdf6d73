"""The ODrive CAN transport against its node simulator on a python-can virtual bus. What the transport sends is
decoded with cantools and the vendor's DBC, not with the transport's own decoder."""

from __future__ import annotations

import asyncio
import math
import re
from pathlib import Path

import can
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from tests.can_util import (
    DBC,
    HOME_MM,
    NOT_IN_DBC,
    TURNS_PER_MM,
    RawSocketBus,
    Rig,
    cable_axes,
    rig,
    strict_decode,
)
from tests.e2e_util import StartDaemon, allowing_programs, run, until
from tests.gcode_util import SQUARE
from tests.machine_util import EXAMPLES
from tether.daemon.loop import TickInfo
from tether.daemon.machine import Machine
from tether.daemon.settings import SettingsError, load_settings, parse_settings
from tether.daemon.sim.odrive_can import OdriveCanSimulator
from tether.daemon.state import Event, State
from tether.daemon.transports import cansimple as cs
from tether.daemon.transports.base import LinkState, TransportError, bound_axes
from tether.daemon.transports.odrive_can import OdriveCanOptions, OdriveCanTransport
from tether.protocol.client import Client

#: Each test marked with it runs on python-can's virtual bus and on socketcan's path (the raw-socket stand-in).
BUSES = pytest.mark.parametrize("raw_socket", [False, True], ids=["python-can", "socketcan"])


def turns(mm: float) -> float:
    return -2.0 + TURNS_PER_MM * mm


async def drive(r: Rig, mm: float, mm_s: float, ticks: int = 1, dt: float = 0.004) -> None:
    for _ in range(ticks):
        r.transport.write(np.full(len(r.transport.nodes), mm), np.full(len(r.transport.nodes), mm_s), dt)
        r.transport.feedback()
        await asyncio.sleep(dt)


# ----- the wire format, against the DBC ------------------------------------------------------------------------


@given(st.floats(-1e4, 1e4, width=32), st.floats(-100.0, 100.0), st.integers(0, 8))
def test_set_input_pos_payload_matches_the_dbc(pos: float, vel: float, offset: int) -> None:
    buffer = bytearray(b"\xa5" * (offset + 8 + 3))
    cs.pack_input_pos([(buffer, offset)], [pos], [vel])
    assert buffer[:offset] + buffer[offset + 8:] == b"\xa5" * (offset + 3)  # in place, nothing else touched
    payload = bytes(buffer[offset:offset + 8])
    decoded = strict_decode(DBC.get_message_by_name("Set_Input_Pos"), payload)
    assert decoded["Input_Pos"] == pytest.approx(pos, rel=1e-6, abs=1e-6)
    # The int16 feed-forward counts thousandths and saturates at +-32.767 turns/s instead of wrapping.
    assert decoded["Vel_FF"] == pytest.approx(max(-32.767, min(32.767, round(vel * 1000) / 1000)), abs=1e-9)
    assert decoded["Torque_FF"] == 0
    assert cs.decode_input_pos(payload) == pytest.approx((decoded["Input_Pos"], decoded["Vel_FF"], 0.0), abs=1e-12)


@pytest.mark.parametrize(("vel", "count"), [(math.inf, 32767), (-math.inf, -32767), (math.nan, 0), (32.7675, 32767),
                                            (0.0005, 0), (0.0015, 2), (-40.0, -32767)])
def test_feed_forward_rounds_half_to_even_and_saturates(vel: float, count: int) -> None:
    assert cs.feed_forward(vel) == count


@given(st.integers(0, 0xFFFFFFFF), st.sampled_from(list(cs.AxisState)), st.booleans(), st.booleans(), st.booleans())
def test_heartbeat_round_trips_and_matches_the_dbc(error: int, state: int, motor: bool, encoder: bool,
                                                   traj: bool) -> None:
    hb = cs.Heartbeat(error, state, motor, encoder, False, traj)
    data = cs.encode_heartbeat(hb)
    assert cs.decode_heartbeat(data) == hb
    # The DBC declares the state as 32 bits at bit 32; firmware 0.5.6 puts flags in bytes 5-7 (see its NOTICE).
    decoded = strict_decode(DBC.get_message_by_name("Heartbeat"), data)
    assert decoded["Axis_Error"] == error
    assert decoded["Axis_State"] & 0xFF == state


@given(st.sampled_from(list(cs.AxisState)))
def test_set_axis_state_is_the_dbcs_eight_bytes(state: int) -> None:
    assert strict_decode(DBC.get_message_by_name("Set_Axis_State"), cs.encode_axis_state(state)) == {
        "Axis_Requested_State": state}


def test_the_commands_the_dbc_leaves_out_are_the_empty_ones_devices_md_documents() -> None:
    # Estop and Clear_Errors carry no payload on firmware 0.5.x; every other command the transport sends is in the
    # DBC, so the probe checks each frame's length against one of the two.
    assert NOT_IN_DBC == {cs.Cmd.ESTOP: "Estop", cs.Cmd.CLEAR_ERRORS: "Clear_Errors"}


def test_error_bits_are_named() -> None:
    assert cs.error_names(0x140) == "0x00000140 MOTOR_FAILED|ENCODER_FAILED"
    assert cs.error_names(0x4000) == "0x00004000 ESTOP_REQUESTED"
    assert cs.error_names(0x10000002) == "0x10000002 unknown 0x10000002"


def test_bus_ids_are_node_and_command() -> None:
    assert cs.can_id(1, cs.Cmd.SET_INPUT_POS) == 0x2C  # devices.md's own example
    assert cs.split_id(0x2C) == (1, 0x0C)


# ----- the wire budget: devices.md's arithmetic ----------------------------------------------------------------


def test_frame_lengths_with_worst_case_stuffing() -> None:
    assert cs.frame_bits(8) == 135
    assert cs.frame_bits(0) == 55


@pytest.mark.parametrize(("bitrate", "empty", "default"), [(250_000, 205, 95), (500_000, 411, 301),
                                                           (1_000_000, 823, 713)])
def test_budget_reproduces_devices_md(bitrate: int, empty: int, default: int) -> None:
    assert math.floor(cs.max_rate_hz(bitrate, 9, 0.0)) == empty
    feedback = 9 * cs.cyclic_frames_per_s(0.1, 0.01)
    assert feedback == pytest.approx(990.0)
    # devices.md rounds 95.8 Hz at 250k to 96; the floor is what a loop rate must stay under.
    assert math.floor(cs.max_rate_hz(bitrate, 9, feedback)) == default


def test_transport_reports_its_budget() -> None:
    transport = OdriveCanTransport("winches", OdriveCanOptions(bitrate=1_000_000), cable_axes(list(range(9))))
    budget = transport.wire_budget()
    assert math.floor(budget.max_rate_hz) == 713
    assert "990 frames/s" in budget.detail and "713 Hz" in budget.detail


# ----- settings ------------------------------------------------------------------------------------------------


def can_settings(addresses: list[object], **options: object) -> dict[str, object]:
    return {"transports": {"winches": {"kind": "odrive_can", "options": options}},
            "axes": {f"c{i}": {"kind": "linear", "transport": "winches", "address": a, "min_mm": 0.0,
                               "max_mm": 10.0, "max_speed_mm_s": 1.0, "max_accel_mm_s2": 1.0}
                     for i, a in enumerate(addresses)}}


@pytest.mark.parametrize(("addresses", "field", "reason"), [
    ([0, 64], "axes.c1.address", "integer 0..63, not 64"),
    ([3, 3], "axes.c1.address", "node 3 is already axis c0's"),
    ([None], "axes.c0.address", "not None"),
    (["x"], "axes.c0.address", "not 'x'"),
])
def test_node_ids_are_checked_with_the_settings(addresses: list[object], field: str, reason: str) -> None:
    with pytest.raises(SettingsError) as info:
        parse_settings(can_settings(addresses))
    assert any(path == field and reason in why for path, why in info.value.errors), info.value.errors


def test_a_loss_window_too_short_to_count_in_is_refused() -> None:
    with pytest.raises(SettingsError, match=r"loss_window_s \(0.05 s\) must hold at least 10 encoder estimates"):
        parse_settings(can_settings([0], loss_window_s=0.05))


def test_firmware_06_is_another_protocol() -> None:
    with pytest.raises(SettingsError) as info:
        parse_settings(can_settings([0], firmware="0.6"))
    assert info.value.errors[0][0] == "transports.winches.options.firmware"


# ----- start-up, setpoints, idle -------------------------------------------------------------------------------


def test_every_frame_of_a_session_has_the_length_the_vendor_documents() -> None:
    async def body() -> None:
        async with rig([0, 1]) as r:  # start-up
            await drive(r, HOME_MM + 1.0, 10.0, ticks=5)
            r.simulator.inject("axis_error", 1, float(cs.AxisError.MOTOR_FAILED | cs.AxisError.ENCODER_FAILED))
            await faulted(r)  # the transport asks for both error words
            await asyncio.sleep(0.05)
            r.transport.estop()
            r.simulator.inject("clear")
            await r.transport.recover()  # Clear_Errors again, then closed loop
            await r.transport.close()
            # the probe checks each frame's length (DBC, or devices.md for Estop and Clear_Errors) as it decodes
            names = {d.name for d in r.probe.decoded()}
            assert {"Clear_Errors", "Set_Controller_Mode", "Set_Axis_State", "Set_Input_Pos", "Estop",
                    "Get_Motor_Error", "Get_Encoder_Error", "Heartbeat", "Get_Encoder_Estimates"} <= names

    run(body())


@BUSES
def test_start_up_clears_errors_sets_position_mode_then_closed_loop(raw_socket: bool) -> None:
    async def body() -> None:
        async with rig([4, 5, 9], raw_socket=raw_socket) as r:
            assert r.transport.state is LinkState.ACTIVE
            for node in (4, 5, 9):
                sent = [d for d in r.probe.decoded() if d.node == node and d.name != "Heartbeat"
                        and d.name != "Get_Encoder_Estimates"]
                assert [d.name for d in sent[:3]] == ["Clear_Errors", "Set_Controller_Mode", "Set_Axis_State"]
                assert sent[1].signals == {"Control_Mode": 3, "Input_Mode": 1}
                assert sent[2].signals == {"Axis_Requested_State": 8}
            # the first feedback is where the motors are: home
            position, _ = r.transport.feedback()
            assert position == pytest.approx([HOME_MM] * 3, abs=1e-3)

    run(body())


@BUSES
def test_each_tick_sends_one_set_input_pos_per_node_with_clamped_feed_forward(raw_socket: bool) -> None:
    async def body() -> None:
        async with rig([1, 2], raw_socket=raw_socket) as r:
            before = len(r.probe.decoded("Set_Input_Pos"))
            r.transport.write(np.array([1010.0, 990.0]), np.array([40.0, -10_000.0]), 0.004)
            await asyncio.sleep(0.05)
            sent = r.probe.decoded("Set_Input_Pos")[before:]
            assert [d.node for d in sent] == [1, 2]
            assert sent[0].signals["Input_Pos"] == pytest.approx(turns(1010.0), rel=1e-6)
            assert sent[0].signals["Vel_FF"] == pytest.approx(round(40.0 * TURNS_PER_MM, 3))
            assert sent[1].signals["Vel_FF"] == pytest.approx(-32.767)  # clamped, not wrapped
            assert sent[0].signals["Torque_FF"] == 0

    run(body())


@BUSES
def test_the_motors_follow_and_feedback_comes_back_in_mm(raw_socket: bool) -> None:
    async def body() -> None:
        async with rig([0, 1, 2], raw_socket=raw_socket) as r:
            for k in range(1, 101):
                await drive(r, HOME_MM + 0.4 * k, 100.0)
            await drive(r, HOME_MM + 40.0, 0.0, ticks=25)
            position, velocity = r.transport.feedback()
            assert position == pytest.approx([HOME_MM + 40.0] * 3, abs=0.05)
            assert velocity == pytest.approx([0.0] * 3, abs=1.0)

    run(body())


@BUSES
def test_close_sets_every_node_idle_without_faulting_the_link(raw_socket: bool) -> None:
    async def body() -> None:
        async with rig([0, 7], raw_socket=raw_socket) as r:
            states: list[LinkState] = []
            closing = asyncio.ensure_future(r.transport.close())
            while not closing.done():  # what a machine still ticking it meanwhile (a reload's rebuild) sees
                states.append(r.transport.state)
                await asyncio.sleep(0.001)
            await closing
            idle = [d.node for d in r.probe.decoded("Set_Axis_State") if d.signals["Axis_Requested_State"] == 1]
            assert idle == [0, 7]
            assert [n.state for n in r.simulator.nodes] == [cs.AxisState.IDLE] * 2
            # The idle heartbeats close waits for are what it asked for, not a node that left closed loop.
            assert LinkState.FAULTED not in states and r.transport.reason is None
            assert r.transport.state is LinkState.CLOSED

    run(body())


@BUSES
def test_estop_sends_estop_frames_and_stops_writing(raw_socket: bool) -> None:
    async def body() -> None:
        async with rig([0, 1], raw_socket=raw_socket) as r:
            r.transport.estop()
            await asyncio.sleep(0.05)
            assert [d.node for d in r.probe.decoded("Estop")] == [0, 1]
            before = len(r.probe.decoded("Set_Input_Pos"))
            await drive(r, HOME_MM, 0.0, ticks=5)
            assert len(r.probe.decoded("Set_Input_Pos")) == before
            await asyncio.sleep(0.25)  # the estopped nodes' heartbeats are expected, not a fault
            r.transport.feedback()
            assert r.transport.reason is None
            await r.transport.recover()
            assert r.transport.state is LinkState.ACTIVE
            assert [n.state for n in r.simulator.nodes] == [cs.AxisState.CLOSED_LOOP_CONTROL] * 2

    run(body())


def test_on_socketcan_the_setpoints_are_written_to_the_raw_socket_one_frame_a_write() -> None:
    async def body() -> None:
        async with rig([3, 4], raw_socket=True) as r:
            bus = r.transport.bus
            assert isinstance(bus, RawSocketBus)
            before, decoded = bus.written, len(r.probe.decoded("Set_Input_Pos"))
            for k in range(1, 4):
                await drive(r, HOME_MM + k, 50.0)
            await asyncio.sleep(0.05)
            assert bus.written - before == 6  # 2 nodes, 3 ticks: every setpoint, and only setpoints, by the socket
            sent = r.probe.decoded("Set_Input_Pos")[decoded:]
            assert [(d.node, d.signals["Input_Pos"]) for d in sent[-2:]] == [
                (3, pytest.approx(turns(HOME_MM + 3), rel=1e-6)), (4, pytest.approx(turns(HOME_MM + 3), rel=1e-6))]

    run(body())


def test_a_raw_socket_that_takes_no_more_frames_is_a_bus_fault() -> None:
    async def body() -> None:
        async with rig([0], raw_socket=True) as r:
            bus = r.transport.bus
            assert isinstance(bus, RawSocketBus)
            bus.pause()
            for _ in range(5000):  # one frame a tick, until the socket's queue is full
                r.transport.write(np.array([HOME_MM]), np.array([0.0]), 0.004)
                await asyncio.sleep(0)
                if r.transport.state is LinkState.FAULTED:
                    break
            assert re.fullmatch(r"winches: bus error on virtual \S+: cannot send 0x00C: .*temporarily unavailable",
                                r.transport.reason or ""), r.transport.reason
            bus.resume()

    run(body())


def test_a_node_that_does_not_reach_closed_loop_is_named() -> None:
    async def body() -> None:
        async with rig([0, 1], open_transport=False, startup_timeout_s=0.4) as r:
            r.simulator.inject("axis_error", 1, float(cs.AxisError.ENCODER_FAILED))  # Clear_Errors will not help
            with pytest.raises(TransportError, match=r"node 1 \(cable2\) did not reach closed loop within 0.4 s "
                                                     r"\(last heartbeat: axis error 0x00000100 ENCODER_FAILED"):
                await r.transport.open()
            assert r.transport.state is LinkState.CLOSED

    run(body())


def test_a_can_log_that_cannot_be_written_is_a_transport_error(tmp_path: Path) -> None:
    async def body() -> None:
        async with rig([0], open_transport=False, can_log=str(tmp_path / "missing" / "run.log")) as r:
            with pytest.raises(TransportError, match=r"winches: cannot write can_log .*run.log: No such file"):
                await r.transport.open()
            assert r.transport.state is LinkState.CLOSED and r.transport.bus is None

    run(body())


def test_no_bus_is_a_transport_error() -> None:
    transport = OdriveCanTransport("winches", OdriveCanOptions(interface="no-such-interface"), cable_axes([0]))
    with pytest.raises(TransportError, match="winches: cannot open CAN bus no-such-interface can0"):
        run(transport.open())


# ----- faults --------------------------------------------------------------------------------------------------


async def faulted(r: Rig, timeout: float = 3.0) -> str:
    for _ in range(int(timeout / 0.01)):
        await drive(r, HOME_MM, 0.0, dt=0.01)
        if r.transport.state is LinkState.FAULTED:
            assert r.transport.reason is not None
            return r.transport.reason
    raise AssertionError("the transport did not fault")


def test_an_error_heartbeat_is_a_fault_naming_node_and_bits() -> None:
    async def body() -> None:
        async with rig([0, 1, 2]) as r:
            r.simulator.inject("axis_error", 2, float(cs.AxisError.MOTOR_FAILED | cs.AxisError.OVER_TEMP))
            reason = await faulted(r)
            assert reason.startswith("winches: node 2 (cable3) reports axis error 0x00040040 MOTOR_FAILED|OVER_TEMP, "
                                     "motor error flag set (state IDLE)")

    run(body())


def test_a_flagged_motor_error_is_asked_for_and_added_to_the_reason() -> None:
    async def body() -> None:
        async with rig([0, 1]) as r:
            r.simulator.inject("axis_error", 1, float(cs.AxisError.MOTOR_FAILED))
            await faulted(r)
            for _ in range(50):
                await drive(r, HOME_MM, 0.0, dt=0.01)
                if "; motor error" in (r.transport.reason or ""):
                    break
            assert r.transport.reason == ("winches: node 1 (cable2) reports axis error 0x00000040 MOTOR_FAILED, "
                                          "motor error flag set (state IDLE); motor error 0x1000")
            asked = [d for d in r.probe.decoded("Get_Motor_Error") if d.remote]
            assert [d.node for d in asked] == [1]

    run(body())


def test_missed_heartbeats_are_a_fault() -> None:
    async def body() -> None:
        async with rig([0, 1], missed_heartbeats=3) as r:
            r.simulator.inject("heartbeat_stop", 1)
            reason = await faulted(r)
            assert re.match(r"winches: node 1 \(cable2\) sent no heartbeat for 0\.[3-9]\d s", reason), reason
            assert reason.endswith("(at most 0.3 s: 3 heartbeat periods)")

    run(body())


def test_a_silent_node_is_a_fault_measured_against_the_others() -> None:
    async def body() -> None:
        async with rig([0, 1, 2]) as r:
            r.simulator.inject("silent", 2)
            assert re.match(r"winches: node 2 \(cable3\) sent no (heartbeat|encoder estimate) for 0\.[3-9]\d s",
                            await faulted(r))

    run(body())


def test_a_silent_bus_is_a_fault() -> None:
    async def body() -> None:
        async with rig([0, 1]) as r:
            r.simulator.inject("silent")
            reason = await faulted(r)
            assert re.match(r"winches: no frame from any node for 0\.[3-9]\d s", reason), reason
            assert reason.endswith("is the bus connected and powered?")

    run(body())


def test_a_bus_error_frame_is_a_fault() -> None:
    async def body() -> None:
        async with rig([0]) as r:
            r.bus.send(can.Message(is_error_frame=True, arbitration_id=0x040, data=bytes(8)))
            assert await faulted(r) == "winches: bus error on virtual " + r.simulator.channel + ": bus-off"

    run(body())


def test_garbled_frames_are_bus_errors() -> None:
    async def body() -> None:
        async with rig([0]) as r:
            r.simulator.inject("garble", value=1.0)
            assert (await faulted(r)).endswith("protocol violation, bus error")

    run(body())


def test_a_malformed_heartbeat_is_a_fault() -> None:
    async def body() -> None:
        async with rig([0, 5]) as r:
            r.bus.send(can.Message(arbitration_id=cs.can_id(5, cs.Cmd.HEARTBEAT), data=b"\x00\x00\x08",
                                   is_extended_id=False))
            assert await faulted(r) == "winches: node 5 (cable2) sent a heartbeat of 3 bytes (8 expected): 00 00 08"

    run(body())


def test_lost_encoder_estimates_are_a_fault() -> None:
    async def body() -> None:
        # 30 % loss also drops heartbeats, three in a row now and then: tolerate many, so that only the
        # encoder-estimate loss can be the fault here.
        async with rig([0, 1], loss_window_s=0.5, missed_heartbeats=50) as r:
            r.simulator.inject("drop", value=0.3)
            reason = await faulted(r, timeout=5.0)
            assert "of its encoder estimates over" in reason and "at most 5% may go missing" in reason

    run(body())


def test_other_nodes_traffic_is_ignored() -> None:
    async def body() -> None:
        async with rig([0]) as r:
            r.bus.send(can.Message(arbitration_id=cs.can_id(30, cs.Cmd.HEARTBEAT), data=bytes(3),
                                   is_extended_id=False))
            await drive(r, HOME_MM, 0.0, ticks=20, dt=0.01)
            assert r.transport.state is LinkState.ACTIVE

    run(body())


# ----- the candump log -----------------------------------------------------------------------------------------


def test_can_log_records_every_frame_in_candump_format(tmp_path: Path) -> None:
    path = tmp_path / "run.log"

    async def body() -> None:
        async with rig([0, 1], can_log=str(path)) as r:
            await drive(r, HOME_MM + 1.0, 0.0, ticks=10)

    run(body())
    lines = path.read_text().splitlines()
    assert lines and all(line.startswith("(") for line in lines)
    frames = list(can.LogReader(str(path)))  # python-can's own reader replays it
    sent = [f for f in frames if not f.is_rx]
    received = [f for f in frames if f.is_rx]
    assert {f.arbitration_id for f in sent} >= {cs.can_id(n, c) for n in (0, 1)
                                              for c in (cs.Cmd.CLEAR_ERRORS, cs.Cmd.SET_CONTROLLER_MODE,
                                                        cs.Cmd.SET_AXIS_STATE, cs.Cmd.SET_INPUT_POS)}
    assert {f.arbitration_id for f in received} >= {cs.can_id(n, cs.Cmd.HEARTBEAT) for n in (0, 1)}
    last = [f for f in sent if f.arbitration_id == cs.can_id(0, cs.Cmd.SET_INPUT_POS)][-1]
    decoded = strict_decode(DBC.get_message_by_name("Set_Input_Pos"), bytes(last.data))
    assert decoded["Input_Pos"] == pytest.approx(turns(HOME_MM + 1.0), rel=1e-6)


def test_a_machine_whose_nodes_are_not_up_starts_in_fault_and_clear_brings_them_in() -> None:
    data = load_settings(EXAMPLES / "printer9-can.toml").model_dump(mode="json")
    data["transports"]["winches"]["options"].update(interface="virtual", channel="tether-test-nobody",
                                                    startup_timeout_s=0.3)
    settings = parse_settings(data)

    async def body() -> None:
        machine = Machine(settings)
        await machine.open(keep_going=True)  # as tetherd starts: no node answers yet
        machine.tick(TickInfo(index=1, deadline_ns=0, started_ns=0, dt_s=0.004, skipped=0))
        assert machine.state.state is State.FAULT
        assert machine.state.reason is not None
        assert "node 0 (cable1) did not reach closed loop within 0.3 s (no heartbeat)" in machine.state.reason
        # the boards are powered up, away from home: cable1 is 20 mm out
        options = machine.slots[0].transport.options
        assert isinstance(options, OdriveCanOptions)
        simulator = OdriveCanSimulator("winches", options, [b for _, b in bound_axes(settings.axes, "winches")])
        simulator.channel = "tether-test-nobody"
        simulator.motors.position[0] += 20.0 * settings.axes["cable1"].turns_per_unit()
        await simulator.start()
        try:
            await machine.recover_transports()
            assert machine.fire(Event.CLEAR)[1] is State.IDLE
            # the machine starts from where the winches are, not from home
            assert machine.limiter.position[0] == pytest.approx(settings.axes["cable1"].home_mm + 20.0, abs=1e-3)
            await machine.close()
        finally:
            await simulator.stop()

    run(body())


@given(st.integers(0, 0x7FF), st.binary(max_size=8), st.booleans())
def test_any_frame_is_taken_or_faults_with_a_reason_never_raises(ident: int, data: bytes, remote: bool) -> None:
    transport = OdriveCanTransport("winches", OdriveCanOptions(), cable_axes([0, 1, 2]))
    transport.state = LinkState.ACTIVE  # as if opened: every frame is judged
    transport._on_frame(can.Message(arbitration_id=ident, data=data, is_remote_frame=remote, is_extended_id=False,
                                    timestamp=1000.0, dlc=len(data)))
    node, cmd = cs.split_id(ident)
    ours = node in (0, 1, 2) and not remote
    if transport.state is LinkState.FAULTED:
        assert ours and transport.reason is not None and transport.reason.startswith(f"winches: node {node} ")
    elif ours and cmd == cs.Cmd.HEARTBEAT:  # accepted: a healthy closed-loop heartbeat
        hb = cs.decode_heartbeat(data)
        assert not hb.faulty and hb.axis_state == cs.AxisState.CLOSED_LOOP_CONTROL
    elif ours and cmd == cs.Cmd.GET_ENCODER_ESTIMATES:  # accepted: finite estimates, now the feedback
        position, _ = transport.feedback()
        assert math.isfinite(position[node])


# ----- examples/printer9-can.toml: the G-code printer over CAN -------------------------------------------------


def test_printer9_can_is_printer9_with_its_winches_on_can() -> None:
    over_can, relay = (load_settings(EXAMPLES / name).model_dump(mode="json")
                       for name in ("printer9-can.toml", "printer9.toml"))
    assert over_can["transports"]["winches"]["kind"] == "odrive_can"
    for data in (over_can, relay):
        del data["machine"], data["transports"]["winches"]
    assert over_can == relay  # the same axes, extruder, anchors and G-code planner
    # the wire budget at its 250 Hz: 9 nodes at 1 Mbit/s beside the default feedback carry 713 Hz
    machine = Machine(load_settings(EXAMPLES / "printer9-can.toml"))
    budgets = [slot.transport.wire_budget() for slot in machine.slots if slot.transport.kind == "odrive_can"]
    assert [math.floor(b.max_rate_hz) for b in budgets if b] == [713]
    assert machine.rate_hz == 250
    machine.check_wire_budget()


@pytest.mark.slow
def test_tetherd_sim_prints_a_gcode_program_on_printer9_can_to_the_end(tetherd: StartDaemon, tmp_path: Path) -> None:
    program = tmp_path / "square.gcode"
    program.write_text(SQUARE)
    daemon = tetherd(config_text=allowing_programs((EXAMPLES / "printer9-can.toml").read_text(), tmp_path))

    async def body() -> None:
        async with await Client.connect(daemon.socket_path) as client:
            st = await client.call("status")
            winches = next(t for t in st["transports"] if t["name"] == "winches")
            assert (winches["kind"], winches["state"], int(winches["max_rate_hz"])) == ("odrive_can", "active", 713)
            assert "9 Set_Input_Pos a tick" in winches["wire_budget"] and st["loop"]["rate_hz"] == 250
            job = await client.call("load", {"path": str(program)})
            assert job["summary"]["moves"] == 8
            await client.call("start")
            progress = 0.0
            while (st := await client.call("status"))["state"] != "idle":
                assert st["state"] == "running", st["reason"]
                progress = max(progress, st["job"]["progress"])
                await asyncio.sleep(0.05)
            assert st["reason"] is None and st["job"] is None and progress > 0.9  # it ran to its end
            # the encoder estimates that came back over CAN show every winch where the program left it
            await until(lambda: client.call("status"), lambda s: all(
                abs(a["feedback"] - a["setpoint"]) < 0.05 for a in s["axes"] if a["name"].startswith("cable")),
                timeout=5.0, what="every winch's encoder estimate at its setpoint")

    run(body(), timeout=60.0)
    assert daemon.wait_for_log("job square.gcode ended")
