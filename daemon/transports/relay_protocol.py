"""The host <-> Arduino relay wire protocol, and the ODrive ASCII lines the relay sends on to its boards.

Pure functions and a byte-at-a-time frame parser, no I/O: the transport, the relay simulator, the wire budget and
the tests all use this one module; ``firmware/arduino_relay/relay_core.cpp`` is its C++ twin, held to the same
test vectors (``firmware/arduino_relay/test/vectors.txt``). The README's "Arduino relay" section documents every
byte.

A frame is ``A5 | seq | type | len | payload[len] | crc16`` with the CRC-16/CCITT-FALSE (poly 0x1021, init
0xFFFF, not reflected) over ``seq..payload``, sent little-endian. Each side numbers its own frames with ``seq``
(mod 256), so the receiver counts lost frames from the gaps.
"""

from __future__ import annotations

import binascii
import math
import re
import struct
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from enum import IntEnum

SYNC = 0xA5
HEADER = 4  # sync, seq, type, len
CRC_BYTES = 2
OVERHEAD = HEADER + CRC_BYTES
BOARDS = 5
MOTORS_PER_BOARD = 2
SLOTS = BOARDS * MOTORS_PER_BOARD
#: Largest payload: a mask and position + velocity for all ten slots.
MAX_PAYLOAD = 2 + SLOTS * 8
#: An ODrive ASCII line is at most 256 characters.
MAX_LINE_CHARS = 256
#: Digits after the decimal point in the ASCII ``p`` command: 1e-4 turn, 1e-3 turn/s; in ``c``: 1e-4 N m.
POS_DECIMALS = 4
VEL_DECIMALS = 3
TORQUE_DECIMALS = 4

_MASK = struct.Struct("<H")
_PAIR = struct.Struct("<ff")
_VALUE = struct.Struct("<f")


class FrameType(IntEnum):
    SETPOINT = 0x01   # host -> relay: mask, then (f32 turns, f32 turns/s) per slot in the mask
    POLL = 0x02       # host -> relay: mask; the relay polls `f` on those motors and answers FEEDBACK
    ARM = 0x03        # host -> relay: mask; clear errors, request closed loop; ACK
    IDLE = 0x04       # host -> relay: mask; request idle; ACK
    CONFIG = 0x05     # host -> relay: u16 host-silence watchdog in ms; ACK
    HEARTBEAT = 0x06  # host -> relay: empty. relay -> host: u8 flags, u16 bad-CRC count, u16 seq-gap count
    TORQUE = 0x07     # host -> relay: mask, then f32 N m per slot; torque mode at that torque (`c`); ACK
    HOLD = 0x08       # host -> relay: mask, then f32 turns per slot; position control holding there; ACK
    FEEDBACK = 0x81   # relay -> host: mask, then (f32 turns, f32 turns/s) per slot in the mask
    ACK = 0x82        # relay -> host: u8 seq and u8 type of the frame acknowledged
    ERROR = 0x83      # relay -> host: u8 code, u8 board, u8 motor


class ErrorCode(IntEnum):
    BAD_FRAME = 1      # a frame from the host with an unknown type or a wrong length
    BOARD_TIMEOUT = 2  # a board did not answer `f <motor>` in time
    BOARD_REPLY = 3    # a board answered something that is not `<pos> <vel>` (e.g. "invalid motor")
    WATCHDOG = 4       # the host went silent: every motor was set idle
    NOT_WIRED = 5      # a frame names a slot whose board has no port on this relay


ERROR_TEXT = {
    ErrorCode.BAD_FRAME: "the relay received a malformed frame",
    ErrorCode.BOARD_TIMEOUT: "did not answer the feedback poll",
    ErrorCode.BOARD_REPLY: "answered the feedback poll with an error or garbage",
    ErrorCode.WATCHDOG: "the relay's host-silence watchdog fired and idled every motor",
    ErrorCode.NOT_WIRED: "has no port on the relay",
}

#: Relay heartbeat flags.
ARMED = 0x01
WATCHDOG_TRIPPED = 0x02

NO_BOARD = 0xFF


class ProtocolError(ValueError):
    """A payload that does not fit its frame type."""


@dataclass(frozen=True)
class Frame:
    seq: int
    type: int
    payload: bytes


