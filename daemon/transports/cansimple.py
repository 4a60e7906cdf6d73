"""ODrive CAN Simple (firmware 0.5.x): ids, payloads, error names and the bus arithmetic. Pure, no I/O: the
transport (odrive_can.py) and the node simulator (sim/odrive_can.py) both speak through here.

Bus id = ``node_id << 5 | cmd_id``; little-endian payloads. Every frame is as long as the vendor's DBC says (8 bytes
for all that carry data, Set_Axis_State included: its u32 state and 4 unused bytes). The DBC leaves out Estop
(0x002) and Clear_Errors (0x018): on firmware 0.5.x both are empty data frames, DLC 0 (devices.md), which is what
the transport sends.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence
from enum import IntEnum, IntFlag
from typing import NamedTuple

MAX_NODE = 63
CMD_MASK = 0x1F


class Cmd(IntEnum):
    HEARTBEAT = 0x001
    ESTOP = 0x002
    GET_MOTOR_ERROR = 0x003
    GET_ENCODER_ERROR = 0x004
    SET_AXIS_STATE = 0x007
    GET_ENCODER_ESTIMATES = 0x009
    SET_CONTROLLER_MODE = 0x00B
    SET_INPUT_POS = 0x00C
    SET_INPUT_VEL = 0x00D
    SET_INPUT_TORQUE = 0x00E
    SET_LIMITS = 0x00F
    REBOOT = 0x016
    GET_BUS_VOLTAGE_CURRENT = 0x017
    CLEAR_ERRORS = 0x018


class AxisState(IntEnum):
    UNDEFINED = 0
    IDLE = 1
    STARTUP_SEQUENCE = 2
    FULL_CALIBRATION_SEQUENCE = 3
    MOTOR_CALIBRATION = 4
    ENCODER_INDEX_SEARCH = 6
    ENCODER_OFFSET_CALIBRATION = 7
    CLOSED_LOOP_CONTROL = 8
    LOCKIN_SPIN = 9
    ENCODER_DIR_FIND = 10
    HOMING = 11


class ControlMode(IntEnum):
    VOLTAGE = 0
    TORQUE = 1
    VELOCITY = 2
    POSITION = 3


class InputMode(IntEnum):
    INACTIVE = 0
    PASSTHROUGH = 1
    VEL_RAMP = 2
    POS_FILTER = 3
    TRAP_TRAJ = 5


class AxisError(IntFlag):
    """axis.error of firmware 0.5.x (the u32 in the heartbeat)."""

    INVALID_STATE = 0x00000001
    MOTOR_FAILED = 0x00000040
    SENSORLESS_ESTIMATOR_FAILED = 0x00000080
    ENCODER_FAILED = 0x00000100
    CONTROLLER_FAILED = 0x00000200
    WATCHDOG_TIMER_EXPIRED = 0x00000800
    MIN_ENDSTOP_PRESSED = 0x00001000
    MAX_ENDSTOP_PRESSED = 0x00002000
    ESTOP_REQUESTED = 0x00004000
    HOMING_WITHOUT_ENDSTOP = 0x00020000
    OVER_TEMP = 0x00040000
    UNKNOWN_POSITION = 0x00080000


def error_names(bits: int) -> str:
    """``0x00000140 MOTOR_FAILED|ENCODER_FAILED``; bits this firmware does not define are named as a number."""
    known = [flag.name for flag in AxisError if bits & flag.value and flag.name]
    unknown = bits & ~sum(flag.value for flag in AxisError)
    if unknown:
        known.append(f"unknown 0x{unknown:X}")
    return f"0x{bits:08X} {'|'.join(known) or 'none'}"


def state_name(state: int) -> str:
    try:
        return AxisState(state).name
    except ValueError:
        return f"state {state}"


def can_id(node: int, cmd: int) -> int:
    return (node << 5) | cmd


def split_id(arbitration_id: int) -> tuple[int, int]:
    """(node, cmd) of a bus id."""
    return arbitration_id >> 5, arbitration_id & CMD_MASK


# ----- payloads ------------------------------------------------------------------------------------------------

_HEARTBEAT = struct.Struct("<IBBBB")
_TWO_F32 = struct.Struct("<ff")
_TWO_I32 = struct.Struct("<ii")
_TORQUE = struct.Struct("<f4x")
_I32 = struct.Struct("<i")
_AXIS_STATE = struct.Struct("<i4x")
#: Set_Input_Pos: f32 turns, i16 vel_ff in mturns/s, i16 torque_ff in mNm.
INPUT_POS = struct.Struct("<fhh")
I16_MAX = 32767
#: The int16 feed-forwards count in thousandths (devices.md).
FF_SCALE = 1000.0


class Heartbeat(NamedTuple):
    axis_error: int
    axis_state: int
    motor_error: bool
    encoder_error: bool
    controller_error: bool
    trajectory_done: bool

    @property
    def faulty(self) -> bool:
        return bool(self.axis_error or self.motor_error or self.encoder_error or self.controller_error)

    def describe(self) -> str:
        flags = [name for name, on in (("motor", self.motor_error), ("encoder", self.encoder_error),
                                       ("controller", self.controller_error)) if on]
        text = f"axis error {error_names(self.axis_error)}"
        if flags:
            text += f", {' and '.join(flags)} error flag{'s' if len(flags) > 1 else ''} set"
        return f"{text} (state {state_name(self.axis_state)})"


def encode_heartbeat(hb: Heartbeat) -> bytes:
    return _HEARTBEAT.pack(hb.axis_error, hb.axis_state, hb.motor_error, hb.encoder_error,
                           int(hb.controller_error) | (int(hb.trajectory_done) << 7))


def decode_heartbeat(data: bytes) -> Heartbeat:
    error, state, motor, encoder, last = _HEARTBEAT.unpack(data)
    return Heartbeat(error, state, bool(motor), bool(encoder), bool(last & 0x01), bool(last & 0x80))


def encode_estimates(pos_turns: float, vel_turns_s: float) -> bytes:
    return _TWO_F32.pack(pos_turns, vel_turns_s)


def decode_estimates(data: bytes) -> tuple[float, float]:
    pos, vel = _TWO_F32.unpack(data)
    return pos, vel


def encode_axis_state(state: int) -> bytes:
    return _AXIS_STATE.pack(state)


def decode_i32(data: bytes) -> int:
    value: int = _I32.unpack_from(data)[0]
    return value


def encode_controller_mode(control: int, input_mode: int) -> bytes:
    return _TWO_I32.pack(control, input_mode)


def decode_controller_mode(data: bytes) -> tuple[int, int]:
    control, input_mode = _TWO_I32.unpack(data)
    return control, input_mode


def encode_input_torque(torque_nm: float) -> bytes:
    """Set_Input_Torque: the f32 torque in Nm and 4 unused bytes (the DBC's 8)."""
    return _TORQUE.pack(torque_nm)


def decode_input_torque(data: bytes) -> float:
    torque: float = _TORQUE.unpack(data)[0]
    return torque


def feed_forward(value: float) -> int:
    """Turns/s (or Nm) to the int16 in thousandths: rounded half to even, and clamped where int16 would wrap
    (NaN, which no limits layer lets through, is 0 rather than an exception in the tick)."""
    count = value * FF_SCALE
    if -I16_MAX < count < I16_MAX:
        return round(count)
    return 0 if math.isnan(count) else int(math.copysign(I16_MAX, count))


def pack_input_pos(payloads: Sequence[tuple[bytearray, int]], pos_turns: Sequence[float],
                   vel_turns_s: Sequence[float]) -> None:
    """Set_Input_Pos payloads (no torque feed-forward) written in place, axis i's into ``payloads[i]``, a
    (buffer, offset) pair."""
    pack = INPUT_POS.pack_into
    for (buffer, offset), pos, vel in zip(payloads, pos_turns, vel_turns_s, strict=True):
        pack(buffer, offset, pos, feed_forward(vel), 0)


def decode_input_pos(data: bytes) -> tuple[float, float, float]:
    """(turns, vel_ff turns/s, torque_ff Nm) of one Set_Input_Pos payload."""
    pos, vel_ff, torque_ff = INPUT_POS.unpack(data)
    return pos, vel_ff / FF_SCALE, torque_ff / FF_SCALE


# ----- the wire budget -----------------------------------------------------------------------------------------


def frame_bits(data_bytes: int) -> int:
    """Worst-case length of a CAN 2.0A frame on the wire (bit stuffing included): 135 bits with 8 data bytes,
    55 for an empty frame or an RTR request. 47 fixed bits, the data, and one stuff bit per 4 of the 34 + 8n
    stuffable ones."""
    return 47 + 8 * data_bytes + (34 + 8 * data_bytes - 1) // 4


SETPOINT_FRAME_BITS = frame_bits(8)


def cyclic_frames_per_s(heartbeat_period_s: float, encoder_period_s: float) -> float:
    """Frames one node sends by itself every second (heartbeat and encoder estimates; a period of 0 is off)."""
    return sum(1.0 / period for period in (heartbeat_period_s, encoder_period_s) if period > 0)


def max_rate_hz(bitrate: int, axes: int, feedback_frames_per_s: float) -> float:
    """The highest loop rate at which one Set_Input_Pos per axis per tick fits beside the nodes' own traffic."""
    free = bitrate - feedback_frames_per_s * frame_bits(8)
    return max(0.0, free / (axes * SETPOINT_FRAME_BITS))


def budget_detail(bitrate: int, axes: int, feedback_frames_per_s: float) -> str:
    used = feedback_frames_per_s * frame_bits(8)
    rate = max_rate_hz(bitrate, axes, feedback_frames_per_s)
    return (f"{bitrate / 1000:g} kbit/s; feedback {feedback_frames_per_s:g} frames/s x {frame_bits(8)} bits = "
            f"{used / 1000:.1f} kbit/s; {axes} Set_Input_Pos a tick x {SETPOINT_FRAME_BITS} bits: "
            f"{math.floor(rate)} Hz at most")
