"""A simulated ODrive v3.6 board on its UART, speaking the ASCII protocol (firmware 0.5.x): two axes, each idle
or in closed loop, whose motors follow ``p`` setpoints through the velocity-limited first-order model of
``daemon/sim/motor.py``. Bytes in, reply bytes out; time is passed in. No I/O.

Control modes as the firmware has them: ``p`` sets position control, ``c`` torque control and the torque, and
``w axisN.controller.config.control_mode`` either (its setter puts the position estimate in the input position, so
switching to position control moves nothing; so does entering closed loop in position control). A motor in torque
control holds where it is here: the relay simulator's true machine (``cable_truth.TorqueWinches``) pulls it."""

from __future__ import annotations

import re

import numpy as np

from tether.daemon.sim.motor import FirstOrderMotors
from tether.daemon.transports import relay_protocol as rp

MOTORS = rp.MOTORS_PER_BOARD
_LINE_END = re.compile(rb"[\n\r!]")
#: The motor commands and how many arguments each takes (the motor and its values).
_ARGUMENTS = {b"p": range(2, 5), b"c": range(2, 3), b"f": range(1, 2)}


class ODriveAsciiBoard:
    def __init__(self, position_turns: list[float], max_speed_turns_s: list[float], time_constant_s: float) -> None:
        self.motors = FirstOrderMotors(np.array(position_turns, dtype=float), time_constant_s,
                                       np.array(max_speed_turns_s, dtype=float))
        self.target = self.motors.position.copy()
        self.closed_loop = [False] * MOTORS
        self.control_mode = [rp.CONTROL_POSITION] * MOTORS  # the firmware's default
        self.torque_nm = np.zeros(MOTORS)  # input_torque: the torque in torque control, a feed-forward otherwise
        self.line = bytearray()
        self.last_s: float | None = None
        self.lines_seen = 0
        self.idle_requests = 0  # `w axisN.requested_state 1` received

    def pulling(self) -> np.ndarray:
        """The motors in closed loop and torque control."""
        pulling: np.ndarray = np.array(self.closed_loop) & (np.array(self.control_mode) == rp.CONTROL_TORQUE)
        return pulling

    def advance(self, now_s: float) -> None:
        """Run the motors up to ``now_s``: an axis in closed loop and position control follows its setpoint; an
        idle one, or one in torque control, stays put."""
        if self.last_s is not None and now_s > self.last_s:
            held = self.motors.position.copy()
            self.motors.advance(self.target, now_s - self.last_s)
            still = ~np.array(self.closed_loop) | self.pulling()
            self.motors.position[still] = held[still]
            self.motors.velocity[still] = 0.0
        self.last_s = now_s

    def receive(self, data: bytes, now_s: float) -> bytes:
        """Feed bytes from the relay; returns the board's replies."""
        self.advance(now_s)
        out = bytearray()
        *lines, rest = _LINE_END.split(bytes(self.line) + data)  # ODrive ends a line at any of \n \r !
        for line in lines:
            if line:
                out += self._command(line[:rp.MAX_LINE_CHARS].split(b";", 1)[0].strip())
                self.lines_seen += 1
        self.line = bytearray(rest[:rp.MAX_LINE_CHARS])
        return bytes(out)

    def idle_all(self) -> None:
        """What the board's own watchdog does when its commands stop (and what a power cycle leaves)."""
        self.closed_loop = [False] * MOTORS
        self.motors.stop()

    def _motor(self, token: bytes) -> int | None:
        return int(token) if token.isdigit() and int(token) < MOTORS else None

    def _set_control_mode(self, motor: int, mode: int) -> None:
        self.control_mode[motor] = mode
        if mode >= rp.CONTROL_POSITION:  # controller.config.control_mode's setter: hold where the encoder is
            self.target[motor] = self.motors.position[motor]

    def _command(self, line: bytes) -> bytes:
        words = line.split()
        if not words:
            return b""
        head, args = words[0], words[1:]
        try:
            if head in _ARGUMENTS:
                if len(args) not in _ARGUMENTS[head]:
                    return b"invalid command format\r\n"
                motor = self._motor(args[0])
                if motor is None:
                    return b"invalid motor\r\n"
                return self._motor_command(head, motor, [float(a) for a in args[1:]])
            if head == b"w" and len(args) == 2 and args[0].startswith(b"axis"):
                motor = self._motor(args[0][4:].split(b".", 1)[0])
                if motor is None:
                    return b"invalid property\r\n"
                self._write(motor, args[0].split(b".", 1)[1] if b"." in args[0] else b"", args[1])
                return b""
            if head in (b"sc", b"u"):
                return b""
        except ValueError:
            return b"invalid command format\r\n"
        return b"unknown command\r\n" if head != b"w" else b"invalid command format\r\n"

    def _motor_command(self, head: bytes, motor: int, values: list[float]) -> bytes:
        if head == b"f":
            pos, vel = self.motors.position[motor], self.motors.velocity[motor]
            return f"{pos:f} {vel:f}\r\n".encode()
        if head == b"c":
            self.control_mode[motor], self.torque_nm[motor] = rp.CONTROL_TORQUE, values[0]
            return b""
        self.control_mode[motor], self.target[motor] = rp.CONTROL_POSITION, values[0]
        if len(values) == 3:
            self.torque_nm[motor] = values[2]
        return b""

    def _write(self, motor: int, prop: bytes, value: bytes) -> None:
        if prop == b"requested_state":
            self.closed_loop[motor] = int(value) == rp.AXIS_CLOSED_LOOP
            if not self.closed_loop[motor]:
                self.motors.velocity[motor] = 0.0
                self.idle_requests += 1
            elif self.control_mode[motor] >= rp.CONTROL_POSITION:  # entering closed loop holds where the axis is
                self.target[motor] = self.motors.position[motor]
        elif prop == b"controller.config.control_mode":
            self._set_control_mode(motor, int(value))
        elif prop == b"controller.input_torque":
            self.torque_nm[motor] = float(value)