def crc16(data: bytes, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE: ``binascii.crc_hqx`` is this CRC (poly 0x1021, not reflected) from a given start, in C."""
    return binascii.crc_hqx(data, crc)


def encode_frame(seq: int, ftype: int, payload: bytes = b"") -> bytes:
    if len(payload) > MAX_PAYLOAD:
        raise ProtocolError(f"payload of {len(payload)} bytes is longer than {MAX_PAYLOAD}")
    body = bytes((seq & 0xFF, ftype, len(payload))) + payload
    return bytes((SYNC,)) + body + crc16(body).to_bytes(2, "little")


class FrameParser:
    """Byte stream -> frames. A bad CRC or an impossible length drops the sync byte and rescans from the next
    byte, so one corrupt frame costs at most itself. Counts what it threw away."""

    def __init__(self) -> None:
        self.buffer = bytearray()
        self.crc_errors = 0
        self.skipped_bytes = 0

    def feed(self, data: bytes) -> Iterator[Frame]:
        self.buffer += data
        buf = self.buffer
        while True:
            start = buf.find(SYNC)
            if start < 0:
                self.skipped_bytes += len(buf)
                buf.clear()
                return
            if start:
                self.skipped_bytes += start
                del buf[:start]
            if len(buf) < HEADER:
                return
            length = buf[3]
            if length > MAX_PAYLOAD:
                self.skipped_bytes += 1
                del buf[:1]
                continue
            end = HEADER + length + CRC_BYTES
            if len(buf) < end:
                return
            body = bytes(buf[1:HEADER + length])
            if crc16(body) != int.from_bytes(buf[end - 2:end], "little"):
                self.crc_errors += 1
                self.skipped_bytes += 1
                del buf[:1]
                continue
            del buf[:end]
            yield Frame(body[0], body[1], body[3:])


class SeqTracker:
    """Counts frames lost between two received sequence numbers (mod 256)."""

    def __init__(self) -> None:
        self.last: int | None = None
        self.gaps = 0

    def see(self, seq: int) -> int:
        lost = 0 if self.last is None else (seq - self.last - 1) & 0xFF
        self.last = seq
        self.gaps += lost
        return lost


# ----- payloads -------------------------------------------------------------------------------------------------


def slot_mask(slots: Sequence[int]) -> int:
    mask = 0
    for slot in slots:
        if not 0 <= slot < SLOTS:
            raise ProtocolError(f"slot {slot} is outside 0..{SLOTS - 1}")
        mask |= 1 << slot
    return mask


def mask_slots(mask: int) -> list[int]:
    return [slot for slot in range(SLOTS) if mask >> slot & 1]


def encode_mask(mask: int) -> bytes:
    return _MASK.pack(mask)


def decode_mask(payload: bytes) -> int:
    if len(payload) != 2:
        raise ProtocolError(f"expected a 2-byte slot mask, got {len(payload)} bytes")
    mask: int = _MASK.unpack(payload)[0]
    if mask >> SLOTS:
        raise ProtocolError(f"slot mask 0x{mask:04x} names slots beyond {SLOTS - 1}")
    return mask


def encode_pairs(mask: int, pairs: Sequence[tuple[float, float]]) -> bytes:
    """SETPOINT and FEEDBACK payloads: the mask, then one (position, velocity) f32 pair per slot in it."""
    return _MASK.pack(mask) + b"".join(_PAIR.pack(p, v) for p, v in pairs)


def _slots_of(payload: bytes, per_slot: int) -> list[int]:
    """The slots a mask-led payload names, checked against its length (``per_slot`` bytes each)."""
    if len(payload) < 2:
        raise ProtocolError("a payload of slot values starts with a 2-byte slot mask")
    slots = mask_slots(decode_mask(payload[:2]))
    if len(payload) != 2 + per_slot * len(slots):
        raise ProtocolError(f"mask names {len(slots)} slots but {len(payload) - 2} bytes follow (need "
                            f"{per_slot * len(slots)})")
    return slots


def decode_pairs(payload: bytes) -> tuple[list[int], list[tuple[float, float]]]:
    slots = _slots_of(payload, _PAIR.size)
    return slots, [_PAIR.unpack_from(payload, 2 + _PAIR.size * i) for i in range(len(slots))]


def encode_values(mask: int, values: Sequence[float]) -> bytes:
    """TORQUE and HOLD payloads: the mask, then one f32 per slot in it (N m, turns)."""
    return _MASK.pack(mask) + b"".join(_VALUE.pack(v) for v in values)


def decode_values(payload: bytes) -> tuple[list[int], list[float]]:
    slots = _slots_of(payload, _VALUE.size)
    return slots, [float(_VALUE.unpack_from(payload, 2 + _VALUE.size * i)[0]) for i in range(len(slots))]


@dataclass(frozen=True)
class RelayHeartbeat:
    flags: int
    crc_errors: int
    seq_gaps: int

    def encode(self) -> bytes:
        return struct.pack("<BHH", self.flags, self.crc_errors & 0xFFFF, self.seq_gaps & 0xFFFF)

    @classmethod
    def decode(cls, payload: bytes) -> RelayHeartbeat:
        if len(payload) != 5:
            raise ProtocolError(f"a relay heartbeat is 5 bytes, got {len(payload)}")
        return cls(*struct.unpack("<BHH", payload))


@dataclass(frozen=True)
class RelayError:
    code: int
    board: int
    motor: int

    def encode(self) -> bytes:
        return bytes((self.code, self.board, self.motor))

    @classmethod
    def decode(cls, payload: bytes) -> RelayError:
        if len(payload) != 3:
            raise ProtocolError(f"a relay error is 3 bytes, got {len(payload)}")
        return cls(*payload)

    def describe(self, axis_names: dict[int, str] | None = None) -> str:
        """A sentence naming the board and motor (and the axis, when the caller knows it)."""
        try:
            text = ERROR_TEXT[ErrorCode(self.code)]
        except ValueError:
            text = f"unknown error code {self.code}"
        if self.board == NO_BOARD:
            return f"relay: {text}"
        slot = self.board * MOTORS_PER_BOARD + self.motor
        axis = f" (axis {axis_names[slot]})" if axis_names and slot in axis_names else ""
        return f"relay: board {self.board} motor {self.motor}{axis} {text}"


def encode_ack(seq: int, ftype: int) -> bytes:
    return bytes((seq & 0xFF, ftype))


def encode_watchdog(ms: int) -> bytes:
    if not 1 <= ms <= 0xFFFF:
        raise ProtocolError(f"watchdog of {ms} ms is outside 1..65535")
    return struct.pack("<H", ms)


# ----- ODrive ASCII (relay -> board) ----------------------------------------------------------------------------


def _float32(value: float) -> float:
    return float(struct.unpack("<f", struct.pack("<f", value))[0])


def format_fixed(value: float, decimals: int) -> str:
    """``value`` (taken as the f32 it travelled as) with ``decimals`` digits, rounded half away from zero, the
    way the firmware prints it: scaled in f32 arithmetic, then rounded to an integer. AVR has no ``%f``."""
    try:
        product = _float32(value) * 10.0**decimals  # exact in a double; rounded to f32 it is the f32 product
    except OverflowError:
        product = math.inf
    if not math.isfinite(product) or abs(product) >= 2**31 or abs(scaled := _float32(product)) >= 2**31:
        raise ProtocolError(f"{value!r} cannot be sent with {decimals} decimals")
    units = math.floor(abs(scaled) + 0.5)
    sign = "-" if scaled < 0 and units else ""
    whole, frac = divmod(units, 10**decimals)
    return f"{sign}{whole}.{frac:0{decimals}d}"


def setpoint_line(motor: int, pos_turns: float, vel_turns_s: float) -> bytes:
    return f"p {motor} {format_fixed(pos_turns, POS_DECIMALS)} {format_fixed(vel_turns_s, VEL_DECIMALS)}\n".encode()


def poll_line(motor: int) -> bytes:
    return f"f {motor}\n".encode()


def state_line(motor: int, state: int) -> bytes:
    return f"w axis{motor}.requested_state {state}\n".encode()


def torque_line(motor: int, torque_nm: float) -> bytes:
    """Torque mode at ``torque_nm``: ODrive's ``c`` sets the control mode and the torque in one command."""
    return f"c {motor} {format_fixed(torque_nm, TORQUE_DECIMALS)}\n".encode()


def control_mode_line(motor: int, mode: int) -> bytes:
    """``controller.config.control_mode``'s setter: position control (3) takes the position estimate as its input
    (so switching to it moves nothing), torque control (1) keeps ``input_torque``."""
    return f"w axis{motor}.controller.config.control_mode {mode}\n".encode()


def zero_torque_line(motor: int) -> bytes:
    """No torque feed-forward: the ``p`` lines leave ``input_torque`` as the last ``c`` set it."""
    return f"w axis{motor}.controller.input_torque 0\n".encode()


def hold_line(motor: int, pos_turns: float) -> bytes:
    """Position control at ``pos_turns``, with no velocity or torque feed-forward."""
    return f"p {motor} {format_fixed(pos_turns, POS_DECIMALS)} 0 0\n".encode()


CLEAR_ERRORS_LINE = b"sc\n"
AXIS_IDLE = 1
AXIS_CLOSED_LOOP = 8
CONTROL_TORQUE = 1
CONTROL_POSITION = 3


_NUMBER = re.compile(rb"[+-]?(\d+(\.\d*)?|\.\d+)([eE][+-]?\d+)?")


def parse_feedback_line(line: bytes) -> tuple[float, float]:
    """A board's answer to ``f <motor>``: exactly ``<pos> <vel>`` (turns, turns/s) as plain decimals, whitespace
    around it ignored; returns the f32 values the relay forwards."""
    parts = line.strip().split(b" ")
    if len(parts) != 2 or not all(_NUMBER.fullmatch(part) for part in parts):
        raise ProtocolError(f"not a feedback reply: {line!r}")
    try:
        pos, vel = _float32(float(parts[0])), _float32(float(parts[1]))
    except OverflowError:
        raise ProtocolError(f"feedback reply out of range: {line!r}") from None
    return pos, vel


def max_setpoint_line(motor: int, max_abs_turns: float, max_abs_turns_s: float) -> int:
    """Bytes of the longest ``p`` line for positions and velocities within these bounds (for the wire budget)."""
    return len(setpoint_line(motor, -max_abs_turns, -max_abs_turns_s))
