"""The ``arduino_uart`` transport: ODrive v3.6 boards behind an Arduino MEGA relay, over its USB serial port.

Each tick one SETPOINT frame carries every axis (motor turns and turns/s, f32); the relay turns it into ODrive
ASCII ``p`` lines on each board's UART, polls ``f`` and sends the answers back in a FEEDBACK frame. Both sides
send heartbeats; the relay idles every motor when the host goes silent. The wire format is in
``relay_protocol.py`` and the README. An axis' ``address`` is its relay slot: ``2 * board + motor``.

Faults (the machine then stops in a controlled way): the port vanishing, CRC errors plus lost frames (ours, and
those the relay counts in its heartbeats) beyond ``max_link_errors`` in ``error_window_s``, no FEEDBACK while
setpoints flow, no relay heartbeat, a heartbeat that says the motors are no longer armed, and any ERROR frame
from the relay (decoded, naming the board, motor and axis).

Torque mode (calibration's collect): TORQUE holds every axis at a torque (``c`` on the boards), HOLD brings them
back to position control holding a position; each is sent again every RETRY_S until the relay acknowledges it,
and faults the link when it does not within ``open_timeout_s``. Setpoints keep going out every tick meanwhile,
for the feedback they bring: the relay writes no ``p`` line to a motor in torque mode (it would end torque mode).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections import deque
from collections.abc import Sequence
from typing import Any

import numpy as np
import serial
import serial_asyncio
from pydantic import BaseModel, ConfigDict, Field, model_validator

from tether.daemon.settings import AxisSettings, Settings
from tether.daemon.sim.truth_options import TruthOptions
from tether.daemon.transports import relay_protocol as rp
from tether.daemon.transports.base import AxisBinding, LinkState, Simulator, Transport, TransportError, WireBudget
from tether.daemon.transports.units import TurnsMap, turns_device
from tether.planners.base import FloatArray

log = logging.getLogger(__name__)

#: 8N1: a start bit, 8 data bits, a stop bit.
BITS_PER_BYTE = 10
#: The relay's heartbeat period (firmware constant HEARTBEAT_PERIOD_MS) and its size on the wire.
RELAY_HEARTBEAT_S = 0.1
RELAY_HEARTBEAT_BYTES = rp.OVERHEAD + 5
#: How often start-up repeats a frame the relay has not acknowledged yet.
RETRY_S = 0.25
#: Headroom for feedback velocities beyond the axis' speed limit, when sizing the boards' ``f`` replies.
REPLY_SPEED_MARGIN = 2.0


class ArduinoUartOptions(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    port: str = Field(description="the relay's serial device, e.g. /dev/ttyACM0")
    baud: int = Field(1_000_000, gt=0, description="host link baud (the MEGA's USB serial), 8N1")
    board_baud: list[int] = Field(default_factory=lambda: [115200] * rp.BOARDS, min_length=1,
                                  max_length=rp.BOARDS, description="each board's UART baud, 8N1 (board 0 first)")
    watchdog_ms: int = Field(500, ge=20, le=5000, description="the relay idles every motor after this long "
                             "without a frame from the host (a host that is not real-time can stall for 100s of "
                             "ms under load; a stall that long already faults the machine)")
    heartbeat_s: float = Field(0.05, gt=0.0, description="the host's heartbeat period")
    relay_heartbeat_timeout_s: float = Field(0.5, gt=RELAY_HEARTBEAT_S, description="fault when no relay "
                                             "heartbeat arrives for this long")
    feedback_timeout_s: float = Field(0.25, gt=0.0, description="fault when setpoints flow but no feedback "
                                      "arrives for this long")
    max_link_errors: int = Field(10, ge=0, description="CRC errors plus lost frames tolerated per error window")
    error_window_s: float = Field(1.0, gt=0.0)
    open_timeout_s: float = Field(3.0, gt=0.0, description="how long each start-up step, and each switch to "
                                  "or from torque mode, may wait for the relay (opening the MEGA's USB port resets "
                                  "it: its bootloader takes about a second)")
    truth: TruthOptions | None = Field(None, description="tetherd --sim only: the simulated cable machine differs "
                                       "from the settings so (its anchors, zeros, stiffness, encoder noise)")

    @model_validator(mode="after")
    def _heartbeat_feeds_watchdog(self) -> ArduinoUartOptions:
        if self.heartbeat_s * 1000.0 * 2 > self.watchdog_ms:
            raise ValueError(f"heartbeat_s ({self.heartbeat_s:g} s) must be at most half of watchdog_ms "
                             f"({self.watchdog_ms} ms), or the relay idles the motors between heartbeats")
        return self


def relay_slots(name: str, axes: Sequence[AxisBinding], boards: int) -> list[int]:
    """Each axis' relay slot from its address; TransportError naming the axis when one is wrong."""
    slots: list[int] = []
    for axis in axes:
        address = axis.address
        if not isinstance(address, int) or isinstance(address, bool) or not 0 <= address < 2 * boards:
            raise TransportError(f"{name}: axis {axis.name} has address {address!r}; an arduino_uart address is "
                                 f"a relay slot 0..{2 * boards - 1} (2 * board + motor)")
        if address in slots:
            other = axes[slots.index(address)].name
            raise TransportError(f"{name}: axes {other} and {axis.name} share relay slot {address}")
        slots.append(address)
    return slots


