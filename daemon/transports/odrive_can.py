"""ODrive v3.6 boards over CAN (CAN Simple, firmware 0.5.x) through python-can: one node per axis, the node id
being the axis' ``address``.

Start-up per node: clear errors, position control with passthrough input, closed loop; the link is up when every
node's heartbeat shows closed loop and it has sent an encoder estimate. Each tick one Set_Input_Pos per node is
packed in place into frames built once (``struct.pack_into``, no object a frame) and sent right after the tick on
the event loop: on socketcan the frames are the kernel's own ``struct can_frame``s in one buffer, written straight to
the bus's raw socket, one write a frame (CAN_RAW takes no batch); on other interfaces one reused ``can.Message``
a node goes through python-can. Heartbeats and encoder estimates are watched per node; an error heartbeat, missed
heartbeats, lost estimates, a malformed frame or a bus error fault the link.
"""

from __future__ import annotations

import asyncio
import logging
import math
import socket
import time
from collections.abc import Sequence
from typing import Any, Literal

import can
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from tether.daemon.settings import AxisSettings, Settings
from tether.daemon.sim.truth_options import TruthOptions
from tether.daemon.transports import cansimple as cs
from tether.daemon.transports.base import (
    AxisBinding,
    LinkState,
    Simulator,
    Transport,
    TransportError,
    WireBudget,
)
from tether.daemon.transports.slcan import SlcanBus
from tether.daemon.transports.units import TurnsMap, turns_device
from tether.planners.base import FloatArray

log = logging.getLogger(__name__)

#: How long close() waits for the nodes to report idle before it lets the bus go.
IDLE_WAIT_S = 1.0
#: A gap this long between two ticks means this host stalled (not the bus).
HOST_STALL_S = 0.1
#: The reader thread python-can runs for buses without a file descriptor (virtual) wakes this often to stop.
NOTIFIER_POLL_S = 0.05

#: socketcan error-frame classes (linux/can/error.h), the bits of an error frame's id.
ERROR_CLASSES = {0x001: "transmit timeout", 0x002: "lost arbitration", 0x004: "controller problem",
                 0x008: "protocol violation", 0x010: "transceiver problem", 0x020: "no acknowledgement",
                 0x040: "bus-off", 0x080: "bus error", 0x100: "controller restarted"}


