"""Servo controllers on a pty, each speaking its real wire protocol: an SSC-32U, a Pololu Maestro and a chain of
Dynamixel X-series servos. Each parses what the host sends, moves its servos (``ServoModel``: velocity-limited
first-order models, or the joints of the robot's physics model, ``physics_servos``) and answers queries or status
packets as the device would. Fault injection: the pty vanishes or comes back (``port``), bytes are garbled
(``port.garble``), a Dynamixel reports a hardware error.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import struct
import time
from abc import abstractmethod
from collections.abc import Callable, Sequence

import numpy as np
from pydantic import BaseModel

from tether.daemon.sim.motor import FirstOrderMotors, ServoModel
from tether.daemon.sim.physics_servos import PhysicsServos, RealTimePhysics
from tether.daemon.sim.pty import PtyPort
from tether.daemon.transports.base import AxisBinding, Simulator
from tether.daemon.transports.servo import dynamixel, maestro, ssc32
from tether.daemon.transports.servo.options import (
    DynamixelOptions,
    MaestroOptions,
    ServoSerialOptions,
    Ssc32Options,
)
from tether.daemon.transports.servo_serial import servo_map

#: Servo model: rated speed (about 0.2 s per 60 degrees) and lag.
SERVO_SPEED_RAD_S = 5.2
SERVO_TIME_CONSTANT_S = 0.02
#: How often the servo models move.
STEP_S = 0.005


class ServoSimulator(Simulator):
    """The common part: a pty, a periodic model step and the options that reach the pty. With ``physics`` the
    servos are that model's joints (``PhysicsServos``) instead of first-order servo models."""

    def __init__(self, options: Ssc32Options | MaestroOptions | DynamixelOptions, axes: Sequence[AxisBinding],
                 link: str | None = None, physics: RealTimePhysics | None = None) -> None:
        self.options = options
        self.axes = tuple(axes)
        self.physics = physics
        self.port = PtyPort(self._received, link)
        self._task: asyncio.Task[None] | None = None
        self.protocol_errors = 0  # commands the device could not parse (what a real one ignores)

    def servo_model(self, slots: list[int], size: int, first_order: Callable[[], FirstOrderMotors]) -> ServoModel:
        """The servos of channels ``slots`` (one per axis) among ``size``: physics joints or first-order models."""
        if self.physics is None:
            return first_order()
        return PhysicsServos(self.physics, servo_map(self.options, self.axes), slots, size)

    async def start(self) -> BaseModel:
        if self.physics is not None:
            self.physics.start()
        self.port.open()
        self._task = asyncio.get_running_loop().create_task(self._run(), name=f"sim-{self.options.protocol}")
        return ServoSerialOptions(self.options.model_copy(update={"port": self.port.path}))

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        self.port.close()
        if self.physics is not None:
            self.physics.stop()

    async def _run(self) -> None:
        last = time.monotonic()
        while True:
            await asyncio.sleep(STEP_S)
            now = time.monotonic()
            self.step(now, now - last)
            last = now

    def _received(self, data: bytes) -> None:
        self.port.write(self.feed(data, time.monotonic()))

    @abstractmethod
    def feed(self, data: bytes, now: float) -> bytes:
        """Bytes from the host -> the device's reply bytes."""

    @abstractmethod
    def step(self, now: float, dt_s: float) -> None: ...


class _PulseController(ServoSimulator):
    """A hobby-servo controller: an output pulse per channel (0: none) and a servo model following it."""

    CHANNELS: int

    def __init__(self, options: Ssc32Options | MaestroOptions, axes: Sequence[AxisBinding],
                 link: str | None = None, physics: RealTimePhysics | None = None) -> None:
        super().__init__(options, axes, link, physics)
        self.output_us = np.zeros(self.CHANNELS)  # the pulse each channel sends now
        speed = SERVO_SPEED_RAD_S * np.full(self.CHANNELS, 2000.0 / math.pi)
        for a in axes:
            speed[int(a.address or 0)] = SERVO_SPEED_RAD_S * options.channel_for(a.name).us_per_rad
        self.servo_us = self.servo_model(
            [int(a.address or 0) for a in axes], self.CHANNELS,
            lambda: FirstOrderMotors(np.full(self.CHANNELS, 1500.0), SERVO_TIME_CONSTANT_S, speed))

    def step(self, now: float, dt_s: float) -> None:
        self.move_outputs(now)
        driven = self.output_us > 0
        self.servo_us.advance(np.where(driven, self.output_us, self.servo_us.position), max(dt_s, 1e-6))

    @abstractmethod
    def move_outputs(self, now: float) -> None: ...


