"""The asyncio client against an in-test stub server (tests/stub_server.py)."""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable

import pytest

from tests.stub_server import StubServer, socket_path
from tether.protocol.client import Client, ConnectError, ConnectionLost, ProtocolError
from tether.protocol.errors import ErrorCode, RpcError
from tether.protocol.messages import JobInfo, Notification, StatusResult

Scenario = Callable[[StubServer, Client], Awaitable[None]]


def run(scenario: Scenario, *, max_frame_bytes: int | None = None) -> None:
    """Run ``scenario`` against a fresh stub server and a client connected to it, with an overall deadline."""

    async def main() -> None:
        with socket_path() as path:
            async with StubServer(path) as server:
                options = {} if max_frame_bytes is None else {"max_frame_bytes": max_frame_bytes}
                async with await Client.connect(path, **options) as client:
                    await asyncio.wait_for(scenario(server, client), timeout=10)

    asyncio.run(main())


def test_concurrent_calls_are_matched_by_id_when_answered_out_of_order() -> None:
    async def scenario(server: StubServer, client: Client) -> None:
        results = await asyncio.gather(*(client.call("gather", {"n": 5, "value": i}) for i in range(5)))
        assert [r["value"] for r in results] == list(range(5))
        sent = [request["id"] for request in server.requests]
        assert server.replied == sent[::-1]
        assert sent == sorted(sent)  # ids increase

    run(scenario)


def test_many_concurrent_calls_on_one_client() -> None:
    async def scenario(server: StubServer, client: Client) -> None:
        results = await asyncio.gather(*(client.call("echo", {"value": i}) for i in range(500)))
        assert [r["value"] for r in results] == list(range(500))
        assert len({request["id"] for request in server.requests}) == 500

    run(scenario)


def test_error_reply_raises_rpc_error_with_code_message_and_data() -> None:
    async def scenario(server: StubServer, client: Client) -> None:
        data = {"field": "speed_factor", "allowed": [0.1, 2.0]}
        with pytest.raises(RpcError) as caught:
            await client.call("fail", {"code": ErrorCode.INVALID_PARAMS, "message": "too fast", "data": data})
        assert (caught.value.code, caught.value.message, caught.value.data) == (-32602, "too fast", data)
        with pytest.raises(RpcError) as caught:
            await client.call("no.such.method")
        assert caught.value.code == ErrorCode.METHOD_NOT_FOUND
        assert (await client.call("echo", {"value": "still usable"}))["value"] == "still usable"

    run(scenario)


def test_call_typed_validates_against_the_registered_model() -> None:
    async def scenario(server: StubServer, client: Client) -> None:
        status = await client.call_typed("status", None, StatusResult)
        assert status.state == "idle"
        assert status.axes[0].name == "x"
        with pytest.raises(TypeError, match="StatusResult"):
            await client.call_typed("status", None, JobInfo)
        with pytest.raises(ProtocolError, match="reply to echo does not match JobInfo"):
            await client.call_typed("echo", {"value": 1}, JobInfo)

    run(scenario)


def test_notifications_reach_their_own_subscription() -> None:
    async def scenario(server: StubServer, client: Client) -> None:
        first = await client.subscribe(["a"])
        second = await client.subscribe(["b"], rate_hz=50)
        assert server.methods("subscribe")[1] == {"topics": ["b"], "rate_hz": 50}
        await client.call("emit", {"subscription": first.id, "topic": "a", "count": 3, "missed": 2})
        await client.call("emit", {"subscription": second.id, "topic": "b", "count": 1})
        got_first = [await anext(first) for _ in range(3)]
        assert [(n.subscription, n.topic, n.sample["seq"], n.missed) for n in got_first] == [
            (first.id, "a", 0, 2),
            (first.id, "a", 1, 2),
            (first.id, "a", 2, 2),
        ]
        assert await anext(second) == Notification(subscription=second.id, topic="b", sample={"seq": 0}, missed=0)
        await first.close()
        await second.close()
        assert sorted(p["subscription"] for p in server.methods("unsubscribe")) == [first.id, second.id]

    run(scenario)


def test_a_notification_right_behind_the_subscribe_reply_is_not_lost() -> None:
    async def scenario(server: StubServer, client: Client) -> None:
        # The stub sends the current status in the same write as the reply.
        async with await client.subscribe(["status"]) as subscription:
            note = await asyncio.wait_for(anext(subscription), timeout=1)
            assert note.topic == "status"
            assert StatusResult.model_validate(note.sample).state == "idle"

    run(scenario)


def test_full_queue_drops_oldest_and_counts_them_as_missed() -> None:
    async def scenario(server: StubServer, client: Client) -> None:
        subscription = await client.subscribe(["a"], queue_size=3)
        # The reply comes after the notifications, so all ten have been read when emit returns.
        await client.call("emit", {"subscription": subscription.id, "topic": "a", "count": 10, "missed": 1})
        got = [await anext(subscription) for _ in range(3)]
        assert [n.sample["seq"] for n in got] == [7, 8, 9]
        # Seven dropped, each standing for itself and the one the server had coalesced away.
        assert [n.missed for n in got] == [1 + 7 * 2, 1, 1]
        assert subscription.dropped == 7
        await subscription.close()
        assert [n async for n in subscription] == []

    run(scenario)


def test_connection_closed_mid_call_raises_connection_lost() -> None:
    async def scenario(server: StubServer, client: Client) -> None:
        subscription = await client.subscribe(["a"])
        held = [asyncio.create_task(client.call("gather", {"n": 99, "value": i})) for i in range(3)]
        await asyncio.sleep(0)  # let the held calls go out
        with pytest.raises(ConnectionLost, match="closed the connection"):
            await client.call("drop")
        for task in held:
            with pytest.raises(ConnectionLost):
                await task
        with pytest.raises(ConnectionLost):
            await anext(subscription)
        with pytest.raises(ConnectionLost):
            await client.call("echo", {"value": 1})
        await subscription.close()  # nothing to unsubscribe from any more: no error

    run(scenario)


def test_oversized_reply_fails_the_call_instead_of_hanging() -> None:
    async def scenario(server: StubServer, client: Client) -> None:
        with pytest.raises(ConnectionLost, match="1000-byte limit"):
            await client.call("echo", {"value": "x" * 5000}, timeout=None)

    run(scenario, max_frame_bytes=1000)


def test_timeout_names_the_method_and_leaves_the_client_usable() -> None:
    async def scenario(server: StubServer, client: Client) -> None:
        with pytest.raises(TimeoutError, match=r"gather within 0\.1 s"):
            await client.call("gather", {"n": 99, "value": 0}, timeout=0.1)
        assert (await client.call("echo", {"value": 2}))["value"] == 2

    run(scenario)


def test_connect_error_names_the_path_and_how_to_start_the_daemon() -> None:
    async def scenario() -> None:
        with socket_path() as path:
            with pytest.raises(ConnectError) as caught:
                await Client.connect(path)
            assert caught.value.path == path
            message = str(caught.value)
            assert path in message
            assert "tetherd --sim --config FILE" in message
            assert "systemctl start tetherd" in message

    asyncio.run(scenario())
