"""The wire, property-tested: framing survives any chunking and any bytes; every request gets one reply, a batch
one array of them, a notification none; frames are UTF-8; no number that is not finite gets past a method's
params."""

from __future__ import annotations

import asyncio
import json
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from tests.machine_util import two_axis_settings
from tether.daemon.access import Peer
from tether.daemon.server import Connection
from tether.daemon.service import Service
from tether.protocol.errors import ErrorCode, RpcError
from tether.protocol.framing import FrameTooLarge, decode, encode, read_frame
from tether.protocol.messages import MAX_SPEED_FACTOR, METHODS, MIN_SPEED_FACTOR, SetParams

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
READ_ONLY = Peer(pid=1, uid=4242, gid=4242, groups=frozenset({4242}))  # server.others = "read" by default


def exchange(frame: bytes, peer: Peer | None = None) -> list[Any]:
    """What the daemon sends back for one frame (the service in-process, no socket)."""
    writer = FakeWriter()
    conn = Connection(writer) if peer is None else Connection(writer, peer=peer)  # type: ignore[arg-type]
    asyncio.run(SERVICE.server.answer(conn, frame))
    return writer.sent

scalars = st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False, allow_infinity=False) | st.text()
json_values = st.recursive(scalars,
                           lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(), inner, max_size=3),
                           max_leaves=8)
methods = st.sampled_from(sorted(set(METHODS) - {"subscribe"})) | st.text(max_size=12)
#: JSON-RPC 2.0 ids: a string, a number (negative and fractional ones too) or null.
ids = st.text(max_size=8) | st.integers(-(10**30), 10**30) | st.floats(allow_nan=False, allow_infinity=False) \
    | st.none()
requests = st.fixed_dictionaries({"jsonrpc": st.just("2.0"), "id": ids, "method": methods},
                                 optional={"params": st.dictionaries(st.text(max_size=10), json_values, max_size=4)
                                           | json_values})


@settings(max_examples=300, deadline=None)
@given(requests)
def test_every_request_gets_exactly_one_reply(request: dict[str, Any]) -> None:
    sent = exchange(encode(request))
    assert len(sent) == 1
    reply = sent[0]
    assert reply["id"] == request["id"]
    assert ("result" in reply) != ("error" in reply)
    if "error" in reply:
        assert reply["error"]["code"] in {int(c) for c in ErrorCode}
        assert reply["error"]["code"] != ErrorCode.INTERNAL_ERROR, reply


# ----- JSON-RPC 2.0 as written: ids, notifications, batches ----------------------------------------------------


@pytest.mark.parametrize("request_id", [-1, -7.5, 0.25, 1e300, 10**40, "", "x" * 300, None])
def test_fractional_negative_and_null_ids_come_back_as_sent(request_id: Any) -> None:
    [reply] = exchange(encode({"jsonrpc": "2.0", "id": request_id, "method": "ping"}))
    assert reply["id"] == request_id and "monotonic_s" in reply["result"], reply


@pytest.mark.parametrize("request_id", [b"true", b"[1]", b'{"a": 1}', b"1e400"])
def test_an_id_that_is_no_string_number_or_null_is_an_invalid_request(request_id: bytes) -> None:
    [reply] = exchange(b'{"jsonrpc": "2.0", "method": "ping", "id": ' + request_id + b"}")
    assert reply["id"] is None and reply["error"]["code"] == ErrorCode.INVALID_REQUEST, reply
    assert reply["error"]["data"] == {"field": "id"}


@pytest.mark.parametrize(("notification", "peer"), [
    ({"jsonrpc": "2.0", "method": "ping"}, None),
    ({"jsonrpc": "2.0", "method": "no.such.method"}, None),  # fails: still no reply
    ({"jsonrpc": "2.0", "method": "subscribe", "params": {"topics": 5}}, None),
    ({"jsonrpc": "2.0", "method": "status", "params": [1]}, None),
    ({"jsonrpc": "2.0", "method": "set", "params": {"path": "logging.level", "value": "LOUD"}}, None),
    ({"jsonrpc": "2.0", "method": "start"}, READ_ONLY),  # forbidden
], ids=lambda v: json.dumps(v)[:60] if isinstance(v, dict) else "")
def test_a_notification_gets_no_reply_even_when_it_fails(notification: dict[str, Any], peer: Peer | None) -> None:
    assert exchange(encode(notification), peer) == []
    as_request = exchange(encode({**notification, "id": 1}), peer)  # the same call with an id is answered
    assert len(as_request) == 1 and as_request[0]["id"] == 1