class Ssc32Simulator(_PulseController):
    """SSC-32U: group moves interpolate every channel linearly over ``T`` ms; ``QP`` answers the pulse / 10."""

    CHANNELS = ssc32.CHANNELS

    def __init__(self, options: Ssc32Options, axes: Sequence[AxisBinding], link: str | None = None,
                 physics: RealTimePhysics | None = None) -> None:
        super().__init__(options, axes, link, physics)
        self.line = bytearray()
        self.start_us = np.zeros(self.CHANNELS)
        self.target_us = np.zeros(self.CHANNELS)
        self.move_start = 0.0
        self.move_s = 0.0

    def feed(self, data: bytes, now: float) -> bytes:
        reply = bytearray()
        burst = False
        for byte in data:
            if byte == 0x0D:
                if burst:
                    # Lines that reach us together were sent a tick apart, and a real board gets them at wire
                    # speed: the move before this one has run its course.
                    self.move_s = 0.0
                reply += self._line(bytes(self.line), now)
                self.line.clear()
                burst = True
            elif len(self.line) < 1024:
                self.line.append(byte)
        return bytes(reply)

    def _line(self, line: bytes, now: float) -> bytes:
        try:
            command = ssc32.parse_line(line)
        except ssc32.LineError:
            self.protocol_errors += 1
            return b""
        if isinstance(command, ssc32.Query):
            self.move_outputs(now)
            return bytes(int(self.output_us[ch]) // 10 for ch in command.channels)
        self.move_outputs(now)
        self.start_us = self.output_us.copy()
        for ch, us in command.pulses.items():
            self.target_us[ch] = us
            if us == 0 or self.start_us[ch] == 0:  # off, or the first pulse: no interpolation
                self.start_us[ch] = us
        self.move_start, self.move_s = now, (command.time_ms or 0) / 1000.0
        return b""

    def move_outputs(self, now: float) -> None:
        share = 1.0 if self.move_s <= 0 else min(1.0, (now - self.move_start) / self.move_s)
        self.output_us = np.rint(self.start_us + (self.target_us - self.start_us) * share)


class MaestroSimulator(_PulseController):
    """Mini Maestro 24, compact protocol: Set Target, Set Multiple Targets, Get Position, Get Errors, Go Home,
    with CRC-7 checked when the options enable it. No speed or acceleration limits are configured on the board,
    so a channel's pulse is its target."""

    CHANNELS = 24
    #: Data bytes after each command byte (Set Multiple Targets: 2 + 2 per target, known after its first byte).
    LENGTHS = {maestro.SET_TARGET: 3, 0x87: 3, 0x89: 3, maestro.GET_POSITION: 1, 0x93: 0, maestro.GET_ERRORS: 0,
               maestro.GO_HOME: 0, maestro.SET_MULTIPLE_TARGETS: 2}

    def __init__(self, options: MaestroOptions, axes: Sequence[AxisBinding], link: str | None = None,
                 physics: RealTimePhysics | None = None) -> None:
        super().__init__(options, axes, link, physics)
        self.crc = options.crc
        self.targets_q = np.zeros(self.CHANNELS, dtype=int)  # quarter-us; 0: off
        self.errors = 0
        self.command = bytearray()

    def _error(self, bit: int) -> None:
        self.errors |= 1 << bit
        self.protocol_errors += 1

    def feed(self, data: bytes, now: float) -> bytes:
        reply = bytearray()
        for byte in data:
            if self.crc and self._has_data():  # all data bytes in: this is the CRC byte
                self.command.append(byte)
                reply += self._execute()
                self.command.clear()
                continue
            if byte & 0x80:
                if self.command:
                    self._error(4)  # a command byte inside a command: serial protocol error
                self.command.clear()
                if byte == maestro.POLOLU_START:
                    continue  # the baud-detection byte (the Pololu protocol is not simulated)
                if byte not in self.LENGTHS:
                    self._error(4)
                    continue
            elif not self.command:
                self._error(4)  # a data byte with no command
                continue
            self.command.append(byte)
            if not self.crc and self._has_data():
                reply += self._execute()
                self.command.clear()
        return bytes(reply)

    def _has_data(self) -> bool:
        """Whether the command under way has all its data bytes."""
        if not self.command:
            return False
        cmd = self.command[0]
        if cmd == maestro.SET_MULTIPLE_TARGETS:
            return len(self.command) >= 2 and len(self.command) == 3 + 2 * self.command[1]
        return len(self.command) == 1 + self.LENGTHS[cmd]

    def _execute(self) -> bytes:
        packet = bytes(self.command)
        if self.crc:
            packet, check = packet[:-1], packet[-1]
            if check != maestro.crc7(packet):
                self._error(3)
                return b""
        cmd, args = packet[0], packet[1:]
        if cmd == maestro.SET_TARGET:
            self._target(args[0], args[1] | args[2] << 7)
        elif cmd == maestro.SET_MULTIPLE_TARGETS:
            count, first = args[0], args[1]
            for k in range(count):
                self._target(first + k, args[2 + 2 * k] | args[3 + 2 * k] << 7)
        elif cmd == maestro.GET_POSITION:
            position = int(self.targets_q[args[0]]) if args[0] < self.CHANNELS else 0
            return struct.pack("<H", position)
        elif cmd == maestro.GET_ERRORS:
            errors, self.errors = self.errors, 0
            return struct.pack("<H", errors)
        elif cmd == maestro.GO_HOME:
            self.targets_q[:] = 0
        return b""

    def _target(self, channel: int, target: int) -> None:
        if channel < self.CHANNELS:
            self.targets_q[channel] = target

    def move_outputs(self, now: float) -> None:
        self.output_us = self.targets_q / 4.0


class DynamixelSimulator(ServoSimulator):
    """A chain of X-series servos, one per axis address: Ping, Read, Write, Sync Read, Sync Write, Reboot, with
    status packets; a hardware error (``fail``) sets the alert bit of every status and cuts the torque."""

    MODEL_NUMBER = 1030  # XM430-W210

    def __init__(self, options: DynamixelOptions, axes: Sequence[AxisBinding], link: str | None = None,
                 physics: RealTimePhysics | None = None) -> None:
        super().__init__(options, axes, link, physics)
        self.options_dxl = options
        self.ids = [int(a.address or 0) for a in axes]
        channels = [options.channel_for(a.name) for a in axes]
        home = [c.neutral_tick + c.direction * c.ticks_per_rad * a.settings.limits().home
                for c, a in zip(channels, axes, strict=True)]
        self.ticks_per_rad = np.array([c.ticks_per_rad for c in channels])
        self.motors = self.servo_model(
            list(range(len(axes))), len(axes),
            lambda: FirstOrderMotors(np.array(home), SERVO_TIME_CONSTANT_S, SERVO_SPEED_RAD_S * self.ticks_per_rad))
        self.goal = np.array(home)
        self.torque = np.zeros(len(self.ids), dtype=bool)
        self.hardware_error = np.zeros(len(self.ids), dtype=int)
        self.index = {dxl_id: i for i, dxl_id in enumerate(self.ids)}
        self.reader = dynamixel.Reader()

    def fail(self, dxl_id: int, bits: int = 1 << 5) -> None:
        """A hardware error on one servo (overload by default): it shuts down, as a real one does."""
        i = self.index[dxl_id]
        self.hardware_error[i] = bits
        self.torque[i] = False

    def step(self, now: float, dt_s: float) -> None:
        target = np.where(self.torque, self.goal, self.motors.position)
        self.motors.advance(target, max(dt_s, 1e-6))

    def feed(self, data: bytes, now: float) -> bytes:
        reply = bytearray()
        for item in self.reader.feed(data):
            if isinstance(item, dynamixel.Garbled):
                self.protocol_errors += 1  # a servo ignores a packet it cannot check
                continue
            reply += self._instruction(item)
        return bytes(reply)

    def _status(self, i: int, params: bytes = b"", error: int = 0) -> bytes:
        alert = dynamixel.ALERT if self.hardware_error[i] else 0
        return dynamixel.status(self.ids[i], error | alert, params)

    def _table(self, i: int, address: int, size: int) -> bytes | None:
        velocity_rad_s = self.motors.velocity[i] / self.ticks_per_rad[i]
        table = bytearray(256)
        table[dynamixel.ADDR_HARDWARE_ERROR] = int(self.hardware_error[i])
        table[dynamixel.ADDR_TORQUE_ENABLE] = int(self.torque[i])
        struct.pack_into("<i", table, dynamixel.ADDR_GOAL_POSITION, round(self.goal[i]))
        struct.pack_into("<i", table, dynamixel.ADDR_PRESENT_VELOCITY,
                         round(velocity_rad_s / self.options_dxl.velocity_unit_rad_s))
        struct.pack_into("<i", table, dynamixel.ADDR_PRESENT_POSITION, round(self.motors.position[i]))
        if address + size > len(table):
            return None
        return bytes(table[address:address + size])

    def _write(self, i: int, address: int, value: bytes) -> int:
        if address == dynamixel.ADDR_GOAL_POSITION and len(value) == 4:
            goal = struct.unpack("<i", value)[0]
            if not 0 <= goal <= 4095:
                return 6  # data limit error
            self.goal[i] = goal
        elif address == dynamixel.ADDR_TORQUE_ENABLE and len(value) == 1:
            if value[0] and self.hardware_error[i]:
                return 1  # result fail: a shut-down servo needs a reboot first
            self.torque[i] = bool(value[0])
        else:
            return 7  # access error: nothing else of the table is simulated
        return 0

    def _instruction(self, packet: dynamixel.Packet) -> bytes:
        inst, params = packet.instruction, packet.params
        if inst == dynamixel.SYNC_WRITE and packet.dxl_id == dynamixel.BROADCAST_ID:
            address, size = struct.unpack_from("<HH", params)
            for k in range(4, len(params) - size, size + 1):
                i = self.index.get(params[k])
                if i is not None:
                    self._write(i, address, params[k + 1:k + 1 + size])
            return b""
        if inst == dynamixel.SYNC_READ and packet.dxl_id == dynamixel.BROADCAST_ID:
            address, size = struct.unpack_from("<HH", params)
            out = bytearray()
            for dxl_id in params[4:]:
                i = self.index.get(dxl_id)
                if i is not None:
                    data = self._table(i, address, size)
                    out += self._status(i, data) if data is not None else self._status(i, error=7)
            return bytes(out)
        i = self.index.get(packet.dxl_id)
        if i is None:
            return b""  # nobody with that id on the bus
        if inst == dynamixel.PING:
            return self._status(i, struct.pack("<HB", self.MODEL_NUMBER, 38))
        if inst == dynamixel.READ:
            address, size = struct.unpack_from("<HH", params)
            data = self._table(i, address, size)
            return self._status(i, data) if data is not None else self._status(i, error=7)
        if inst == dynamixel.WRITE:
            return self._status(i, error=self._write(i, struct.unpack_from("<H", params)[0], params[2:]))
        if inst == dynamixel.REBOOT:
            self.hardware_error[i] = 0
            self.torque[i] = False
            return self._status(i)
        return self._status(i, error=2)  # instruction error

    def present_rad(self) -> np.ndarray:
        """Where each servo really is (for tests), through the options' own map."""
        channels = [self.options_dxl.channel_for(a.name) for a in self.axes]
        return np.array([(p - c.neutral_tick) / (c.direction * c.ticks_per_rad)
                         for p, c in zip(self.motors.position, channels, strict=True)])


def simulator_for(options: Ssc32Options | MaestroOptions | DynamixelOptions, axes: Sequence[AxisBinding],
                  link: str | None = None, physics: RealTimePhysics | None = None) -> ServoSimulator:
    if isinstance(options, Ssc32Options):
        return Ssc32Simulator(options, axes, link, physics)
    if isinstance(options, MaestroOptions):
        return MaestroSimulator(options, axes, link, physics)
    return DynamixelSimulator(options, axes, link, physics)
