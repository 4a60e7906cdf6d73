"""Writes the test vectors that the Python protocol module and the C++ relay core must both satisfy.

    .venv/bin/python firmware/arduino_relay/test/make_vectors.py > firmware/arduino_relay/test/vectors.txt

One vector a line, fields separated by spaces, byte strings in hex ("-" for none), floats as the hex of their
f32 bits (so both sides read exactly the same number). A test checks that the checked-in file is what this
script writes now, so the file and the Python side cannot drift apart; the C++ tests read the same file.

    crc    DATA CRC                                   CRC-16/CCITT-FALSE of DATA
    frame  SEQ TYPE PAYLOAD FRAME                     encode_frame(SEQ, TYPE, PAYLOAD) == FRAME
    pline  MOTOR POS VEL LINE                         the ASCII `p` line for a setpoint
    tline  MOTOR TORQUE LINE                          the ASCII `c` line for a torque ("-": refused)
    hline  MOTOR POS LINE                             the ASCII `p` line that holds a position ("-": refused)
    fline  LINE POS VEL                               a board's `f` reply and the f32 values it parses to
    fbad   LINE                                       a reply that must be refused
    stream BYTES CRC_ERRORS FRAMES                    bytes fed to a parser: CRC errors, frames (seq:type:payload,..)
    reset                                             a fresh relay core for the route lines that follow
    route  HOST_FRAME BOARD0 BOARD1 BOARD2 BOARD3 BOARD4   bytes the relay core writes to each board's UART
"""

from __future__ import annotations

import struct
import sys
from collections.abc import Callable, Iterator

from tether.daemon.sim.relay import RelayCore
from tether.daemon.transports import relay_protocol as rp


def f32hex(value: float) -> str:
    return struct.pack("<f", value).hex()


def h(data: bytes) -> str:
    return data.hex() if data else "-"


POSITIONS = [0.0, 1.0, -1.0, 96.0, -96.0, 12.34565, -0.00004, 0.00005, -0.00005, 0.00015, 123.45675, -2047.99995,
             99999.9999, 1e-9, -1e-9, 3.14159265, 1234.5]
VELOCITIES = [0.0, 8.0, -8.0, 0.0005, -0.0005, 0.0015, 12.3456, -32.768, 1000.0, -0.0004]
#: N m: printer9's 10 N on a 20 mm drum, the roundings, and what no line can carry.
TORQUES = [0.0, -0.2, 0.2, -0.19999, -0.00005, 0.00005, -1.23455, 12.5, -3e5, float("nan"), float("inf")]


def refusable(line: Callable[[int, float], bytes], motor: int, value: float) -> str:
    try:
        return line(motor, value).hex()
    except rp.ProtocolError:
        return "-"


