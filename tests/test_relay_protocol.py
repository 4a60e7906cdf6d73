"""The relay's wire format: CRC against the standard check value and a bitwise oracle, frames through any
chunking and corruption, the ASCII lines against exact decimal arithmetic, and the shared vector file."""

from __future__ import annotations

import runpy
import struct
from decimal import ROUND_HALF_UP, Decimal
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from tether.daemon.transports import relay_protocol as rp

FIRMWARE = Path(__file__).resolve().parents[1] / "firmware" / "arduino_relay"
VECTORS = FIRMWARE / "test" / "vectors.txt"


def bitwise_crc(data: bytes) -> int:
    """CRC-16/CCITT-FALSE written out from its definition: the oracle for the module's table-driven CRC."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else crc << 1
            crc &= 0xFFFF
    return crc


def test_crc_check_value() -> None:
    assert rp.crc16(b"123456789") == 0x29B1  # the catalogue's check value for CRC-16/CCITT-FALSE


@given(st.binary(max_size=300))
def test_crc_matches_the_definition(data: bytes) -> None:
    assert rp.crc16(data) == bitwise_crc(data)


frames = st.builds(lambda seq, ftype, payload: (seq, ftype, payload), st.integers(0, 255), st.integers(0, 255),
                   st.binary(max_size=rp.MAX_PAYLOAD))


@given(st.lists(frames, max_size=8), st.data())
def test_frames_survive_any_chunking(items: list[tuple[int, int, bytes]], data: st.DataObject) -> None:
    wire = b"".join(rp.encode_frame(*item) for item in items)
    cuts = sorted(data.draw(st.lists(st.integers(0, len(wire)), max_size=10)))
    parser = rp.FrameParser()
    got = []
    for start, end in zip([0, *cuts], [*cuts, len(wire)], strict=True):
        got += list(parser.feed(wire[start:end]))
    assert [(f.seq, f.type, f.payload) for f in got] == items
    assert parser.crc_errors == 0


@given(frames, frames, st.integers(0, 200), st.integers(1, 255), st.binary(max_size=20))
def test_a_corrupt_frame_is_dropped_and_the_next_one_decodes(
        first: tuple[int, int, bytes], second: tuple[int, int, bytes], where: int, flip: int, noise: bytes) -> None:
    bad = bytearray(rp.encode_frame(*first))
    bad[1 + where % (len(bad) - 1)] ^= flip  # any change after the sync byte
    # A corrupt length byte may hold the next frames back until a longest frame's worth of bytes has arrived
    # (then its CRC fails and the parser rescans them): in a stream that is the next tick or two.
    more = b"".join(rp.encode_frame(0, rp.FrameType.HEARTBEAT) for _ in range(rp.HEADER + rp.MAX_PAYLOAD))
    parser = rp.FrameParser()
    got = [(f.seq, f.type, f.payload) for f in parser.feed(noise + bytes(bad) + rp.encode_frame(*second) + more)]
    assert second in got
    assert first not in got or first == second


@given(st.binary(max_size=500))
def test_any_bytes_parse_or_are_skipped(data: bytes) -> None:
    parser = rp.FrameParser()
    for frame in parser.feed(data):
        assert rp.encode_frame(frame.seq, frame.type, frame.payload) in data


def test_oversize_payload_is_refused() -> None:
    with pytest.raises(rp.ProtocolError, match="longer than 82"):
        rp.encode_frame(0, rp.FrameType.SETPOINT, bytes(83))


def test_sequence_gaps_count_lost_frames_across_the_wrap() -> None:
    seen = rp.SeqTracker()
    assert [seen.see(s) for s in (250, 251, 255, 2)] == [0, 0, 3, 2]
    assert seen.gaps == 5


def test_setpoint_payload_for_nine_axes_and_overhead() -> None:
    pairs = [(float(i), -float(i)) for i in range(9)]
    payload = rp.encode_pairs(rp.slot_mask(range(9)), pairs)
    frame = rp.encode_frame(0, rp.FrameType.SETPOINT, payload)
    bare = struct.pack("<18f", *[x for pair in pairs for x in pair])  # the minimal payload: the numbers alone
    assert len(frame) == 80 and len(bare) == 72
    assert len(frame) / len(bare) - 1 <= 0.15  # the bound on framing overhead
    assert rp.decode_pairs(payload) == (list(range(9)), pairs)


@pytest.mark.parametrize(("payload", "message"), [
    (b"\x03", "2-byte slot mask"), (b"\x03\x00" + bytes(8), "mask names 2 slots but 8 bytes follow"),
    (b"\x00\x04", "beyond 9")])
def test_bad_pair_payloads_name_the_problem(payload: bytes, message: str) -> None:
    with pytest.raises(rp.ProtocolError, match=message):
        rp.decode_pairs(payload)


@given(st.integers(0, 0x3FF), st.data())
def test_torque_and_hold_payloads_round_trip(mask: int, data: st.DataObject) -> None:
    values = data.draw(st.lists(st.floats(width=32, allow_nan=False), min_size=len(rp.mask_slots(mask)),
                                max_size=len(rp.mask_slots(mask))))
    payload = rp.encode_values(mask, values)
    frame = rp.encode_frame(7, rp.FrameType.TORQUE, payload)
    (back,) = rp.FrameParser().feed(frame)
    assert (back.type, len(payload)) == (rp.FrameType.TORQUE, 2 + 4 * len(values))
    assert rp.decode_values(back.payload) == (rp.mask_slots(mask), values)


@pytest.mark.parametrize(("payload", "message"), [
    (b"", "2-byte slot mask"), (b"\x03\x00" + bytes(4), "mask names 2 slots but 4 bytes follow \\(need 8\\)"),
    (b"\x01\x00" + bytes(8), "mask names 1 slots but 8 bytes follow"), (b"\x00\x08" + bytes(4), "beyond 9")])
def test_bad_torque_and_hold_payloads_name_the_problem(payload: bytes, message: str) -> None:
    with pytest.raises(rp.ProtocolError, match=message):
        rp.decode_values(payload)


def test_the_torque_frame_for_nine_winches() -> None:
    # printer9: 10 N on each 40 mm drum, toward reeling in.
    frame = rp.encode_frame(0x2B, rp.FrameType.TORQUE, rp.encode_values(0x1FF, [-0.2] * 9))
    assert frame[:6].hex(" ") == "a5 2b 07 26 ff 01" and len(frame) == 6 + 2 + 36
    assert rp.torque_line(1, -0.2) == b"c 1 -0.2000\n"
    assert rp.hold_line(0, -96.0) == b"p 0 -96.0000 0 0\n"
    assert rp.control_mode_line(1, rp.CONTROL_POSITION) == b"w axis1.controller.config.control_mode 3\n"
    assert rp.zero_torque_line(0) == b"w axis0.controller.input_torque 0\n"


def test_relay_errors_name_board_motor_and_axis() -> None:
    error = rp.RelayError.decode(rp.RelayError(rp.ErrorCode.BOARD_TIMEOUT, 3, 1).encode())
    assert error.describe({7: "cable8"}) == "relay: board 3 motor 1 (axis cable8) did not answer the feedback poll"
    assert "watchdog" in rp.RelayError(rp.ErrorCode.WATCHDOG, rp.NO_BOARD, 0).describe()


f32s = st.floats(-1e5, 1e5, width=32)


def exact_fixed(value: float, decimals: int) -> str:
    """The oracle: the f32 product, exactly as a decimal, rounded half away from zero."""
    product = Decimal(float(np.float32(value) * np.float32(10.0**decimals)))
    units = int(abs(product).quantize(Decimal(1), rounding=ROUND_HALF_UP))
    whole, frac = divmod(units, 10**decimals)
    return f"{'-' if product < 0 and units else ''}{whole}.{frac:0{decimals}d}"


@given(st.integers(0, 1), f32s, st.floats(-1000, 1000, width=32))
def test_setpoint_lines_round_exactly(motor: int, pos: float, vel: float) -> None:
    line = rp.setpoint_line(motor, pos, vel)
    assert line == f"p {motor} {exact_fixed(pos, 4)} {exact_fixed(vel, 3)}\n".encode()
    assert len(line) <= rp.MAX_LINE_CHARS
    _, m, p, _ = line.split()
    assert int(m) == motor and abs(float(p) - pos) <= 0.5e-4 + abs(pos) * 2e-7


@given(f32s, f32s)
def test_feedback_replies_parse_as_odrive_prints_them(pos: float, vel: float) -> None:
    got = rp.parse_feedback_line(f"{pos:f} {vel:f}\r\n".encode())
    assert got == pytest.approx((pos, vel), abs=1e-6, rel=1e-6)


@pytest.mark.parametrize("line", [b"invalid motor\r\n", b"1.0\r\n", b"1 2 3\r\n", b"nan 0\r\n", b"1e39 0\r\n",
                                  b"0x1p3 0\r\n", b"1_0 2\r\n", b""])
def test_bad_replies_are_refused(line: bytes) -> None:
    with pytest.raises(rp.ProtocolError):
        rp.parse_feedback_line(line)


@pytest.mark.parametrize(("pos", "vel"), [(3e5, 0.0), (0.0, 3e6), (3e38, 0.0), (1e300, 0.0), (float("nan"), 0.0),
                                         (0.0, float("-inf"))])
def test_unprintable_setpoint_is_refused(pos: float, vel: float) -> None:
    with pytest.raises(rp.ProtocolError, match="cannot be sent"):
        rp.setpoint_line(0, pos, vel)


@given(st.integers(0, 1), f32s)
def test_torque_and_hold_lines_round_exactly(motor: int, value: float) -> None:
    assert rp.torque_line(motor, value) == f"c {motor} {exact_fixed(value, 4)}\n".encode()
    assert rp.hold_line(motor, value) == f"p {motor} {exact_fixed(value, 4)} 0 0\n".encode()


@pytest.mark.parametrize("value", [3e5, -3e5, float("nan"), float("inf")])
def test_unprintable_torques_and_holds_are_refused(value: float) -> None:
    with pytest.raises(rp.ProtocolError, match="cannot be sent"):
        rp.torque_line(0, value)
    with pytest.raises(rp.ProtocolError, match="cannot be sent"):
        rp.hold_line(0, value)


def test_the_vector_file_is_what_the_python_side_writes() -> None:
    """The C++ core's tests read this same file (make test): equal files mean the two sides agree."""
    script = runpy.run_path(str(FIRMWARE / "test" / "make_vectors.py"))
    written = [line for line in VECTORS.read_text().splitlines() if not line.startswith("#")]
    assert written == list(script["vectors"]())
    kinds = {line.split()[0] for line in written}
    assert kinds == {"crc", "frame", "pline", "tline", "hline", "fline", "fbad", "stream", "reset", "route"}
