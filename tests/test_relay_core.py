"""The relay's logic: its Python twin with simulated ODrive boards, and a differential test that runs random
scripts of host frames, board replies and clock ticks through both the C++ core (built here with g++) and the
Python one, which must write exactly the same bytes to the host and to every board."""

from __future__ import annotations

import shutil
import struct
import subprocess
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tether.daemon.sim.odrive_ascii import ODriveAsciiBoard
from tether.daemon.sim.relay import RelayCore
from tether.daemon.transports import relay_protocol as rp

FIRMWARE = Path(__file__).resolve().parents[1] / "firmware" / "arduino_relay"


def relay_with_boards() -> tuple[RelayCore, list[ODriveAsciiBoard]]:
    return RelayCore(2), [ODriveAsciiBoard([0.0, 1.0], [10.0, 10.0], 0.0) for _ in range(2)]


def exchange(core: RelayCore, boards: list[ODriveAsciiBoard], frame: bytes, now_ms: int) -> list[rp.Frame]:
    for index, data in core.from_host(frame, now_ms).items():
        core.from_board(index, boards[index].receive(data, now_ms / 1000.0))
    return list(rp.FrameParser().feed(core.drain_host()))


def test_relay_forwards_setpoints_as_odrive_ascii_and_answers_feedback() -> None:
    core, boards = relay_with_boards()
    exchange(core, boards, rp.encode_frame(0, rp.FrameType.ARM, rp.encode_mask(0b1111)), 0)
    assert boards[1].closed_loop == [True, True]
    payload = rp.encode_pairs(0b1111, [(0.5, 0.0), (1.5, 0.0), (-2.0, 0.0), (3.25, 0.0)])
    exchange(core, boards, rp.encode_frame(1, rp.FrameType.SETPOINT, payload), 0)
    out = exchange(core, boards, rp.encode_frame(2, rp.FrameType.SETPOINT, payload), 1000)  # a second later
    feedback = [f for f in out if f.type == rp.FrameType.FEEDBACK]
    assert len(feedback) == 1
    slots, pairs = rp.decode_pairs(feedback[0].payload)
    assert slots == [1, 3]  # round robin: motor 0 of each board was polled on the first tick, motor 1 now
    assert [p for p, _ in pairs] == pytest.approx([1.5, 3.25], abs=1e-6)


def test_relay_watchdog_idles_the_boards() -> None:
    core, boards = relay_with_boards()
    exchange(core, boards, rp.encode_frame(0, rp.FrameType.ARM, rp.encode_mask(0b1111)), 0)
    for index, data in core.poll(250).items():
        boards[index].receive(data, 0.25)
    assert not any(m for b in boards for m in b.closed_loop)
    errors = [rp.RelayError.decode(f.payload) for f in rp.FrameParser().feed(core.drain_host())
              if f.type == rp.FrameType.ERROR]
    assert [e.code for e in errors] == [rp.ErrorCode.WATCHDOG]


def test_torque_mode_through_the_relay_and_back_to_position_control() -> None:
    """TORQUE puts the boards' motors in torque control at the torque; setpoints meanwhile still bring feedback but
    do not switch them back; HOLD returns them to position control where it says, with no torque feed-forward."""
    core, boards = relay_with_boards()
    exchange(core, boards, rp.encode_frame(0, rp.FrameType.ARM, rp.encode_mask(0b1111)), 0)
    out = exchange(core, boards, rp.encode_frame(1, rp.FrameType.TORQUE, rp.encode_values(0b1111, [-0.2] * 4)), 0)
    assert [f.type for f in out] == [rp.FrameType.ACK]
    assert [b.control_mode for b in boards] == [[rp.CONTROL_TORQUE] * 2] * 2
    assert boards[1].torque_nm.tolist() == [-0.2, -0.2]
    payload = rp.encode_pairs(0b1111, [(5.0, 0.0)] * 4)
    replies = [f for t in (10, 20)
               for f in exchange(core, boards, rp.encode_frame(t, rp.FrameType.SETPOINT, payload), t)]
    assert [rp.decode_pairs(f.payload)[0] for f in replies if f.type == rp.FrameType.FEEDBACK] == [[0, 2], [1, 3]]
    assert all(b.pulling().all() for b in boards)  # no `p` line reached them
    exchange(core, boards, rp.encode_frame(2, rp.FrameType.HOLD, rp.encode_values(0b0011, [0.25, 1.25])), 30)
    assert boards[0].control_mode == [rp.CONTROL_POSITION] * 2 and boards[0].target.tolist() == [0.25, 1.25]
    assert boards[0].torque_nm.tolist() == [0.0, 0.0] and boards[1].pulling().all()


def test_the_watchdog_idles_motors_in_torque_mode_and_arm_does_not_pull_again() -> None:
    core, boards = relay_with_boards()
    exchange(core, boards, rp.encode_frame(0, rp.FrameType.ARM, rp.encode_mask(0b1111)), 0)
    exchange(core, boards, rp.encode_frame(1, rp.FrameType.TORQUE, rp.encode_values(0b1111, [-0.2] * 4)), 0)
    for index, data in core.poll(250).items():
        boards[index].receive(data, 0.25)
    assert not any(b.pulling().any() or any(b.closed_loop) for b in boards)
    exchange(core, boards, rp.encode_frame(2, rp.FrameType.ARM, rp.encode_mask(0b1111)), 300)
    assert all(all(b.closed_loop) and not b.pulling().any() for b in boards)
    assert [b.torque_nm.tolist() for b in boards] == [[0.0, 0.0]] * 2


