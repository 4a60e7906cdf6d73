"""ODrive v3.6 nodes (CAN Simple, firmware 0.5.x) on a python-can virtual bus, for ``tetherd --sim`` and the tests.

Each node runs the axis state machine the transport relies on (idle, closed loop; errors latch until Clear_Errors;
Estop idles the axis), sends its heartbeat and encoder estimates at the configured periods, and follows
Set_Input_Pos in position control only (as the firmware does: the frame does not switch the mode) with a
velocity-limited first-order motor. In torque mode (Set_Controller_Mode torque, Set_Input_Torque) a winch of a
true cable machine (``options.truth``, ``cable_truth.TorqueWinches``) holds its cable tight at the tension its
torque makes toward reeling in, and its encoder reads the cable's length there. Faults are injected on demand
(``inject``).
"""

from __future__ import annotations

import asyncio
import itertools
import logging
import random
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import can
import numpy as np

from tether.daemon.sim.cable_truth import TorqueWinches, TrueMachine
from tether.daemon.sim.motor import FirstOrderMotors
from tether.daemon.transports import cansimple as cs
from tether.daemon.transports.base import AxisBinding, Simulator
from tether.daemon.transports.odrive_can import OdriveCanOptions
from tether.daemon.transports.units import TurnsMap
from tether.planners.base import FloatArray

log = logging.getLogger(__name__)

#: The position loop's lag and the drive's speed limit as a multiple of the axis limit.
TIME_CONSTANT_S = 0.005
SPEED_MARGIN = 1.5
#: The motor model is advanced in steps of at most this much.
MAX_STEP_S = 0.001
#: After a stall of the event loop, cyclic frames are sent to catch up for at most this long.
MAX_CATCH_UP_S = 1.0
#: What a garbled frame looks like to the receiving controller: a protocol violation (bit stuffing) and a bus error.
GARBLED_CLASS, GARBLED_DATA = 0x088, bytes([0, 0, 0x04, 0, 0, 0, 0, 0])
#: What a failed motor or encoder reports in detail here: one plausible bit each, not a diagnosis.
MOTOR_ERROR_WORD = 0x1000
ENCODER_ERROR_WORD = 0x4
#: Virtual channels are global to the process: each simulator gets its own.
_channels = itertools.count(1)


@dataclass
class _Stream:
    next_at: float  # loop time the next frame is due
    period_s: float
    send: Callable[[float], None]


class _Cyclic:
    """Sends each stream's frames once per its period on an absolute grid, all streams in the order they fall
    due, each frame stamped with the time it was due. After a stall of this process it catches up (for at most
    MAX_CATCH_UP_S) in that same order, so the frames keep their count, spacing and interleaving, as a board's
    cyclic messages do on a real bus."""

    def __init__(self, loop: asyncio.AbstractEventLoop, streams: list[tuple[float, Callable[[float], None]]]) -> None:
        self.loop = loop
        start = loop.time()
        self.streams = [_Stream(start + period, period, send) for period, send in streams]
        self.handle = loop.call_at(min(s.next_at for s in self.streams), self._fire)

    def _fire(self) -> None:
        now = self.loop.time()
        wall = time.time() - now  # loop time -> the wall clock python-can stamps frames with
        due: list[tuple[float, Callable[[float], None]]] = []
        for stream in self.streams:
            at = max(stream.next_at, now - MAX_CATCH_UP_S)
            while at <= now:
                due.append((at, stream.send))
                at += stream.period_s
            stream.next_at = at
        for at, send in sorted(due, key=lambda d: d[0]):
            send(wall + at)  # stamped when the board would have sent it
        self.handle = self.loop.call_at(min(s.next_at for s in self.streams), self._fire)

    def cancel(self) -> None:
        self.handle.cancel()