class _Link(asyncio.Protocol):
    """One opening of the port. Once the transport has let go of it (``owner`` None), its late callbacks (a
    close completes on a later loop pass) reach nothing, so they cannot disturb the next opening."""

    def __init__(self, owner: ArduinoUartTransport) -> None:
        self.owner: ArduinoUartTransport | None = owner
        self.closed: asyncio.Future[None] = asyncio.get_running_loop().create_future()

    def data_received(self, data: bytes) -> None:
        if self.owner is not None:
            self.owner._on_bytes(data)

    def connection_lost(self, exc: Exception | None) -> None:
        if not self.closed.done():
            self.closed.set_result(None)
        if self.owner is not None:
            self.owner._on_lost(exc)


class ArduinoUartTransport(Transport):
    Options = ArduinoUartOptions
    TORQUE_MODE = True

    def __init__(self, name: str, options: BaseModel, axes: Sequence[AxisBinding]) -> None:
        super().__init__(name, options, axes)
        assert isinstance(options, ArduinoUartOptions)
        self.opts = options
        self.slots = relay_slots(name, self.axes, len(options.board_baud))
        self.turns = TurnsMap(self.axes)
        # Frames list slots in ascending order; bindings may come in any order.
        self.order = np.argsort(self.slots)
        self.mask = rp.slot_mask(self.slots)
        self.mask_bytes = rp.encode_mask(self.mask)
        self.index_of = {slot: i for i, slot in enumerate(self.slots)}
        self.axis_of = {slot: self.axes[i].name for i, slot in enumerate(self.slots)}
        self.pairs = np.zeros(2 * len(self.axes), dtype="<f4")
        self._link: asyncio.Transport | None = None
        self._protocol: _Link | None = None
        self.seq = 0
        self._monitor: asyncio.Task[None] | None = None
        self._mode_change: asyncio.Task[None] | None = None  # TORQUE or HOLD, sent until acknowledged
        self._reset_link_state()

    @property
    def kind(self) -> str:
        return "arduino_uart"

    def _reset_link_state(self) -> None:
        n = len(self.axes)
        self.measured_turns = np.full(n, np.nan)
        self.measured_turns_s = np.full(n, np.nan)
        self.position, self.velocity = self.turns.from_turns(self.measured_turns, self.measured_turns_s)
        self.parser = rp.FrameParser()
        self.relay_seq = rp.SeqTracker()
        self.link_errors: deque[float] = deque()
        self.crc_errors = 0
        self.lost_frames = 0
        self.bad_at_relay = 0  # our frames the relay received with a bad CRC or never received (its heartbeats)
        now = time.monotonic()
        self.last_feedback_s = now
        self.last_heartbeat_s = now
        self.last_write_s = 0.0  # the last setpoint frame
        self.last_sent_s = 0.0  # the last frame of any kind
        self.relay_status: rp.RelayHeartbeat | None = None
        self._acks: dict[int, asyncio.Future[None]] = {}
        self._feedback_waiter: asyncio.Future[None] | None = None
        self._seen_since_poll: set[int] = set()
        self.armed = False

    # ----- lifecycle ------------------------------------------------------------------------------------------

    async def open(self) -> None:
        self.state = LinkState.OPENING
        self.reason = None
        self._reset_link_state()
        loop = asyncio.get_running_loop()
        port = self.opts.port
        try:
            self._link, self._protocol = await serial_asyncio.create_serial_connection(
                loop, lambda: _Link(self), port, baudrate=self.opts.baud)
        except (serial.SerialException, OSError, ValueError) as exc:
            self.state = LinkState.CLOSED
            raise TransportError(f"{self.name}: cannot open the relay's port {port}: {exc}") from None
        await self._arm()

    async def _arm(self) -> None:
        """CONFIG, read where the axes are, hold there, ARM; on any failure the port is let go."""
        try:
            await self._request(rp.FrameType.CONFIG, rp.encode_watchdog(self.opts.watchdog_ms), "CONFIG")
            await self._read_positions()
            held = np.where(np.isfinite(self.position), self.position, 0.0)
            # Hold where the axes are before closed loop is requested, so arming never moves them.
            self._send_setpoints(held, np.zeros_like(held))
            await self._request(rp.FrameType.ARM, self.mask_bytes, "ARM")
            self.armed = True
        except TransportError:
            await self._drop_link()
            self.state = LinkState.CLOSED
            raise
        self.state = LinkState.ACTIVE
        self._monitor = asyncio.get_running_loop().create_task(self._watch(), name=f"{self.name}-relay-monitor")
        log.info("%s: relay on %s armed %d axes", self.name, self.opts.port, len(self.axes))

    async def recover(self) -> None:
        """After ``clear``. A port that still works is re-armed in place, without setting the motors idle in
        between (on a cable machine idle lets the load down); a port that went away is opened again."""
        if self._link is None or self._link.is_closing():
            await self.close()
            await self.open()
            return
        await self._stop_monitor()
        self._cancel_mode_change()
        self.state = LinkState.OPENING
        self.reason = None
        self._reset_link_state()
        await self._arm()

    def _send_acked(self, ftype: rp.FrameType, payload: bytes) -> asyncio.Future[None]:
        """Send a frame the relay acknowledges; the future is done when it does."""
        future: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        self._acks[self.seq] = future
        self._send(ftype, payload)
        return future

    async def _request(self, ftype: rp.FrameType, payload: bytes, what: str,
                       first: asyncio.Future[None] | None = None, starting: bool = True) -> None:
        """Send a frame the relay acknowledges (``first``: already sent), again every RETRY_S until it does (a MEGA
        whose port was just opened is still in its bootloader and drops what it hears)."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.opts.open_timeout_s
        waiting = [first if first is not None else self._send_acked(ftype, payload)]
        while True:
            done, _ = await asyncio.wait(waiting, timeout=min(RETRY_S, max(0.0, deadline - loop.time())),
                                         return_when=asyncio.FIRST_COMPLETED)
            if done or self._link is None or loop.time() >= deadline:
                break
            waiting.append(self._send_acked(ftype, payload))
        for future in waiting:
            future.cancel()
        self._check_not_failed()
        if not done:
            hint = f" (is the relay firmware running at {self.opts.baud} baud?)" if starting else ""
            raise TransportError(f"{self.name}: the relay on {self.opts.port} did not acknowledge {what} within "
                                 f"{self.opts.open_timeout_s:g} s{hint}")

    async def _read_positions(self) -> None:
        self._feedback_waiter = asyncio.get_running_loop().create_future()
        self._seen_since_poll = set()
        self._send(rp.FrameType.POLL, self.mask_bytes)
        try:
            await asyncio.wait_for(self._feedback_waiter, self.opts.open_timeout_s)
        except TimeoutError:
            missing = [self.axis_of[s] for s in self.slots if s not in self._seen_since_poll]
            raise TransportError(f"{self.name}: no position from the relay for {', '.join(missing)} within "
                                 f"{self.opts.open_timeout_s:g} s") from None
        finally:
            self._feedback_waiter = None
        self._check_not_failed()

    def _check_not_failed(self) -> None:
        if self.reason is not None:
            raise TransportError(self.reason)

    async def _stop_monitor(self) -> None:
        if self._monitor is not None:
            self._monitor.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._monitor
            self._monitor = None

    async def close(self) -> None:
        await self._stop_monitor()
        self._cancel_mode_change()
        if self._link is not None and not self._link.is_closing():
            self._send(rp.FrameType.IDLE, self.mask_bytes)  # leave the motors safe
        await self._drop_link()
        self.state = LinkState.CLOSED

    async def _drop_link(self) -> None:
        link, protocol = self._link, self._protocol
        self._link = self._protocol = None
        if protocol is not None:
            protocol.owner = None
        if link is not None:
            link.close()  # flushes what is queued (the IDLE frame), then releases the port
            if protocol is not None:
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(asyncio.shield(protocol.closed), 1.0)

    # ----- the tick -------------------------------------------------------------------------------------------

    def write(self, position: FloatArray, velocity: FloatArray, dt_s: float) -> None:
        # Also in FAULTED while the port works: a fault brakes through these setpoints.
        if self.state in (LinkState.ACTIVE, LinkState.FAULTED) and self._link is not None:
            self._send_setpoints(*self.turns.to_turns(position, velocity))
            self.last_write_s = time.monotonic()

    def _send_setpoints(self, turns: FloatArray, turns_s: FloatArray) -> None:
        pairs = self.pairs
        pairs[0::2] = turns[self.order]
        pairs[1::2] = turns_s[self.order]
        self._send(rp.FrameType.SETPOINT, self.mask_bytes + pairs.tobytes())

    def _send(self, ftype: int, payload: bytes = b"") -> None:
        if self._link is None or self._link.is_closing():
            return
        self._link.write(rp.encode_frame(self.seq, ftype, payload))
        self.seq = (self.seq + 1) & 0xFF
        self.last_sent_s = time.monotonic()

    def feedback(self) -> tuple[FloatArray, FloatArray]:
        return self.position, self.velocity

    # ----- torque mode (calibration) --------------------------------------------------------------------------

    def hold_tension(self, tensions_n: FloatArray) -> None:
        """Every winch holds its cable at ``tensions_n`` (N) in torque mode (``TurnsMap.reel_in_torque_nm``: the
        torque toward reeling in); ``hold_position`` goes back."""
        torque_nm = self.turns.reel_in_torque_nm(self.position, tensions_n)
        self._change_mode(rp.FrameType.TORQUE, torque_nm, "torque mode")

    def hold_position(self, position: FloatArray) -> None:
        """Back to position control, holding ``position`` (axis units: where the encoders are, so that nothing
        moves)."""
        turns, _ = self.turns.to_turns(np.asarray(position, dtype=float), np.zeros(len(self.axes)))
        self._change_mode(rp.FrameType.HOLD, turns, "the return to position control")

    def _change_mode(self, ftype: rp.FrameType, values: FloatArray, what: str) -> None:
        """Send TORQUE or HOLD now (each axis' value, in binding order); again until the relay acknowledges it,
        else fault. Never blocks. A change asked for while another is unacknowledged replaces it."""
        self._cancel_mode_change()
        payload = rp.encode_values(self.mask, np.asarray(values, dtype=float)[self.order].tolist())
        if self._link is None or self._link.is_closing():
            raise TransportError(f"{self.name}: the relay's port {self.opts.port} is closed: cannot ask for {what}")
        first = self._send_acked(ftype, payload)
        self._mode_change = asyncio.get_running_loop().create_task(self._confirm(ftype, payload, what, first),
                                                                   name=f"{self.name}-relay-{ftype.name.lower()}")

    async def _confirm(self, ftype: rp.FrameType, payload: bytes, what: str, first: asyncio.Future[None]) -> None:
        try:
            await self._request(ftype, payload, what, first, starting=False)
        except TransportError as exc:
            self._fail(str(exc))

    def _cancel_mode_change(self) -> None:
        if self._mode_change is not None:
            self._mode_change.cancel()
            self._mode_change = None

    def estop(self) -> None:
        self.armed = False
        self._cancel_mode_change()  # a TORQUE asked for again after this would be a winch told to pull
        self._send(rp.FrameType.IDLE, self.mask_bytes)

    # ----- what the relay sends -------------------------------------------------------------------------------

    def _on_bytes(self, data: bytes) -> None:
        errors_before = self.parser.crc_errors
        for frame in self.parser.feed(data):
            lost = self.relay_seq.see(frame.seq)
            if lost:
                self.lost_frames += lost
                self._link_error(lost)
            try:
                self._handle(frame)
            except rp.ProtocolError as exc:
                self._link_error(1)
                log.warning("%s: malformed frame from the relay: %s", self.name, exc)
        new_crc = self.parser.crc_errors - errors_before
        if new_crc:
            self.crc_errors += new_crc
            self._link_error(new_crc)

    def _handle(self, frame: rp.Frame) -> None:
        now = time.monotonic()
        if frame.type == rp.FrameType.FEEDBACK:
            slots, pairs = rp.decode_pairs(frame.payload)
            ours = [(self.index_of[s], p, v) for s, (p, v) in zip(slots, pairs, strict=True) if s in self.index_of]
            for i, p, v in ours:
                self.measured_turns[i], self.measured_turns_s[i] = p, v
            self.position, self.velocity = self.turns.from_turns(self.measured_turns, self.measured_turns_s)
            self._seen_since_poll.update(slots)
            self.last_feedback_s = now
            waiter = self._feedback_waiter
            if waiter is not None and not waiter.done() and self._seen_since_poll >= set(self.slots):
                waiter.set_result(None)
        elif frame.type == rp.FrameType.HEARTBEAT:
            previous, status = self.relay_status, rp.RelayHeartbeat.decode(frame.payload)
            self.relay_status = status
            self.last_heartbeat_s = now
            if previous is not None:  # what the relay counted on our frames since its last heartbeat (u16 counters)
                bad = ((status.crc_errors - previous.crc_errors) & 0xFFFF) + ((status.seq_gaps - previous.seq_gaps)
                                                                               & 0xFFFF)
                if bad:
                    self.bad_at_relay += bad
                    self._link_error(bad)
            if self.armed and not status.flags & rp.ARMED:
                # Sent after our ARM was acknowledged, so the relay lost it: a reset (USB, brown-out) or its
                # watchdog, whose error frame may have been lost.
                self._fail(f"{self.name}: the relay on {self.opts.port} reports its motors not armed "
                           f"({'its watchdog tripped' if status.flags & rp.WATCHDOG_TRIPPED else 'did it reset?'})")
        elif frame.type == rp.FrameType.ACK:
            if len(frame.payload) != 2:
                raise rp.ProtocolError(f"an ACK is 2 bytes, got {len(frame.payload)}")
            future = self._acks.pop(frame.payload[0], None)
            if future is not None and not future.done():
                future.set_result(None)
        elif frame.type == rp.FrameType.ERROR:
            error = rp.RelayError.decode(frame.payload)
            if error.code == rp.ErrorCode.WATCHDOG and not self.armed:
                # We were away (closed, reopening): the relay idled the motors as it should, and ARM re-arms them.
                log.info("%s: %s", self.name, error.describe())
                return
            self._fail(f"{self.name}: {error.describe(self.axis_of)}")
        else:
            raise rp.ProtocolError(f"unknown frame type 0x{frame.type:02x} from the relay")

    def _link_error(self, count: int) -> None:
        now = time.monotonic()
        self.link_errors.extend([now] * count)
        while self.link_errors and self.link_errors[0] < now - self.opts.error_window_s:
            self.link_errors.popleft()
        if len(self.link_errors) > self.opts.max_link_errors:
            self._fail(f"{self.name}: relay link on {self.opts.port}: {len(self.link_errors)} bad or lost frames "
                       f"in {self.opts.error_window_s:g} s (limit {self.opts.max_link_errors}; so far "
                       f"{self.crc_errors} CRC errors, {self.lost_frames} lost frames from the relay, "
                       f"{self.bad_at_relay} bad or lost frames at the relay)")

    def _on_lost(self, exc: Exception | None) -> None:
        self._link = self._protocol = None
        if self.state in (LinkState.ACTIVE, LinkState.OPENING):
            self._fail(f"{self.name}: the relay's port {self.opts.port} went away"
                       + (f": {exc}" if exc is not None else ""))
        for future in self._acks.values():
            if not future.done():
                future.cancel()

    def _fail(self, reason: str) -> None:
        if self.state is not LinkState.FAULTED:
            log.error("%s", reason)
        super()._fail(reason)

    async def _watch(self) -> None:
        """Heartbeats out; relay heartbeats and feedback watched. Any frame feeds the relay's host-silence
        watchdog, so a heartbeat goes out only when nothing else has for a period: while setpoints flow (every
        tick, 10 Hz at rest) most heartbeats would be writes that say nothing new."""
        opts = self.opts
        while True:
            if time.monotonic() - self.last_sent_s >= opts.heartbeat_s:
                self._send(rp.FrameType.HEARTBEAT)
            asleep = time.monotonic()
            await asyncio.sleep(opts.heartbeat_s)
            now = time.monotonic()
            if now - asleep > 2 * opts.heartbeat_s:
                # This process was stalled: the relay's frames may be waiting unread (uvloop runs timers before
                # I/O). Judge the relay on the next round, not for the time we were not looking.
                continue
            silent = now - self.last_heartbeat_s
            if silent > opts.relay_heartbeat_timeout_s:
                self._fail(f"{self.name}: no heartbeat from the relay on {opts.port} for {silent:.2f} s "
                           f"(limit {opts.relay_heartbeat_timeout_s:g} s)")
            starved = now - self.last_feedback_s
            if now - self.last_write_s < opts.feedback_timeout_s and starved > opts.feedback_timeout_s:
                self._fail(f"{self.name}: no feedback from the relay on {opts.port} for {starved:.2f} s while "
                           f"setpoints are sent (limit {opts.feedback_timeout_s:g} s)")

    # ----- capacity and simulation ----------------------------------------------------------------------------

    def wire_budget(self) -> WireBudget:
        return relay_budget(self.opts, self.axes, self.slots)

    @classmethod
    def simulated_device(cls, axis: AxisSettings) -> dict[str, Any]:
        return turns_device(axis)

    @classmethod
    def simulator(cls, name: str, options: BaseModel, axes: Sequence[AxisBinding],
                  settings: Settings | None = None) -> Simulator:
        from tether.daemon.sim.relay_sim import RelaySimulator  # late: the simulator imports this module

        assert isinstance(options, ArduinoUartOptions)
        if options.truth is None:
            return RelaySimulator(options, axes)
        from tether.daemon.sim.cable_truth import TorqueWinches, machine_for  # late: the planner's geometry

        return RelaySimulator(options, axes, winches=TorqueWinches(name, machine_for(settings, name, options.truth),
                                                                   axes))


def relay_budget(opts: ArduinoUartOptions, axes: Sequence[AxisBinding], slots: Sequence[int]) -> WireBudget:
    """The highest tick rate every leg carries: the host link each way (setpoint frames out; feedback frames
    and heartbeats back) and each board's UART (``p`` lines and one ``f`` poll out, one reply back), from the
    longest lines the axes' limits allow."""
    n = len(axes)
    boards = sorted({s // rp.MOTORS_PER_BOARD for s in slots})
    legs: list[tuple[float, str]] = []
    host_bps = opts.baud / BITS_PER_BYTE
    out = rp.OVERHEAD + 2 + 8 * n
    out_hz = (host_bps - rp.OVERHEAD / opts.heartbeat_s) / out
    legs.append((out_hz, f"host -> relay at {opts.baud} baud: {out} B/tick -> {out_hz:.0f} Hz"))
    back = rp.OVERHEAD + 2 + 8 * len(boards)
    back_hz = (host_bps - RELAY_HEARTBEAT_BYTES / RELAY_HEARTBEAT_S) / back
    legs.append((back_hz, f"relay -> host: {back} B/tick feedback -> {back_hz:.0f} Hz"))
    for board in boards:
        baud = opts.board_baud[board] if board < len(opts.board_baud) else opts.board_baud[-1]
        tx = len(rp.poll_line(0))
        rx = 0
        for axis, slot in zip(axes, slots, strict=True):
            if slot // rp.MOTORS_PER_BOARD != board:
                continue
            low, high, _, speed = axis.settings.limits()[:4]
            scale, offset = axis.settings.turns_per_unit(), axis.settings.turns_at_zero
            ends = [offset + scale * low, offset + scale * high]
            vmax = scale * speed
            tx += max(len(rp.setpoint_line(slot % 2, t, -vmax)) for t in ends)
            rx = max(rx, *(len(f"{t:f} {-vmax * REPLY_SPEED_MARGIN:f}\r\n") for t in ends))
        hz = baud / BITS_PER_BYTE / max(tx, rx)
        legs.append((hz, f"board {board} at {baud} baud: {tx} B/tick out, {rx} B back -> {hz:.0f} Hz"))
    rate, worst = min(legs)
    detail = "; ".join(text for _, text in legs) + f". Limit: {worst.split(':')[0]}"
    return WireBudget(max_rate_hz=rate, detail=detail)