def test_an_overflowing_notification_gets_no_reply() -> None:
    assert exchange(b'{"jsonrpc": "2.0", "method": "set", "params": {"path": "speed_factor", "value": 1e400}}') == []


def test_a_malformed_object_without_id_is_no_notification_and_gets_an_error() -> None:
    for frame in (b'{"method": "ping"}', b'{"jsonrpc": "2.0", "method": 1}', b'{"jsonrpc": "2.0"}',
                  b'{"jsonrpc": "2.0", "method": "ping", "params": "bar"}'):
        [reply] = exchange(frame)
        assert reply["id"] is None and reply["error"]["code"] == ErrorCode.INVALID_REQUEST, (frame, reply)


def test_an_empty_batch_gets_one_invalid_request_error_not_an_array() -> None:
    [reply] = exchange(b"[]")
    assert isinstance(reply, dict) and reply["id"] is None, reply
    assert reply["error"]["code"] == ErrorCode.INVALID_REQUEST and "empty batch" in reply["error"]["message"]


def test_a_batch_of_things_that_are_not_requests_gets_an_error_for_each() -> None:
    [replies] = exchange(b"[1, 2, 3]")
    assert [(r["id"], r["error"]["code"]) for r in replies] == [(None, ErrorCode.INVALID_REQUEST)] * 3


batch_calls = st.lists(st.tuples(st.booleans(), st.sampled_from(["ping", "settings.get", "schema", "nope"])
                                 | st.text(max_size=6), st.booleans()), min_size=1, max_size=12)


@settings(max_examples=100, deadline=None)
@given(batch_calls, ids)
def test_a_batch_gets_one_array_with_a_reply_per_request_and_none_per_notification(
        calls: list[tuple[bool, str, bool]], first_id: Any) -> None:
    """(is a notification, method, with bad params) per call; the ids are unique, starting from a drawn one."""
    batch, expected = [], {}
    for i, (notification, method, bad) in enumerate(calls):
        call: dict[str, Any] = {"jsonrpc": "2.0", "method": method, **({"params": {"bogus": 1}} if bad else {})}
        if not notification:
            call["id"] = request_id = first_id if i == 0 else f"id-{i}"
            expected[json.dumps(request_id)] = method
        batch.append(call)
    sent = exchange(encode(batch))
    if not expected:
        assert sent == [], "a batch of notifications only gets no reply at all"
        return
    [replies] = sent
    assert isinstance(replies, list)
    assert sorted(json.dumps(r["id"]) for r in replies) == sorted(expected)
    for reply in replies:
        method = expected[json.dumps(reply["id"])]
        assert ("result" in reply) != ("error" in reply)
        if "result" in reply:
            assert method in ("ping", "settings.get", "schema")
        else:
            assert reply["error"]["code"] in (ErrorCode.METHOD_NOT_FOUND, ErrorCode.INVALID_PARAMS), reply


def test_a_batch_element_that_fails_does_not_spoil_the_others() -> None:
    [replies] = exchange(encode([{"jsonrpc": "2.0", "id": 1, "method": "ping"},
                                 {"jsonrpc": "2.0", "id": 2, "method": "set", "params": {"path": "x"}},
                                 "junk", {"jsonrpc": "2.0", "method": "ping"}]))
    by_id = {r["id"]: r for r in replies}
    assert len(replies) == 3 and "result" in by_id[1] and by_id[2]["error"]["code"] == ErrorCode.INVALID_PARAMS
    assert by_id[None]["error"]["code"] == ErrorCode.INVALID_REQUEST


# ----- UTF-8 only ------------------------------------------------------------------------------------------------

PING = '{"jsonrpc": "2.0", "id": 1, "method": "ping"}'


