"""The ``servo_serial`` transport: 12 (or any number of) servos on one serial controller, the protocol chosen in
settings: Lynxmotion SSC-32U, Pololu Maestro or a Dynamixel Protocol 2.0 chain, through pyserial-asyncio.

Each tick all servos get their setpoints in one transaction (a group move, Set Multiple Targets, a Sync Write).
The controller is polled at ``poll_hz``: a reply that does not come within ``timeout_s`` is a fault, as is a port
that vanishes, an error the device reports, garbled bytes, or a pulse read back that was never commanded.

Feedback: a Dynamixel measures where it is (Sync Read of present position and velocity). Hobby servos on an
SSC-32U or a Maestro report nothing: the feedback is the commanded position run through a model of the servo's
expected motion (its rated speed and lag), while the controller's read-back pulses check the link.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Sequence

import numpy as np
import serial
import serial_asyncio
from pydantic import BaseModel

from tether.daemon.settings import Settings
from tether.daemon.sim.motor import FirstOrderMotors
from tether.daemon.transports.base import AxisBinding, LinkState, Simulator, Transport, TransportError, WireBudget
from tether.daemon.transports.servo.mapping import ServoMap
from tether.daemon.transports.servo.options import (
    DynamixelOptions,
    MaestroOptions,
    ServoSerialOptions,
    Ssc32Options,
)
from tether.daemon.transports.servo.sessions import (
    DynamixelSession,
    MaestroSession,
    Session,
    SessionFault,
    Ssc32Session,
)
from tether.planners.base import FloatArray

log = logging.getLogger(__name__)

#: Address ranges per protocol (SSC-32U channels, Mini Maestro 24 channels, Dynamixel ids).
ADDRESSES = {"ssc32": range(32), "maestro": range(24), "dynamixel": range(253)}
#: More than this many ticks of bytes waiting to go out: the wire cannot carry the loop rate.
BACKLOG_TICKS = 4
UNITS = {"ssc32": "us", "maestro": "us", "dynamixel": "ticks"}


def servo_map(options: Ssc32Options | MaestroOptions | DynamixelOptions, axes: Sequence[AxisBinding]) -> ServoMap:
    return ServoMap([options.channel_for(a.name).channel(a.name, int(a.address or 0)) for a in axes],
                    UNITS[options.protocol])


def check_axes(options: Ssc32Options | MaestroOptions | DynamixelOptions,
               axes: Sequence[AxisBinding]) -> list[tuple[str, str]]:
    """(field, reason) for every axis this transport cannot drive: a bad address, a channel table entry that
    names no axis, a mapping that would command a servo outside its range."""
    problems: list[tuple[str, str]] = []
    names = {a.name for a in axes}
    problems += [(f"channels.{name}", "no axis of this transport has that name") for name in options.channels
                 if name not in names]
    seen: dict[int, str] = {}
    valid = ADDRESSES[options.protocol]
    for a in axes:
        if not isinstance(a.address, int) or isinstance(a.address, bool) or a.address not in valid:
            problems.append((f"axes.{a.name}.address", f"{options.protocol} needs an integer address in "
                             f"{valid.start}..{valid.stop - 1}, not {a.address!r}"))
        elif a.address in seen:
            problems.append((f"axes.{a.name}.address", f"address {a.address} is also {seen[a.address]}'s"))
        else:
            seen[a.address] = a.name
        if a.settings.kind != "rotary":
            problems.append((f"axes.{a.name}.kind", "a servo joint is a rotary axis (rad)"))
    if problems:
        return problems
    limits = [a.settings.limits() for a in axes]
    low = np.array([lim.low for lim in limits])
    high = np.array([lim.high for lim in limits])
    return [(f"channels.{axis}", reason) for axis, reason in servo_map(options, axes).check_range(low, high)]


class _Link(asyncio.Protocol):
    def __init__(self, owner: ServoSerialTransport) -> None:
        self.owner = owner

    def data_received(self, data: bytes) -> None:
        self.owner._on_data(data)

    def connection_lost(self, exc: Exception | None) -> None:
        self.owner._on_lost(exc)


class ServoSerialTransport(Transport):
    Options = ServoSerialOptions

    def __init__(self, name: str, options: BaseModel, axes: Sequence[AxisBinding]) -> None:
        super().__init__(name, options, axes)
        assert isinstance(options, ServoSerialOptions)
        self.opts = options.root
        problems = check_axes(self.opts, axes)
        if problems:
            raise TransportError(f"{name}: " + "; ".join(f"{field}: {reason}" for field, reason in problems))
        self.map = servo_map(self.opts, axes)
        limits = [a.settings.limits() for a in axes]
        self.home = np.array([lim.home for lim in limits], dtype=float)
        self.low = np.array([lim.low for lim in limits], dtype=float)
        self.high = np.array([lim.high for lim in limits], dtype=float)
        self.session = self._new_session()
        self.model: FirstOrderMotors | None = None
        self._serial: asyncio.Transport | None = None
        self._closing = False
        self._cut = False
        self._poll_sent = 0.0
        self._next_poll = 0.0
        self._deferred = b""
        self._reply = asyncio.Event()
        self._over = np.zeros(len(self.axes), dtype=int)
        self._setpoint = self.home.copy()
        self._polled_setpoint = self.home.copy()
        self._tick_bytes = self.session.traffic().tick_tx

    @property
    def kind(self) -> str:
        return f"servo_serial/{self.opts.protocol}"

    def _new_session(self) -> Session:
        o = self.opts
        if isinstance(o, Ssc32Options):
            return Ssc32Session(self.map, o.readback_tolerance_us)
        if isinstance(o, MaestroOptions):
            return MaestroSession(self.map, o.readback_tolerance_us, o.crc)
        return DynamixelSession(self.map, o.return_delay_us * 1e-6)

    # ----- lifecycle -------------------------------------------------------------------------------------------

    async def open(self) -> None:
        self.state, self.reason = LinkState.OPENING, None
        self.session = self._new_session()
        self._cut, self._closing, self._deferred = False, False, b""
        self._over[:] = 0
        loop = asyncio.get_running_loop()
        try:
            self._serial, _ = await serial_asyncio.create_serial_connection(
                loop, lambda: _Link(self), self.opts.port, baudrate=self.opts.baud)
        except (serial.SerialException, OSError, ValueError) as exc:
            self.state = LinkState.CLOSED
            raise TransportError(f"{self.name}: cannot open {self.opts.port}: {exc}") from None
        self._send(self.session.startup() + self._poll(time.monotonic()))
        reason: str | None = None
        try:
            await asyncio.wait_for(self._first_reply(), self.opts.open_timeout_s)
        except TimeoutError:
            reason = (f"{self.name}: no reply from {self.session.waiting_for()} on {self.opts.port} within "
                      f"{self.opts.open_timeout_s:g} s")
        else:
            reason = self.reason if self.state is LinkState.FAULTED else None
        if reason is not None:
            await self._disconnect(release=False)
            raise TransportError(reason)
        self._start_model()
        self._send(self.session.arm())
        self.state = LinkState.ACTIVE
        log.info("%s: %s on %s at %d baud, %d servos", self.name, self.session.device, self.opts.port,
                 self.opts.baud, len(self.axes))

    async def _first_reply(self) -> None:
        while self.session.readings == 0 and self.state is LinkState.OPENING:
            self._reply.clear()
            await self._reply.wait()

    def _start_model(self) -> None:
        """Where the servos start: measured (Dynamixel), or the pulses a running controller still sends (a
        restarted daemon), else the home position."""
        seen = self.map.from_device(self.session.measured)
        known = np.isfinite(seen) & (self.session.measured > 0) & (seen >= self.low) & (seen <= self.high)
        start = np.where(known, seen, self.home)
        self._setpoint = start.copy()
        if not self.session.measures_servo:
            assert isinstance(self.opts, Ssc32Options | MaestroOptions)
            speed = np.full(len(self.axes), self.opts.servo_speed_rad_s)
            self.model = FirstOrderMotors(start, self.opts.servo_time_constant_s, speed)

    async def close(self) -> None:
        await self._disconnect(release=self.opts.release_on_close)
        self.state = LinkState.CLOSED

    async def _disconnect(self, release: bool) -> None:
        link, self._serial = self._serial, None
        if link is None:
            return
        self._closing = True
        if release and not link.is_closing():
            link.write(self.session.cut())  # never empty
        link.close()  # flushes what is queued, then closes
        for _ in range(50):
            if link.get_write_buffer_size() == 0:
                break
            await asyncio.sleep(0.01)
        await asyncio.sleep(0)

    async def recover(self) -> None:
        """After ``clear``: reconnect (the port may have come back) and check the controller answers."""
        await self._disconnect(release=False)
        await self.open()

    # ----- the tick --------------------------------------------------------------------------------------------

    def _poll(self, now: float) -> bytes:
        self._poll_sent = now
        self._next_poll = now + 1.0 / self.opts.poll_hz
        self._polled_setpoint = self._setpoint.copy()
        return self.session.poll()

    def write(self, position: FloatArray, velocity: FloatArray, dt_s: float) -> None:
        link = self._serial
        if link is None or self._cut or self.state not in (LinkState.ACTIVE, LinkState.FAULTED):
            return
        self._setpoint = np.clip(position, self.low, self.high)
        out = self.session.command(self.map.to_device(self._setpoint), dt_s)
        if self.model is not None:
            self.model.advance(self._setpoint, dt_s)
        if self.state is not LinkState.ACTIVE:  # after a fault the servos still get the braking setpoints
            link.write(out)
            return
        now = time.monotonic()
        polled = False
        if self.session.awaiting:
            # A reply already in the kernel's buffer is not late: the event loop reads it before the next tick
            # (the whole process may just have been off the CPU).
            if now - self._poll_sent > self.opts.timeout_s and not self._bytes_waiting():
                self._fail(f"{self.name}: no reply from {self.session.waiting_for()} within "
                           f"{self.opts.timeout_s * 1000:g} ms")
        elif now >= self._next_poll - 0.5 * dt_s:  # on the tick grid: poll_hz = the loop rate polls every tick
            out += self._poll(now)
            polled = True
        if self.session.half_duplex and self.session.awaiting and not polled and self.state is LinkState.ACTIVE:
            self._deferred = out  # never talk over the servos' replies; the latest setpoint goes once they end
            return
        link.write(out)
        backlog = link.get_write_buffer_size()
        if backlog > BACKLOG_TICKS * self._tick_bytes:
            self._fail(f"{self.name}: {backlog} bytes waiting to go out to {self.opts.port}: {self.opts.baud} baud "
                       f"cannot carry this loop rate (see the wire budget)")

    def _bytes_waiting(self) -> int:
        port = getattr(self._serial, "serial", None)
        try:
            return int(port.in_waiting) if port is not None else 0
        except (OSError, serial.SerialException):
            return 0

    def _send(self, data: bytes) -> None:
        if data and self._serial is not None:  # an empty write would wedge pyserial-asyncio's writer
            self._serial.write(data)

    def feedback(self) -> tuple[FloatArray, FloatArray]:
        if self.model is not None:
            return self.model.position, self.model.velocity
        position = self.map.from_device(self.session.measured)
        velocity = self.session.measured_velocity * np.sign(self.map.gain) * self._velocity_unit()
        return position, velocity

    def _velocity_unit(self) -> float:
        return self.opts.velocity_unit_rad_s if isinstance(self.opts, DynamixelOptions) else 0.0

    def estop(self) -> None:
        self._cut = True
        self._deferred = b""
        self._send(self.session.cut())
        if self.model is not None:
            self.model.stop()

    # ----- I/O callbacks (on the event loop, outside the tick) -------------------------------------------------

    def _on_data(self, data: bytes) -> None:
        readings = self.session.readings
        try:
            self._send(self.session.receive(data))
        except SessionFault as exc:
            self._fail(f"{self.name}: {exc}")
            self._reply.set()
        if self.session.readings != readings:
            self._reply.set()
            self._check_following()
        if self._deferred and not self.session.awaiting:
            self._send(self._deferred)
            self._deferred = b""

    def _on_lost(self, exc: Exception | None) -> None:
        if not self._closing:
            self._fail(f"{self.name}: {self.opts.port} vanished ({exc or 'closed by the device'})")
            self._serial = None
        self._reply.set()

    def _check_following(self) -> None:
        if not isinstance(self.opts, DynamixelOptions) or self.state is not LinkState.ACTIVE:
            return
        error = np.abs(self.map.from_device(self.session.measured) - self._polled_setpoint)
        over = error > self.opts.following_error_rad
        self._over = np.where(over, self._over + 1, 0)
        bad = np.flatnonzero(self._over >= self.opts.following_error_reads)
        if bad.size:
            i = int(bad[0])
            self._fail(f"{self.name}: {self.axes[i].name} (Dynamixel id {self.map.channels[i].address}) is "
                       f"{error[i]:.3f} rad from its setpoint on {self._over[i]} reads in a row (limit "
                       f"{self.opts.following_error_rad:g} rad): blocked, overloaded, or not getting its goals")

    # ----- capacity and simulation -----------------------------------------------------------------------------

    def wire_budget(self) -> WireBudget:
        return wire_budget(self.session, self.opts.baud, self.opts.poll_hz)

    @classmethod
    def validate_axes(cls, options: BaseModel, axes: Sequence[AxisBinding]) -> list[tuple[str, str]]:
        assert isinstance(options, ServoSerialOptions)
        return check_axes(options.root, axes)

    @classmethod
    def simulator(cls, name: str, options: BaseModel, axes: Sequence[AxisBinding],
                  settings: Settings | None = None) -> Simulator | None:
        from tether.daemon.sim.servos import simulator_for

        assert isinstance(options, ServoSerialOptions)
        if options.root.physics is None:
            return simulator_for(options.root, axes)
        if settings is None:
            raise TransportError(f"{name}: the physics simulator needs the machine's settings (its gait planner)")
        from tether.daemon.sim.physics_setup import real_time_physics  # late: MuJoCo only for physics

        return simulator_for(options.root, axes, physics=real_time_physics(settings, name, axes, "--sim"))


def wire_budget(session: Session, baud: int, poll_hz: float) -> WireBudget:
    """The highest tick rate whose setpoints fit on the wire beside the polls (8N1: 10 bits a byte). A full-duplex
    line carries the host's bytes on their own wire; a half-duplex bus (Dynamixel) shares its one wire with the
    replies and with each servo's return delay."""
    t = session.traffic()
    bytes_s = baud / 10.0
    if session.half_duplex:
        busy = poll_hz * ((t.poll_tx + t.poll_rx) / bytes_s + t.reply_delay_s)
        rate = max(0.0, 1.0 - busy) * bytes_s / t.tick_tx
        detail = (f"{baud} baud = {bytes_s:.0f} B/s half duplex; {t.tick_tx} B Sync Write per tick; reads at "
                  f"{poll_hz:g} Hz ({t.poll_tx} B out, {t.poll_rx} B of status back, "
                  f"{t.reply_delay_s * 1e6:.0f} us return delay) take {busy:.1%} of the line")
    else:
        polls = poll_hz * t.poll_tx
        rate = max(0.0, bytes_s - polls) / t.tick_tx
        detail = (f"{baud} baud = {bytes_s:.0f} B/s; {t.tick_tx} B per tick ({session.device}), queries "
                  f"{t.poll_tx} B at {poll_hz:g} Hz ({polls:.0f} B/s; replies {t.poll_rx} B on the other wire)")
    return WireBudget(max_rate_hz=rate, detail=f"{detail} -> {rate:.0f} Hz")