@dataclass
class Node:
    node_id: int
    state: int = cs.AxisState.IDLE
    error: int = 0
    control_mode: int = cs.ControlMode.VOLTAGE
    input_mode: int = cs.InputMode.INACTIVE
    heartbeat_on: bool = True
    silent: bool = False  # sends nothing at all
    cause: int = 0  # injected error bits that come back after Clear_Errors until the fault is cleared
    motor_error: int = 0  # the words Get_Motor_Error and Get_Encoder_Error answer
    encoder_error: int = 0

    def set_error(self, bits: int) -> None:
        self.error = bits
        self.motor_error = MOTOR_ERROR_WORD if bits & cs.AxisError.MOTOR_FAILED else 0
        self.encoder_error = ENCODER_ERROR_WORD if bits & cs.AxisError.ENCODER_FAILED else 0


    def heartbeat(self) -> cs.Heartbeat:
        return cs.Heartbeat(self.error, self.state, bool(self.error & cs.AxisError.MOTOR_FAILED),
                            bool(self.error & cs.AxisError.ENCODER_FAILED),
                            bool(self.error & cs.AxisError.CONTROLLER_FAILED), True)


class OdriveCanSimulator(Simulator):
    FAULTS = {
        "heartbeat_stop": "the node stops sending heartbeats (a hung board)",
        "silent": "the node sends nothing at all (a board without power or unplugged)",
        "axis_error": "the node reports axis error bits `value` (default MOTOR_FAILED, 0x40) and drops to idle; "
                      "Clear_Errors does not help until the fault is cleared",
        "drop": "a share `value` (default 0.1) of the frames on the bus is lost, both ways",
        "garble": "a share `value` (default 1) of the frames the nodes send is corrupted on the wire: a socketcan "
                  "host sees error frames; an SLCAN adapter (tetherd --sim) reports none, the frames are lost",
        "clear": "end the injected faults (errors stay latched on the nodes until Clear_Errors, as on a board)",
    }

    def __init__(self, name: str, options: OdriveCanOptions, axes: Sequence[AxisBinding], *, seed: int = 0,
                 truth: TrueMachine | None = None) -> None:
        self.name = name
        self.options = options
        self.channel = f"tether-sim-{name}-{next(_channels)}"
        self.nodes = [Node(int(a.address)) for a in axes]  # type: ignore[arg-type]
        self.by_id = {n.node_id: i for i, n in enumerate(self.nodes)}
        turns = TurnsMap(axes)
        home = np.array([a.settings.limits().home for a in axes], dtype=float)
        max_speed = np.array([a.settings.limits().max_speed for a in axes], dtype=float)
        home_turns, speed_turns_s = turns.to_turns(home, max_speed * SPEED_MARGIN)
        self.motors = FirstOrderMotors(home_turns, TIME_CONSTANT_S, np.abs(speed_turns_s))
        self.target = home_turns.copy()
        self.drop = 0.0
        self.garble = 0.0
        self.random = random.Random(seed)
        self.bus: can.BusABC | None = None
        self._notifier: can.Notifier | None = None
        self._cyclic: _Cyclic | None = None
        self._advanced_at = 0.0
        self.setpoints_received = 0
        self.turns = turns
        self.winches = None if truth is None else TorqueWinches(name, truth, axes)
        self.torque_nm = np.zeros(len(axes))

    # ----- lifecycle -------------------------------------------------------------------------------------------

    async def start(self) -> OdriveCanOptions:
        loop = asyncio.get_running_loop()
        # Frames keep the time stamp they were sent with, as a board's controller stamps them on the wire.
        self.bus = can.Bus(interface="virtual", channel=self.channel, preserve_timestamps=True)
        self._notifier = can.Notifier(self.bus, [self._on_frame], timeout=0.05, loop=loop)
        self._advanced_at = loop.time()
        self._cyclic = _Cyclic(loop, [(self.options.encoder_period_s, self._send_estimates),
                                      (self.options.heartbeat_period_s, self._send_heartbeats)])
        log.info("simulating %d ODrive nodes on virtual CAN channel %s", len(self.nodes), self.channel)
        return self.options.model_copy(update={"interface": "virtual", "channel": self.channel})

    async def stop(self) -> None:
        if self._cyclic is not None:
            self._cyclic.cancel()
            self._cyclic = None
        if self._notifier is not None:
            self._notifier.stop(timeout=0.2)
            self._notifier = None
        if self.bus is not None:
            self.bus.shutdown()
            self.bus = None

    # ----- the nodes' cyclic frames ----------------------------------------------------------------------------

    def _advance(self) -> None:
        now = asyncio.get_running_loop().time()
        elapsed, self._advanced_at = now - self._advanced_at, now
        if elapsed <= 0.0:
            return
        closed = np.array([n.state == cs.AxisState.CLOSED_LOOP_CONTROL for n in self.nodes])
        steps = max(1, int(np.ceil(elapsed / MAX_STEP_S)))
        for _ in range(min(steps, 100)):
            # An idle axis holds where it is; a closed-loop one follows its input position.
            self.motors.advance(np.where(closed, self.target, self.motors.position), elapsed / steps)
        if not closed.all():
            self.motors.velocity = np.where(closed, self.motors.velocity, 0.0)
        self._pull(closed)

    def _pull(self, closed: FloatArray) -> None:
        """Winches in torque mode reel their cables tight on the true machine (``TorqueWinches``); without one they
        just hold."""
        if self.winches is None:
            return
        torque = closed & np.array([n.control_mode == cs.ControlMode.TORQUE for n in self.nodes])
        self.motors.position = self.winches.pull(self.motors.position, self.torque_nm, torque)
        self.motors.velocity = np.where(torque, 0.0, self.motors.velocity)
        self.target = np.where(torque, self.motors.position, self.target)

    def effector_mm(self) -> FloatArray | None:
        """Where the true machine's effector is now (None without one): held, or hanging on the cables."""
        return None if self.winches is None else self.winches.effector_mm(self.motors.position)

    def state(self) -> dict[str, Any]:
        """The true effector (None without a truth) and each node's axis state and control mode, by node id."""
        if self.bus is not None:
            self._advance()
        effector = self.effector_mm()
        return {"effector_mm": None if effector is None else [float(v) for v in effector],
                "nodes": {str(n.node_id): {"state": cs.state_name(n.state),
                                           "control_mode": cs.ControlMode(n.control_mode).name.lower()}
                          for n in self.nodes}}

    def _send_estimates(self, stamp: float) -> None:
        self._advance()
        for i, node in enumerate(self.nodes):
            self._emit(node.node_id, cs.Cmd.GET_ENCODER_ESTIMATES,
                       cs.encode_estimates(self.motors.position[i], self.motors.velocity[i]), stamp)

    def _send_heartbeats(self, stamp: float) -> None:
        for node in self.nodes:
            if node.heartbeat_on:
                self._emit(node.node_id, cs.Cmd.HEARTBEAT, cs.encode_heartbeat(node.heartbeat()), stamp)

    def _emit(self, node_id: int, cmd: int, data: bytes, stamp: float | None = None) -> None:
        if self.bus is None or self.nodes[self.by_id[node_id]].silent or (
                self.drop and self.random.random() < self.drop):
            return
        stamp = time.time() if stamp is None else stamp
        if self.garble and self.random.random() < self.garble:
            self.bus.send(can.Message(timestamp=stamp, is_error_frame=True, arbitration_id=GARBLED_CLASS,
                                      data=GARBLED_DATA))
            return
        self.bus.send(can.Message(timestamp=stamp, arbitration_id=cs.can_id(node_id, cmd), data=data,
                                  is_extended_id=False))

    # ----- what the host sends ---------------------------------------------------------------------------------

    def _on_frame(self, msg: can.Message) -> None:
        if msg.is_error_frame or msg.is_extended_id or (self.drop and self.random.random() < self.drop):
            return
        node_id, cmd = cs.split_id(msg.arbitration_id)
        i = self.by_id.get(node_id)
        if i is None:
            return
        node, data = self.nodes[i], bytes(msg.data)
        if msg.is_remote_frame or not data:
            self._on_request(i, cmd)
        if cmd == cs.Cmd.CLEAR_ERRORS:
            node.set_error(node.cause)
        elif cmd == cs.Cmd.ESTOP:
            node.error |= cs.AxisError.ESTOP_REQUESTED
            node.state = cs.AxisState.IDLE
        elif cmd == cs.Cmd.SET_CONTROLLER_MODE and len(data) == 8:
            node.control_mode, node.input_mode = cs.decode_controller_mode(data)
        elif cmd == cs.Cmd.SET_AXIS_STATE and len(data) >= 4:
            self._request_state(i, cs.decode_i32(data))
        elif cmd == cs.Cmd.SET_INPUT_TORQUE and len(data) == 8:
            self._advance()
            self.torque_nm[i] = cs.decode_input_torque(data)
        elif cmd == cs.Cmd.SET_INPUT_POS and len(data) == 8:
            self.setpoints_received += 1
            if node.state == cs.AxisState.CLOSED_LOOP_CONTROL and node.control_mode == cs.ControlMode.POSITION:
                self._advance()
                self.target[i] = cs.decode_input_pos(data)[0]

    def _on_request(self, i: int, cmd: int) -> None:
        node = self.nodes[i]
        if cmd == cs.Cmd.GET_ENCODER_ESTIMATES:
            self._emit(node.node_id, cmd, cs.encode_estimates(self.motors.position[i], self.motors.velocity[i]))
        elif cmd == cs.Cmd.GET_MOTOR_ERROR:  # a u64 on firmware 0.5.6
            self._emit(node.node_id, cmd, node.motor_error.to_bytes(8, "little"))
        elif cmd == cs.Cmd.GET_ENCODER_ERROR:
            self._emit(node.node_id, cmd, node.encoder_error.to_bytes(8, "little"))

    def _request_state(self, i: int, requested: int) -> None:
        node = self.nodes[i]
        if requested == cs.AxisState.CLOSED_LOOP_CONTROL:
            if node.error:
                return  # the firmware refuses to arm an axis with a latched error
            self._advance()
            node.state = requested
            self.target[i] = self.motors.position[i]  # entering closed loop, input_pos takes the estimate
        elif requested == cs.AxisState.IDLE:
            node.state = requested

    # ----- faults ----------------------------------------------------------------------------------------------

    def inject(self, fault: str, address: int | str | None = None, value: float | None = None) -> str:
        if fault not in self.FAULTS:
            raise ValueError(f"no fault {fault!r} (faults: {', '.join(self.FAULTS)})")
        if fault in ("drop", "garble"):
            share = (0.1 if fault == "drop" else 1.0) if value is None else float(value)
            if not 0.0 <= share <= 1.0:
                raise ValueError(f"{fault}: value is a share of the frames, 0..1, not {value}")
            setattr(self, fault, share)
            return f"{share:.0%} of the frames on {self.channel} are {'lost' if fault == 'drop' else 'garbled'}"
        if fault == "clear":
            self.drop = self.garble = 0.0
            for node in self.nodes:
                node.heartbeat_on, node.silent, node.cause = True, False, 0
            return "injected faults cleared"
        targets = self._targets(address)
        names = ", ".join(str(n.node_id) for n in targets)
        if fault in ("heartbeat_stop", "silent"):
            for node in targets:
                node.heartbeat_on = False
                node.silent = node.silent or fault == "silent"
            return f"no {'heartbeats' if fault == 'heartbeat_stop' else 'frames'} from node {names}"
        bits = int(cs.AxisError.MOTOR_FAILED if value is None else value)
        if bits <= 0 or bits > 0xFFFFFFFF:
            raise ValueError(f"axis_error: value is the axis error bits (a u32 above 0), not {value}")
        for node in targets:
            node.set_error(node.error | bits)
            node.cause |= bits
            node.state = cs.AxisState.IDLE
        return f"node {names}: axis error {cs.error_names(bits)}"

    def _targets(self, address: int | str | None) -> list[Node]:
        if address is None:
            return self.nodes
        if isinstance(address, int) and address in self.by_id:
            return [self.nodes[self.by_id[address]]]
        raise ValueError(f"no node {address!r} on {self.name} (nodes: {', '.join(str(n) for n in self.by_id)})")