def test_board_error_replies_are_reported() -> None:
    core, boards = relay_with_boards()
    assert boards[0].receive(b"p 7 1.0 0\nf 0 1\nbogus\n", 0.0) == (
        b"invalid motor\r\ninvalid command format\r\nunknown command\r\n")
    core.from_host(rp.encode_frame(0, rp.FrameType.POLL, rp.encode_mask(0b1)), 0)
    core.from_board(0, b"invalid motor\r\n")
    (frame,) = rp.FrameParser().feed(core.drain_host())
    assert rp.RelayError.decode(frame.payload) == rp.RelayError(rp.ErrorCode.BOARD_REPLY, 0, 0)


# ----- the C++ core against the Python core ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def replay(tmp_path_factory: pytest.TempPathFactory) -> Path:
    compiler = shutil.which("g++")
    if compiler is None:
        pytest.fail("g++ is needed to build the relay core (make test builds it too)", pytrace=False)
    binary = tmp_path_factory.mktemp("relay") / "replay"
    subprocess.run([compiler, "-std=c++17", "-O1", "-Wall", "-Wextra", "-Werror", f"-I{FIRMWARE}", "-o",
                    str(binary), str(FIRMWARE / "relay_core.cpp"), str(FIRMWARE / "test" / "replay.cpp")],
                   check=True)
    return binary


masks = st.integers(0, 0x3FF) | st.integers(0, 0xFFFF)
values = st.floats(allow_nan=True, allow_infinity=True, width=32) | st.floats(-300.0, 300.0, width=32)


@st.composite
def host_frames(draw: st.DrawFn) -> bytes:
    ftype = draw(st.sampled_from([rp.FrameType.SETPOINT] * 4 + [*rp.FrameType, 0x00, 0x42]))
    if ftype == rp.FrameType.SETPOINT:
        mask = draw(st.integers(0, 0x3FF))
        pairs = [(draw(values), draw(values)) for _ in rp.mask_slots(mask)]
        payload = rp.encode_mask(mask) + b"".join(struct.pack("<ff", p, v) for p, v in pairs)
    elif ftype in (rp.FrameType.TORQUE, rp.FrameType.HOLD):
        mask = draw(st.integers(0, 0x3FF))
        payload = rp.encode_mask(mask) + b"".join(struct.pack("<f", draw(values)) for _ in rp.mask_slots(mask))
    elif ftype in (rp.FrameType.POLL, rp.FrameType.ARM, rp.FrameType.IDLE):
        payload = struct.pack("<H", draw(masks))
    elif ftype == rp.FrameType.CONFIG:
        payload = struct.pack("<H", draw(st.integers(0, 0xFFFF)))
    elif ftype == rp.FrameType.HEARTBEAT:
        payload = b""
    else:
        payload = draw(st.binary(max_size=12))
    if draw(st.integers(0, 7)) == 0:
        payload = draw(st.binary(max_size=20))  # the right type with the wrong payload
    frame = bytearray(rp.encode_frame(draw(st.integers(0, 255)), int(ftype), payload))
    if draw(st.integers(0, 11)) == 0:
        frame[draw(st.integers(0, len(frame) - 1))] ^= draw(st.integers(1, 255))  # garbled on the wire
    noise = draw(st.binary(max_size=3)) if draw(st.integers(0, 3)) == 0 else b""
    return noise + bytes(frame)


board_replies = st.one_of(
    st.builds(lambda p, v: f"{p:f} {v:f}\r\n".encode(), st.floats(-1e5, 1e5), st.floats(-1e3, 1e3)),
    st.sampled_from([b"invalid motor\r\n", b"unknown command\r\n", b"\r\n", b"1.5\r\n", b"1 2 3\n"]),
    st.binary(max_size=30))


@st.composite
def scripts(draw: st.DrawFn) -> list[tuple[str, int, bytes]]:
    steps: list[tuple[str, int, bytes]] = []
    now = draw(st.integers(0, 1000))
    for _ in range(draw(st.integers(1, 25))):
        kind = draw(st.sampled_from("hhbbbpp"))
        if kind == "b":
            steps.append(("b", draw(st.integers(0, rp.BOARDS - 1)), draw(board_replies)))
            continue
        now += draw(st.sampled_from([0, 1, 4, 9, 10, 11, 99, 100, 150, 501]))
        steps.append((kind, now, b"".join(draw(st.lists(host_frames(), max_size=2))) if kind == "h" else b""))
    return steps


def python_replay(steps: list[tuple[str, int, bytes]]) -> list[str]:
    core = RelayCore(rp.BOARDS)
    out = []
    for kind, arg, data in steps:
        if kind == "h":
            boards = core.from_host(data, arg)
        elif kind == "b":
            core.from_board(arg, data)
            boards = core.drain_boards()
        else:
            boards = core.poll(arg)
        host = core.drain_host()
        out.append(" ".join([host.hex() or "-", *(boards.get(b, b"").hex() or "-" for b in range(rp.BOARDS))]))
    return out


@settings(max_examples=300, deadline=None)
@given(scripts())
def test_the_cpp_core_and_its_python_twin_write_the_same_bytes(replay: Path, steps: list[tuple[str, int, bytes]]
                                                                ) -> None:
    script = "".join(f"{kind} {arg} {data.hex() or '-'}\n" for kind, arg, data in steps)
    cpp = subprocess.run([str(replay)], input=script, capture_output=True, text=True, check=True).stdout
    assert cpp.splitlines() == python_replay(steps)