@pytest.mark.parametrize(("frame", "says"), [
    (PING.encode("utf-16"), "UTF-16 byte-order mark"),
    (PING.encode("utf-16-le"), "NUL"),
    (PING.encode("utf-16-be"), "NUL"),
    (PING.encode("utf-32"), "UTF-32 byte-order mark"),
    (PING.encode("utf-32-be"), "NUL"),
    (PING.encode("utf-8-sig"), "UTF-8 byte-order mark"),
    (b'{"jsonrpc": "2.0", "id": 1, "method": "ping", "params": {"n": "caf\xe9"}}', "not UTF-8"),  # Latin-1
    (b'{"jsonrpc": "2.0", "id": 1, "method": "ping", "params": {"n": "\xed\xa0\x80"}}', "not UTF-8"),  # surrogate
])
def test_frames_that_are_not_utf8_get_a_parse_error_that_says_so(frame: bytes, says: str) -> None:
    [reply] = exchange(frame)
    assert reply["id"] is None and reply["error"]["code"] == ErrorCode.PARSE_ERROR, reply
    assert says in reply["error"]["message"] and "must be UTF-8" in reply["error"]["message"], reply


@given(st.text())
def test_any_text_in_utf8_arrives_as_sent(text: str) -> None:
    frame = json.dumps({"jsonrpc": "2.0", "id": 1, "method": "settings.get", "params": {"x": text}},
                       ensure_ascii=False).encode("utf-8", "surrogatepass")
    try:
        decoded = decode(frame)
    except RpcError as exc:  # a NUL or a lone surrogate in the text itself, which UTF-8 cannot carry
        assert "\x00" in text or any(0xD800 <= ord(c) <= 0xDFFF for c in text), exc
        return
    assert decoded["params"]["x"] == text


# ----- numbers: finite, in range, refused by field ---------------------------------------------------------------


def numeric_fields() -> list[tuple[str, str]]:
    """(method, field) for every top-level number a method's params take, and set's value."""
    return [(method, name) for method, route in sorted(SERVICE.routes.items())
            for name, info in route.spec.params.model_fields.items() if info.annotation in (int, float)
            or (method, name) == ("set", "value")]


def test_there_are_numeric_fields_to_try() -> None:
    assert {("subscribe", "rate_hz"), ("unsubscribe", "subscription"), ("set", "value")} <= set(numeric_fields())


@pytest.mark.parametrize(("method", "field"), numeric_fields())
@pytest.mark.parametrize("number", [b"1e400", b"-1e400", b"1e4000"])
def test_a_number_beyond_the_float_range_is_invalid_params_naming_the_field(method: str, field: str,
                                                                          number: bytes) -> None:
    params = b'{"' + field.encode() + b'": ' + number + (b', "path": "speed_factor"}' if method == "set" else b"}")
    [reply] = exchange(b'{"jsonrpc": "2.0", "id": 5, "method": "' + method.encode() + b'", "params": ' + params
                       + b"}")
    assert reply["id"] == 5 and reply["error"]["code"] == ErrorCode.INVALID_PARAMS, reply
    assert reply["error"]["data"]["field"] == field and field in reply["error"]["message"], reply


def test_a_settings_value_that_overflows_is_refused_where_it_is() -> None:
    [reply] = exchange(b'{"jsonrpc": "2.0", "id": 1, "method": "set", "params": {"path": "loop.rate_hz", '
                       b'"value": [1, {"deep": -1e999}]}}')
    assert reply["error"]["code"] == ErrorCode.INVALID_PARAMS and reply["error"]["data"]["field"] == "value.1.deep"


@pytest.mark.parametrize("value", [5e-324, 0.0, -1.0, MIN_SPEED_FACTOR * 0.99, MAX_SPEED_FACTOR * 1.01, 1e308,
                                   True, "2", None, [2], float("inf"), float("nan")])
def test_a_speed_factor_outside_its_range_is_invalid_params_on_value(value: Any) -> None:
    with pytest.raises(ValidationError) as caught:
        SetParams.model_validate({"path": "speed_factor", "value": value})
    [error] = caught.value.errors()
    assert error["loc"] == ("value",) and "from 0.01 to 100" in error["msg"]


@given(st.floats(MIN_SPEED_FACTOR, MAX_SPEED_FACTOR) | st.integers(1, int(MAX_SPEED_FACTOR)))
def test_a_speed_factor_in_range_is_accepted(value: float) -> None:
    assert SetParams.model_validate({"path": "speed_factor", "value": value}).value == value


def test_a_tiny_speed_factor_is_refused_on_the_wire_before_it_reaches_the_planner() -> None:
    [reply] = exchange(b'{"jsonrpc": "2.0", "id": 3, "method": "set", "params": {"path": "speed_factor", '
                       b'"value": 5e-324}}')
    assert reply["error"]["code"] == ErrorCode.INVALID_PARAMS and reply["error"]["data"]["field"] == "value"
    assert "from 0.01 to 100" in reply["error"]["message"]
