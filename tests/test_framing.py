"""The wire, property-tested: framing survives any chunking and any bytes; every request gets one reply."""

from __future__ import annotations

import asyncio
import json
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.machine_util import two_axis_settings
from tether.daemon.server import Connection
from tether.daemon.service import Service
from tether.protocol.errors import ErrorCode, RpcError
from tether.protocol.framing import FrameTooLarge, decode, encode, read_frame
from tether.protocol.messages import METHODS

LIMIT = 64


@given(st.binary(max_size=300))
def test_any_bytes_decode_or_give_a_parse_error(data: bytes) -> None:
    try:
        decode(data)
    except RpcError as exc:
        assert exc.code == ErrorCode.PARSE_ERROR


@pytest.mark.parametrize("constant", [b"NaN", b"Infinity", b"-Infinity"])
def test_nan_and_infinity_are_not_json(constant: bytes) -> None:
    with pytest.raises(RpcError, match="is not JSON") as caught:
        decode(b'{"jsonrpc": "2.0", "id": 1, "method": "set", "params": {"path": "speed_factor", "value": ' +
               constant + b"}}")
    assert caught.value.code == ErrorCode.PARSE_ERROR


def test_deep_nesting_is_a_parse_error_not_a_crash() -> None:
    with pytest.raises(RpcError) as caught:
        decode(b"[" * 200_000 + b"]" * 200_000)
    assert caught.value.code == ErrorCode.PARSE_ERROR


frames = st.lists(st.binary(max_size=2 * LIMIT).map(lambda b: b.replace(b"\n", b"")), min_size=1, max_size=20)


@settings(max_examples=200, deadline=None)
@given(frames, st.lists(st.integers(1, 50), min_size=1, max_size=30))
def test_frames_survive_any_chunking_and_oversize_lines_are_reported(lines: list[bytes], cuts: list[int]) -> None:
    stream = b"".join(line + b"\n" for line in lines)

    async def read_all() -> list[bytes | str]:
        reader = asyncio.StreamReader(limit=LIMIT + 1)
        position, i = 0, 0
        while position < len(stream):  # feed in arbitrary pieces
            size = cuts[i % len(cuts)]
            reader.feed_data(stream[position:position + size])
            position, i = position + size, i + 1
        reader.feed_eof()
        out: list[bytes | str] = []
        while True:
            try:
                frame = await read_frame(reader, LIMIT)
            except FrameTooLarge:
                out.append("too large")
                continue
            if frame is None:
                return out
            out.append(frame)

    expected = [line.rstrip(b"\r") if len(line) <= LIMIT else "too large" for line in lines]
    # A trailing empty line is end of stream, as is a final frame of only "\r".
    got = asyncio.run(read_all())
    assert [e for e in expected if e != b""] == [g for g in got if g != b""]


class FakeWriter:
    """Stands in for a client's socket: collects what the server sends."""

    def __init__(self) -> None:
        self.sent: list[dict[str, Any]] = []
        self.transport = self

    def is_closing(self) -> bool:
        return False

    def get_write_buffer_size(self) -> int:
        return 0

    def write(self, data: bytes) -> None:
        self.sent += [json.loads(line) for line in data.splitlines()]


SERVICE = Service(two_axis_settings(), "<fuzz>")
scalars = st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False, allow_infinity=False) | st.text()
json_values = st.recursive(scalars,
                           lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(), inner, max_size=3),
                           max_leaves=8)
methods = st.sampled_from(sorted(set(METHODS) - {"subscribe"})) | st.text(max_size=12)
requests = st.fixed_dictionaries({"jsonrpc": st.just("2.0"), "id": st.integers(0, 10**6), "method": methods},
                                 optional={"params": st.dictionaries(st.text(max_size=10), json_values, max_size=4)
                                           | json_values})


@settings(max_examples=300, deadline=None)
@given(requests)
def test_every_request_gets_exactly_one_reply(request: dict[str, Any]) -> None:
    writer = FakeWriter()
    conn = Connection(writer)  # type: ignore[arg-type]
    asyncio.run(SERVICE.server._handle(conn, encode(request)))
    assert len(writer.sent) == 1
    reply = writer.sent[0]
    assert reply["id"] == request["id"]
    assert ("result" in reply) != ("error" in reply)
    if "error" in reply:
        assert reply["error"]["code"] in {int(c) for c in ErrorCode}
        assert reply["error"]["code"] != ErrorCode.INTERNAL_ERROR, reply