def vectors() -> Iterator[str]:
    for data in [b"123456789", b"", b"\x00", b"\xff\xff", bytes(range(64))]:
        yield f"crc {h(data)} {rp.crc16(data):04x}"
    frames = [
        (0, rp.FrameType.HEARTBEAT, b""),
        (255, rp.FrameType.CONFIG, rp.encode_watchdog(200)),
        (7, rp.FrameType.ARM, rp.encode_mask(rp.slot_mask(range(9)))),
        (8, rp.FrameType.IDLE, rp.encode_mask(0x3FF)),
        (9, rp.FrameType.POLL, rp.encode_mask(0b1)),
        (10, rp.FrameType.SETPOINT, rp.encode_pairs(0b101, [(1.5, -0.25), (-96.0, 8.0)])),
        (11, rp.FrameType.SETPOINT, rp.encode_pairs(0x1FF, [(10.0 * i + 0.1234, -i / 3.0) for i in range(9)])),
        (12, rp.FrameType.FEEDBACK, rp.encode_pairs(0x3FF, [(i * 1.25, -i * 0.5) for i in range(10)])),
        (13, rp.FrameType.ACK, rp.encode_ack(7, rp.FrameType.ARM)),
        (14, rp.FrameType.ERROR, rp.RelayError(rp.ErrorCode.BOARD_TIMEOUT, 3, 1).encode()),
        (15, rp.FrameType.HEARTBEAT, rp.RelayHeartbeat(rp.ARMED, 3, 513).encode()),
        (16, rp.FrameType.TORQUE, rp.encode_values(0x1FF, [-0.2] * 9)),
        (17, rp.FrameType.HOLD, rp.encode_values(0b101, [1.5, -96.0])),
    ]
    for seq, ftype, payload in frames:
        yield f"frame {seq} {int(ftype)} {h(payload)} {rp.encode_frame(seq, ftype, payload).hex()}"
    for i, pos in enumerate(POSITIONS):
        vel = VELOCITIES[i % len(VELOCITIES)]
        p, v = struct.unpack("<ff", struct.pack("<ff", pos, vel))
        yield f"pline {i % 2} {f32hex(p)} {f32hex(v)} {rp.setpoint_line(i % 2, p, v).hex()}"
    for i, torque in enumerate(TORQUES):
        t = struct.unpack("<f", struct.pack("<f", torque))[0]
        yield f"tline {i % 2} {f32hex(t)} {refusable(rp.torque_line, i % 2, t)}"
    for i, pos in enumerate([*POSITIONS, 3e5, float("nan")]):
        p = struct.unpack("<f", struct.pack("<f", pos))[0]
        yield f"hline {i % 2} {f32hex(p)} {refusable(rp.hold_line, i % 2, p)}"
    for line in [b"1.234375 0.000000\r\n", b"-96.000000 8.000000\r\n", b"0.5 -0.25\r\n", b"12 3\n",
                 b"-0.000001 123456.789\r\n"]:
        pos, vel = rp.parse_feedback_line(line)
        yield f"fline {line.hex()} {f32hex(pos)} {f32hex(vel)}"
    for line in [b"invalid motor\r\n", b"unknown command\r\n", b"1.0\r\n", b"1.0 2.0 3.0\r\n", b"\r\n",
                 b"nan 0\r\n", b"1.0 x\r\n"]:
        yield f"fbad {line.hex()}"
    good = [rp.encode_frame(1, rp.FrameType.HEARTBEAT), rp.encode_frame(2, rp.FrameType.POLL, b"\x03\x00"),
            rp.encode_frame(3, rp.FrameType.CONFIG, b"\xc8\x00")]
    corrupt = bytearray(good[1])
    corrupt[5] ^= 0x40
    long_len = bytes((rp.SYNC, 4, 1, rp.MAX_PAYLOAD + 1))
    streams = [good[0] + good[1], b"\x00\x11" + good[0] + b"\xa5" + good[2], bytes(corrupt) + good[2],
               long_len + good[0], good[0][:3] + good[1], b"\xa5\xa5\xa5" + good[1]]
    for data in streams:
        parser = rp.FrameParser()
        got = list(parser.feed(data))
        listed = ",".join(f"{f.seq}:{f.type}:{h(f.payload)}" for f in got) or "-"
        yield f"stream {data.hex()} {parser.crc_errors} {listed}"
    yield "reset"
    core = RelayCore(boards=rp.BOARDS)
    routed = [
        rp.encode_frame(0, rp.FrameType.CONFIG, rp.encode_watchdog(200)),
        rp.encode_frame(1, rp.FrameType.SETPOINT, rp.encode_pairs(0x1FF, [(i + 0.5, -i / 4.0) for i in range(9)])),
        rp.encode_frame(2, rp.FrameType.SETPOINT, rp.encode_pairs(0x1FF, [(i - 0.5, i / 8.0) for i in range(9)])),
        rp.encode_frame(3, rp.FrameType.SETPOINT, rp.encode_pairs(0b1100, [(2.0, 0.0), (-3.0, 1.0)])),
        rp.encode_frame(4, rp.FrameType.ARM, rp.encode_mask(0b1011)),
        rp.encode_frame(5, rp.FrameType.IDLE, rp.encode_mask(0x3FF)),
        rp.encode_frame(6, rp.FrameType.POLL, rp.encode_mask(0b110)),
    ]
    # Torque mode, on a fresh relay (no poll pending): ARM puts each motor in position control without torque
    # feed-forward before closed loop. Slots 0-2 pull: a setpoint writes them no `p` line but still polls them;
    # HOLD gives 0 and 1 back, 2 still pulls; a torque no `c` line can carry refuses its whole frame (slot 3 is
    # not put in torque mode either); ARM and IDLE end torque mode too.
    torque = [
        rp.encode_frame(0, rp.FrameType.ARM, rp.encode_mask(0b1111)),
        rp.encode_frame(1, rp.FrameType.TORQUE, rp.encode_values(0b111, [-0.2, -0.25, -0.19999])),
        rp.encode_frame(2, rp.FrameType.SETPOINT, rp.encode_pairs(0x1FF, [(i + 0.25, 0.0) for i in range(9)])),
        rp.encode_frame(3, rp.FrameType.HOLD, rp.encode_values(0b011, [0.25, 1.25])),
        rp.encode_frame(4, rp.FrameType.SETPOINT, rp.encode_pairs(0b1111, [(i + 0.5, 0.0) for i in range(4)])),
        rp.encode_frame(5, rp.FrameType.TORQUE, rp.encode_values(0b1100, [-0.2, float("nan")])),
        rp.encode_frame(6, rp.FrameType.SETPOINT, rp.encode_pairs(0b1100, [(2.0, 0.0), (3.0, 0.0)])),
        rp.encode_frame(7, rp.FrameType.ARM, rp.encode_mask(0b0100)),
        rp.encode_frame(8, rp.FrameType.SETPOINT, rp.encode_pairs(0b0100, [(2.75, 0.0)])),
        rp.encode_frame(9, rp.FrameType.TORQUE, rp.encode_values(0b1000, [-0.2])),
        rp.encode_frame(10, rp.FrameType.IDLE, rp.encode_mask(0b1000)),
        rp.encode_frame(11, rp.FrameType.SETPOINT, rp.encode_pairs(0b1000, [(3.5, 0.0)])),
    ]
    for frames in (routed, torque):
        if frames is torque:
            yield "reset"
            core = RelayCore(boards=rp.BOARDS)
        for frame in frames:
            lines = core.from_host(frame, now_ms=0)
            yield "route " + frame.hex() + " " + " ".join(h(lines.get(b, b"")) for b in range(rp.BOARDS))


if __name__ == "__main__":
    sys.stdout.write("# generated by make_vectors.py: do not edit by hand\n")
    for line in vectors():
        sys.stdout.write(line + "\n")