class OdriveCanOptions(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    interface: str = Field("socketcan", description="python-can interface (socketcan on a Linux host)")
    channel: str = Field("can0", description="python-can channel (the CAN network interface)")
    bitrate: Literal[125000, 250000, 500000, 1000000] = Field(
        250000, description="bus bitrate in bit/s, as configured on every board (can.config.baud_rate)")
    firmware: Literal["0.5"] = Field("0.5", description="CAN Simple version the boards run: 0.5.x (v3.6). "
                                     "0.6.x (ODrive Pro/S1) changes ids and the heartbeat: another protocol")
    startup_timeout_s: float = Field(3.0, gt=0.0, le=60.0,
                                     description="how long each node may take to reach closed loop")
    heartbeat_period_s: float = Field(0.1, gt=0.0, le=10.0,
                                      description="the boards' heartbeat period (axis.config.can.heartbeat_rate_ms)")
    encoder_period_s: float = Field(0.01, gt=0.0, le=10.0, description="the boards' encoder estimate period "
                                    "(axis.config.can.encoder_rate_ms)")
    missed_heartbeats: int = Field(3, ge=1, le=1000, description="heartbeats a node may miss before it is a fault")
    max_frame_loss: float = Field(0.05, ge=0.0, lt=1.0, description="share of a node's encoder estimates that "
                                  "may go missing over loss_window_s before it is a fault")
    loss_window_s: float = Field(1.0, gt=0.0, le=60.0, description="the window frame loss is counted over")
    can_log: str | None = Field(None, description="record every frame sent and received to this file in candump "
                                "log format (python-can's CanutilsLogWriter)")
    truth: TruthOptions | None = Field(None, description="tetherd --sim only: the simulated cable machine differs "
                                       "from the settings so (its anchors, zeros, stiffness, encoder noise)")

    @model_validator(mode="after")
    def _window_holds_enough_estimates(self) -> OdriveCanOptions:
        if self.loss_window_s < 10 * self.encoder_period_s:
            raise ValueError(f"loss_window_s ({self.loss_window_s:g} s) must hold at least 10 encoder estimates "
                             f"({10 * self.encoder_period_s:g} s at encoder_period_s {self.encoder_period_s:g})")
        return self


class _Receiver(can.Listener):
    """python-can calls these on the event loop (through the Notifier)."""

    def __init__(self, transport: OdriveCanTransport) -> None:
        self.transport = transport

    def on_message_received(self, msg: can.Message) -> None:
        self.transport._on_frame(msg)

    def on_error(self, exc: Exception) -> None:
        self.transport._fail_bus(f"receive failed: {exc}")


class _Notifier(can.Notifier):
    """Reads every frame waiting at each wake-up, not one (an SLCAN adapter's lines come many to a read). A failed
    read goes to the listeners once: python-can does that from its reader threads only, and on a bus read through
    the event loop the error would escape to the loop on every wake-up of an unplugged adapter's descriptor."""

    def _on_message_available(self, bus: can.BusABC) -> None:
        try:
            while (msg := bus.recv(0)) is not None:
                self._on_message_received(msg)
        except can.CanError as exc:
            if self._loop is not None:
                self._loop.remove_reader(bus.fileno())
            self._on_error(can.CanOperationError(f"{exc} ({exc.__cause__})" if exc.__cause__ else str(exc)))


def describe_error_frame(msg: can.Message) -> str:
    names = [name for bit, name in ERROR_CLASSES.items() if msg.arbitration_id & bit]
    return ", ".join(names) or f"error frame 0x{msg.arbitration_id:03X}"


class OdriveCanTransport(Transport):
    Options = OdriveCanOptions
    TORQUE_MODE = True

    def __init__(self, name: str, options: BaseModel, axes: Sequence[AxisBinding]) -> None:
        super().__init__(name, options, axes)
        assert isinstance(options, OdriveCanOptions)
        self.opts = options
        problems = self.validate_axes(options, axes)
        if problems:
            raise TransportError(f"{name}: " + "; ".join(f"{field}: {why}" for field, why in problems))
        self.nodes = [int(a.address) for a in axes]  # type: ignore[arg-type]
        self.index = {node: i for i, node in enumerate(self.nodes)}
        self.turns = TurnsMap(axes)
        # One Set_Input_Pos frame per node, filled in place each tick (sent before the next tick fills it again).
        self._setpoints = [can.Message(arbitration_id=cs.can_id(node, cs.Cmd.SET_INPUT_POS), data=bytearray(8),
                                       is_extended_id=False) for node in self.nodes]
        # Where each node's payload is packed (buffer, offset), and on socketcan the raw frames that carry them.
        self._payloads: list[tuple[bytearray, int]] = [(msg.data, 0) for msg in self._setpoints]
        self._raw: tuple[socket.socket, list[memoryview]] | None = None
        self.bus: can.BusABC | None = None
        self._notifier: can.Notifier | None = None
        self._log: can.CanutilsLogWriter | None = None
        self._logged_before = False
        self._loop: asyncio.AbstractEventLoop | None = None
        self._setpoints_due = False
        self._flush_scheduled = False
        self.estopped = False
        self._closing = False  # close has set the nodes idle: their idle heartbeats are what it asked for
        self._reset_watch()

    @property
    def kind(self) -> str:
        return "odrive_can"

    def _reset_watch(self) -> None:
        n = len(self.nodes)
        self.pos_turns = np.full(n, np.nan)
        self.vel_turns_s = np.full(n, np.nan)
        self.heartbeats: list[cs.Heartbeat | None] = [None] * n
        # Times are the frames' own stamps (the kernel's receive time on socketcan, on the wall clock), so a host
        # that is late processing its queue never looks like a node gone quiet or a bus losing frames.
        self.heartbeat_ts = np.full(n, -math.inf)  # each node's last heartbeat
        self.estimate_ts = np.full(n, -math.inf)  # each node's last encoder estimate
        self.newest_ts = -math.inf  # the newest frame from any of the nodes
        self.window_start_ts = np.full(n, np.nan)
        self.estimates_seen = np.zeros(n, dtype=int)  # in each node's current loss window
        self._watched_at = -math.inf  # monotonic time of the last tick that watched the nodes

    def describe_node(self, i: int) -> str:
        return f"node {self.nodes[i]} ({self.axes[i].name})"

    @classmethod
    def validate_axes(cls, options: BaseModel, axes: Sequence[AxisBinding]) -> list[tuple[str, str]]:
        problems: list[tuple[str, str]] = []
        seen: dict[int, str] = {}
        for axis in axes:
            node, field = axis.address, f"axes.{axis.name}.address"
            if not isinstance(node, int) or isinstance(node, bool) or not 0 <= node <= cs.MAX_NODE:
                problems.append((field, f"an ODrive CAN node id is an integer 0..{cs.MAX_NODE}, not {node!r}"))
            elif node in seen:
                problems.append((field, f"node {node} is already axis {seen[node]}'s"))
            else:
                seen[node] = axis.name
        return problems

    # ----- lifecycle -------------------------------------------------------------------------------------------

    def _open_bus(self) -> can.BusABC:
        if self.opts.interface == "slcan":  # python-can's, reading faster; no 2 s sleep (on the event loop) after
            # opening the port, which only adapters that reset when opened need (a CANable does not)
            return SlcanBus(self.opts.channel, bitrate=self.opts.bitrate, sleep_after_open=0.0)
        return can.Bus(interface=self.opts.interface, channel=self.opts.channel, bitrate=self.opts.bitrate)

    async def open(self) -> None:
        self.state, self.reason, self.estopped, self._closing = LinkState.OPENING, None, False, False
        self._loop = asyncio.get_running_loop()
        self._setpoints_due = False
        self._reset_watch()
        where = f"{self.opts.interface} {self.opts.channel}"
        try:
            bus = self._open_bus()
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            self.state = LinkState.CLOSED
            raise TransportError(f"{self.name}: cannot open CAN bus {where}: {exc}") from None
        sock = getattr(bus, "socket", None)  # socketcan's raw CAN socket
        if isinstance(sock, socket.socket):
            sock.setblocking(False)  # a full transmit queue must be an error, never a wait on the event loop
        # With can_log, setpoints go through python-can as messages, which its log writer records.
        self._setpoints_on(sock if isinstance(sock, socket.socket) and not self.opts.can_log else None)
        self.bus = bus
        listeners: list[can.Listener] = [_Receiver(self)]
        if self.opts.can_log:
            try:
                self._log = can.CanutilsLogWriter(self.opts.can_log, channel=self.opts.channel,
                                                  append=self._logged_before)
            except OSError as exc:
                await self._release()
                self.state = LinkState.CLOSED
                raise TransportError(f"{self.name}: cannot write can_log {self.opts.can_log}: {exc.strerror}") from None
            self._logged_before = True
            listeners.append(self._log)
        self._notifier = _Notifier(bus, listeners, timeout=NOTIFIER_POLL_S, loop=self._loop)
        try:
            await self._start_nodes()
        except TransportError:
            await self._release()
            self.state = LinkState.CLOSED
            raise
        self.window_start_ts[:] = np.nan
        self.state = LinkState.ACTIVE
        log.info("%s: %d ODrive nodes in closed loop on %s at %d bit/s", self.name, len(self.nodes), where,
                 self.opts.bitrate)

    async def _start_nodes(self) -> None:
        requested = time.time()
        for node in self.nodes:
            self._send(cs.can_id(node, cs.Cmd.CLEAR_ERRORS), b"")
            # Set_Input_Pos does not switch the mode: ask for position control with passthrough input first.
            self._send(cs.can_id(node, cs.Cmd.SET_CONTROLLER_MODE),
                       cs.encode_controller_mode(cs.ControlMode.POSITION, cs.InputMode.PASSTHROUGH))
            self._send(cs.can_id(node, cs.Cmd.SET_AXIS_STATE), cs.encode_axis_state(cs.AxisState.CLOSED_LOOP_CONTROL))
        deadline = time.monotonic() + self.opts.startup_timeout_s
        while True:
            if self.reason is not None:  # a bus error while starting
                raise TransportError(self.reason)
            waiting = [i for i in range(len(self.nodes)) if not self._ready(i, requested)]
            if not waiting:
                return
            if time.monotonic() > deadline:
                raise TransportError(f"{self.name}: " + "; ".join(self._not_ready(i) for i in waiting))
            await asyncio.sleep(0.005)

    def _ready(self, i: int, since: float) -> bool:
        hb = self.heartbeats[i]
        return (self.heartbeat_ts[i] > since and hb is not None and not hb.faulty
                and hb.axis_state == cs.AxisState.CLOSED_LOOP_CONTROL and math.isfinite(self.pos_turns[i]))

    def _not_ready(self, i: int) -> str:
        hb = self.heartbeats[i]
        what = f"{self.describe_node(i)} did not reach closed loop within {self.opts.startup_timeout_s:g} s"
        if hb is None:
            return f"{what} (no heartbeat)"
        if not math.isfinite(self.pos_turns[i]):
            return f"{what} (no encoder estimate)"
        return f"{what} (last heartbeat: {hb.describe()})"

    def _setpoints_on(self, sock: socket.socket | None) -> None:
        """Pack the setpoints into the reused messages, or (``sock``: socketcan's raw socket) into one buffer of
        kernel frames, each laid out once by python-can itself and written to the socket as it is."""
        if sock is None:
            self._raw = None
            self._payloads = [(msg.data, 0) for msg in self._setpoints]
            return
        from can.interfaces.socketcan.socketcan import CAN_FRAME_HEADER_STRUCT, build_can_frame

        frames = [build_can_frame(msg) for msg in self._setpoints]
        size = len(frames[0])  # struct can_frame: the header, then 8 data bytes
        buffer = bytearray(b"".join(frames))
        view = memoryview(buffer)
        self._raw = (sock, [view[k * size:(k + 1) * size] for k in range(len(frames))])
        self._payloads = [(buffer, k * size + CAN_FRAME_HEADER_STRUCT.size) for k in range(len(frames))]

    async def close(self) -> None:
        if self.bus is not None and self.state is not LinkState.CLOSED:
            self._setpoints_due, self._closing = False, True
            for node in self.nodes:
                self._send(cs.can_id(node, cs.Cmd.SET_AXIS_STATE), cs.encode_axis_state(cs.AxisState.IDLE))
            await self._wait_idle(time.time())
        await self._release()
        self.state = LinkState.CLOSED

    async def _wait_idle(self, since: float) -> None:
        deadline = time.monotonic() + IDLE_WAIT_S
        while time.monotonic() < deadline:
            busy = [i for i, hb in enumerate(self.heartbeats) if hb is not None
                    and (self.heartbeat_ts[i] <= since or hb.axis_state == cs.AxisState.CLOSED_LOOP_CONTROL)]
            if not busy:
                return
            await asyncio.sleep(0.005)
        log.warning("%s: %s did not report idle within %g s", self.name,
                    ", ".join(self.describe_node(i) for i in busy), IDLE_WAIT_S)

    async def _release(self) -> None:
        if self._notifier is not None:
            self._notifier.stop(timeout=NOTIFIER_POLL_S * 4)
            self._notifier = None
        if self.bus is not None:
            try:
                self.bus.shutdown()
            except can.CanError as exc:  # an adapter that went away (slcan) cannot be told to close
                log.warning("%s: closing %s %s: %s", self.name, self.opts.interface, self.opts.channel, exc)
            self.bus = None
        if self._log is not None:
            self._log.stop()
            self._log = None

    # ----- the tick --------------------------------------------------------------------------------------------

    def write(self, position: FloatArray, velocity: FloatArray, dt_s: float) -> None:
        # While faulted, the healthy nodes still follow the machine's braking to rest.
        if self.state not in (LinkState.ACTIVE, LinkState.FAULTED) or self.estopped or self._loop is None:
            return
        turns, turns_s = self.turns.to_turns(position, velocity)
        cs.pack_input_pos(self._payloads, turns.tolist(), turns_s.tolist())
        self._setpoints_due = True
        if not self._flush_scheduled:
            self._flush_scheduled = True
            self._loop.call_soon(self._flush)  # sent in the slack right after the tick

    def _flush(self) -> None:
        self._flush_scheduled = False
        if not self._setpoints_due:
            return  # e-stopped or closed since the tick
        self._setpoints_due = False
        if self._raw is None:
            for msg in self._setpoints:
                if not self._transmit(msg):
                    return
            return
        sock, frames = self._raw
        for msg, frame in zip(self._setpoints, frames, strict=True):
            try:
                sock.send(frame)
            except OSError as exc:
                self._fail_bus(f"cannot send 0x{msg.arbitration_id:03X}: {exc}")
                return

    # ----- torque mode (calibration) ---------------------------------------------------------------------------

    def hold_tension(self, tensions_n: FloatArray) -> None:
        """Every winch holds its cable at ``tensions_n`` (N) in torque mode, as calibration's collect reads them
        (``TurnsMap.reel_in_torque_nm``: the torque toward reeling in). Set_Input_Pos frames sent meanwhile are
        ignored by the boards; ``hold_position`` goes back."""
        position, _ = self.turns.from_turns(self.pos_turns, self.vel_turns_s)
        torque_nm = self.turns.reel_in_torque_nm(position, tensions_n)
        for node, torque in zip(self.nodes, torque_nm.tolist(), strict=True):
            self._send(cs.can_id(node, cs.Cmd.SET_INPUT_TORQUE), cs.encode_input_torque(0.0))
            self._send(cs.can_id(node, cs.Cmd.SET_CONTROLLER_MODE),
                       cs.encode_controller_mode(cs.ControlMode.TORQUE, cs.InputMode.PASSTHROUGH))
            self._send(cs.can_id(node, cs.Cmd.SET_INPUT_TORQUE), cs.encode_input_torque(torque))

    def hold_position(self, position: FloatArray) -> None:
        """Back to position control, holding ``position`` (axis units: where the encoders are, so that nothing
        moves): the input position first, then the mode."""
        turns, _ = self.turns.to_turns(np.asarray(position, dtype=float), np.zeros(len(self.nodes)))
        for node, at in zip(self.nodes, turns.tolist(), strict=True):
            payload = bytearray(8)
            cs.pack_input_pos([(payload, 0)], [at], [0.0])
            self._send(cs.can_id(node, cs.Cmd.SET_INPUT_POS), bytes(payload))
            self._send(cs.can_id(node, cs.Cmd.SET_CONTROLLER_MODE),
                       cs.encode_controller_mode(cs.ControlMode.POSITION, cs.InputMode.PASSTHROUGH))

    def feedback(self) -> tuple[FloatArray, FloatArray]:
        if self.state is LinkState.ACTIVE:
            # After this host stalled, frames received meanwhile may still wait on the event loop: judge the
            # bus as a whole only once ticks come promptly again.
            now = time.monotonic()
            prompt, self._watched_at = now - self._watched_at < HOST_STALL_S, now
            self._watch(time.time(), prompt)
        return self.turns.from_turns(self.pos_turns, self.vel_turns_s)

    def _watch(self, now: float, prompt: bool) -> None:
        limit = self.opts.missed_heartbeats * self.opts.heartbeat_period_s
        allowed = f"(at most {limit:g} s: {self.opts.missed_heartbeats} heartbeat periods)"
        if prompt and now - self.newest_ts > limit:
            self._fail(f"{self.name}: no frame from any node for {now - self.newest_ts:.2f} s {allowed}: "
                       f"is the bus connected and powered?")
            return
        # One node quiet while the others talk: measured against the others' frames, not this host's clock.
        for what, last in (("heartbeat", self.heartbeat_ts), ("encoder estimate", self.estimate_ts)):
            silent = self.newest_ts - last
            if (silent > limit).any():
                i = int(np.argmax(silent))
                self._fail(f"{self.name}: {self.describe_node(i)} sent no {what} for {silent[i]:.2f} s {allowed}")
                return

    def _count_estimate(self, i: int, stamp: float) -> None:
        start = self.window_start_ts[i]
        if not math.isfinite(start):
            self.window_start_ts[i], self.estimates_seen[i] = stamp, 1
            return
        elapsed = stamp - start
        if elapsed < self.opts.loss_window_s:
            self.estimates_seen[i] += 1
            return
        expected = elapsed / self.opts.encoder_period_s  # frames due in [start, stamp)
        loss = 1.0 - self.estimates_seen[i] / expected
        if loss > self.opts.max_frame_loss:
            self._fail(f"{self.name}: {self.describe_node(i)} lost {loss:.0%} of its encoder estimates over "
                       f"{elapsed:.1f} s ({self.estimates_seen[i]} of {expected:.0f}; at most "
                       f"{self.opts.max_frame_loss:.0%} may go missing)")
        self.window_start_ts[i], self.estimates_seen[i] = stamp, 1

    def estop(self) -> None:
        self.estopped = True
        self._setpoints_due = False
        for node in self.nodes:
            self._send(cs.can_id(node, cs.Cmd.ESTOP), b"")

    # ----- frames ----------------------------------------------------------------------------------------------

    def _send(self, ident: int, data: bytes) -> None:
        self._transmit(can.Message(arbitration_id=ident, data=data, is_extended_id=False))

    def _transmit(self, msg: can.Message) -> bool:
        """Whether ``msg`` was sent (a failure faults the link)."""
        if self.bus is None:
            return False
        try:
            self.bus.send(msg)
        except can.CanError as exc:
            self._fail_bus(f"cannot send 0x{msg.arbitration_id:03X}: {exc}")
            return False
        if self._log is not None:
            msg.timestamp, msg.is_rx = time.time(), False
            self._log.on_message_received(msg)
        return True

    def _fail_bus(self, why: str) -> None:
        self._fail(f"{self.name}: bus error on {self.opts.interface} {self.opts.channel}: {why}")

    def _on_frame(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            self._fail_bus(describe_error_frame(msg))
            return
        node, cmd = cs.split_id(msg.arbitration_id)
        i = self.index.get(node)
        if i is None or msg.is_remote_frame or msg.is_extended_id:
            return  # another device's traffic, or a request some other host makes
        if cmd == cs.Cmd.HEARTBEAT:
            self._on_heartbeat(i, bytes(msg.data), msg.timestamp)
        elif cmd == cs.Cmd.GET_ENCODER_ESTIMATES:
            self._on_estimates(i, bytes(msg.data), msg.timestamp)
        elif cmd in (cs.Cmd.GET_MOTOR_ERROR, cs.Cmd.GET_ENCODER_ERROR) and msg.data:
            self._on_error_word(i, cmd, bytes(msg.data))

    def _malformed(self, i: int, what: str, data: bytes) -> bool:
        if len(data) == 8:
            return False
        self._fail(f"{self.name}: {self.describe_node(i)} sent a {what} of {len(data)} bytes (8 expected): "
                   f"{data.hex(' ') or 'empty'}")
        return True

    def _on_heartbeat(self, i: int, data: bytes, stamp: float) -> None:
        if self._malformed(i, "heartbeat", data):
            return
        hb = cs.decode_heartbeat(data)
        self.heartbeats[i], self.heartbeat_ts[i] = hb, stamp
        self.newest_ts = max(self.newest_ts, stamp)
        if self.state is not LinkState.ACTIVE or self.estopped or self._closing:
            return
        if hb.faulty:
            self._fail(f"{self.name}: {self.describe_node(i)} reports {hb.describe()}")
            self._ask_details(i, hb)
        elif hb.axis_state != cs.AxisState.CLOSED_LOOP_CONTROL:
            self._fail(f"{self.name}: {self.describe_node(i)} left closed loop: it is {cs.state_name(hb.axis_state)}")

    def _ask_details(self, i: int, hb: cs.Heartbeat) -> None:
        """The heartbeat only flags motor and encoder errors: ask the node for the error words themselves."""
        for flagged, cmd in ((hb.motor_error, cs.Cmd.GET_MOTOR_ERROR), (hb.encoder_error, cs.Cmd.GET_ENCODER_ERROR)):
            if flagged:
                self._transmit(can.Message(arbitration_id=cs.can_id(self.nodes[i], cmd), is_remote_frame=True,
                                           dlc=8, is_extended_id=False))

    def _on_error_word(self, i: int, cmd: int, data: bytes) -> None:
        what = "motor" if cmd == cs.Cmd.GET_MOTOR_ERROR else "encoder"
        word = int.from_bytes(data, "little")
        log.error("%s: %s %s error 0x%X", self.name, self.describe_node(i), what, word)
        if self.reason is not None and self.describe_node(i) in self.reason and f"{what} error 0x" not in self.reason:
            self.reason = f"{self.reason}; {what} error 0x{word:X}"

    def _on_estimates(self, i: int, data: bytes, stamp: float) -> None:
        if self._malformed(i, "encoder estimate", data):
            return
        pos, vel = cs.decode_estimates(data)
        if not (math.isfinite(pos) and math.isfinite(vel)):
            self._fail(f"{self.name}: {self.describe_node(i)} sent an encoder estimate that is not a number "
                       f"({pos}, {vel})")
            return
        self.pos_turns[i], self.vel_turns_s[i] = pos, vel
        self.estimate_ts[i] = stamp
        self.newest_ts = max(self.newest_ts, stamp)
        if self.state is LinkState.ACTIVE:
            self._count_estimate(i, stamp)

    # ----- capacity and simulation -----------------------------------------------------------------------------

    def wire_budget(self) -> WireBudget:
        feedback = len(self.nodes) * cs.cyclic_frames_per_s(self.opts.heartbeat_period_s, self.opts.encoder_period_s)
        return WireBudget(cs.max_rate_hz(self.opts.bitrate, len(self.nodes), feedback),
                          cs.budget_detail(self.opts.bitrate, len(self.nodes), feedback))

    @classmethod
    def simulated_device(cls, axis: AxisSettings) -> dict[str, Any]:
        return turns_device(axis)

    @classmethod
    def simulator(cls, name: str, options: BaseModel, axes: Sequence[AxisBinding],
                  settings: Settings | None = None) -> Simulator | None:
        from tether.daemon.sim.odrive_can import OdriveCanSimulator  # late: the simulator imports this module

        assert isinstance(options, OdriveCanOptions)
        if options.truth is None:
            return OdriveCanSimulator(name, options, axes)
        from tether.daemon.sim.cable_truth import machine_for  # late: the planner's geometry, for --sim only

        return OdriveCanSimulator(name, options, axes, truth=machine_for(settings, name, options.truth))
