"""tether-web's bridge against a real tetherd: who may call what, what a bad message gets, Origin and Host checks,
tetherd going away and coming back, and coalescing for a slow browser."""

from __future__ import annotations

import asyncio
import json
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

import aiohttp
import pytest
from aiohttp.test_utils import TestServer

from tests.e2e_util import PRINTER9, Daemon, StartDaemon, allowing_programs, rpc_sync, run
from tether.web.app import Viewer, WebConfig, make_app
from tether.web.upstream import Upstream

pytestmark = pytest.mark.slow
TOKEN = "a-control-token-long-enough"


@asynccontextmanager
async def bridge(socket_path: str, token: str | None = TOKEN) -> AsyncIterator[tuple[TestServer, WebConfig]]:
    config = WebConfig("127.0.0.1", token)
    server = TestServer(make_app(Upstream(socket_path, frame_hz=20.0), config), host="127.0.0.1")
    await server.start_server()
    config.port = server.port or 0
    try:
        yield server, config
    finally:
        await server.close()


@asynccontextmanager
async def socket_to(socket_path: str) -> AsyncIterator[aiohttp.ClientWebSocketResponse]:
    """A browser's WebSocket to a bridge of the tetherd at ``socket_path``, from the page's own origin."""
    async with bridge(socket_path) as (server, _), aiohttp.ClientSession() as session, \
            session.ws_connect(server.make_url("/ws"), headers=origin(server)) as ws:
        yield ws


def origin(server: TestServer) -> dict[str, str]:
    return {"Origin": f"http://127.0.0.1:{server.port}"}


async def receive(ws: aiohttp.ClientWebSocketResponse, kind: str, timeout: float = 10.0,
                  where: Any = None) -> dict[str, Any]:
    """The next message of type ``kind`` (satisfying ``where``), skipping others."""
    async with asyncio.timeout(timeout):
        while True:
            message = json.loads((await ws.receive()).data)
            if message.get("type") == kind and (where is None or where(message)):
                return message  # type: ignore[no-any-return]


async def call(ws: aiohttp.ClientWebSocketResponse, request_id: int, method: str, **params: Any) -> dict[str, Any]:
    await ws.send_json({"id": request_id, "method": method, "params": params})
    return await receive(ws, "reply", where=lambda m: m["id"] == request_id)


def test_a_read_only_page_queries_but_cannot_control(tetherd: StartDaemon) -> None:
    daemon = tetherd(config=PRINTER9)

    async def scenario() -> None:
        async with socket_to(daemon.socket_path) as ws:
            await ws.send_json({"type": "hello", "token": ""})
            access = await receive(ws, "access")
            assert access["level"] == "read" and "token" in access["reason"]
            scene = await receive(ws, "scene")
            assert scene["kind"] == "printer" and scene["machine"] == "printer9"
            frame = await receive(ws, "frame", where=lambda m: m["link"]["up"] and m["full"])
            assert frame["status"]["state"] == "idle"
            assert {p["id"] for p in frame["primitives"]} == {"anchors", "bed", "cables", "nozzle", "path"}
            # The frames between full ones leave out the slow primitives (the path so far) and keep the rest.
            frame = await receive(ws, "frame", where=lambda m: not m["full"])
            assert {p["id"] for p in frame["primitives"]} == {"cables", "nozzle"}
            assert (await call(ws, 1, "status"))["result"]["machine"] == "printer9"
            refused = await call(ws, 2, "estop")
            assert refused["error"]["code"] == -32005 and "read-only" in refused["error"]["message"]
            refused = await call(ws, 3, "trim", cable="cable1", mm=1.0)  # a planner's control method
            assert refused["error"]["code"] == -32005
            assert (await call(ws, 4, "subscribe", topics=["status"]))["error"]["code"] == -32005
            unknown = await call(ws, 5, "launch")
            assert unknown["error"]["code"] == -32601 and "estop" in unknown["error"]["message"]
            listing = await call(ws, 6, "programs")  # the file list is for a page that may load
            assert listing["error"]["code"] == -32005 and "read-only" in listing["error"]["message"]
            await ws.send_json({"type": "hello", "token": "wrong" * 5})
            assert (await receive(ws, "access"))["reason"] == "wrong control token"
        assert await_status(daemon)["state"] == "idle"  # the refused e-stop changed nothing

    run(scenario())


def await_status(daemon: Daemon) -> dict[str, Any]:
    result: dict[str, Any] = rpc_sync(daemon.socket_path, "status")["result"]
    return result


def test_malformed_messages_get_errors_and_the_socket_stays_usable(tetherd: StartDaemon) -> None:
    daemon = tetherd(config=PRINTER9)

    async def scenario() -> None:
        async with socket_to(daemon.socket_path) as ws:
            for bad, says in [("{not json", "not JSON"), ("[1, 2]", "JSON object, not list"),
                              ('{"method": "status"}', "needs an id"), ('{"id": 1}', "method name"),
                              ('{"id": true, "method": "status"}', "needs an id"),
                              ('{"id": 1, "method": "status", "params": [1]}', "must be an object"),
                              ('{"id": 1, "method": "status", "extra": 1}', "unknown keys in a call: extra"),
                              ('{"type": "hello", "token": 5}', "token must be a string")]:
                await ws.send_str(bad)
                error = await receive(ws, "error")
                assert says in error["error"]["message"], (bad, error)
            await receive(ws, "frame", where=lambda m: m["link"]["up"])
            await ws.send_bytes(b"\x00\x01")
            assert "not binary" in (await receive(ws, "error"))["error"]["message"]
            params = await call(ws, 7, "status", verbose=True)  # tetherd's own params check comes through
            assert params["error"]["code"] == -32602
            assert (await call(ws, 8, "ping"))["result"]["monotonic_s"] > 0

    run(scenario())


def test_control_needs_the_token_and_drives_the_machine(tetherd: StartDaemon, tmp_path: Any) -> None:
    program = tmp_path / "square.gcode"
    program.write_text("G28\nG1 X10 Y10 Z5 F3000\nG1 X40 E2\nG1 Y40 E4\nG1 X10 E6\nG1 Y10 E8\n", encoding="utf-8")
    daemon = tetherd(config_text=allowing_programs(PRINTER9.read_text(encoding="utf-8"), tmp_path))

    async def scenario() -> None:
        async with socket_to(daemon.socket_path) as ws:
            await ws.send_json({"type": "hello", "token": TOKEN})
            assert (await receive(ws, "access"))["level"] == "control"
            await receive(ws, "frame", where=lambda m: m["link"]["up"])
            assert "error" not in await call(ws, 1, "load", path=str(program))
            assert (await call(ws, 2, "start"))["result"]["state"] == "running"
            # The print topic moves the effector and carries the tensions that hold it.
            frame = await receive(ws, "frame", where=lambda m: m["status"]["job"]
                                  and m["status"]["job"]["progress"] > 0.2)
            drawn = {p["id"]: p for p in frame["primitives"]}
            assert drawn["nozzle"]["tips_mm"] != [[0.0, 0.0, 1000.0]]
            assert len(set(drawn["cables"]["colors"])) > 1
            assert (await call(ws, 3, "estop", reason="from the bridge test"))["result"]["state"] == "estop"
        assert await_status(daemon)["reason"] == "from the bridge test"

    run(scenario())


def test_a_control_page_picks_a_program_from_the_allowed_folders_and_sees_what_it_may_do(
        tetherd: StartDaemon, tmp_path: Any) -> None:
    jobs = tmp_path / "jobs"
    jobs.mkdir()
    (jobs / "square.gcode").write_text("G28\nG1 X10 Y10 Z5 F3000\nG1 X40 E2\n", encoding="utf-8")
    (jobs / "readme.txt").write_text("not a program\n", encoding="utf-8")
    daemon = tetherd(config_text=allowing_programs(PRINTER9.read_text(encoding="utf-8"), jobs))

    async def scenario() -> None:
        async with socket_to(daemon.socket_path) as ws:
            await ws.send_json({"type": "hello", "token": TOKEN})
            assert (await receive(ws, "access"))["level"] == "control"
            scene = await receive(ws, "scene")
            assert [f["id"] for f in scene["forms"]] == ["trim"] and scene["speed_factor"] is True
            frame = await receive(ws, "frame", where=lambda m: m["link"]["up"])
            assert "start" in frame["disabled"] and "load" not in frame["disabled"]  # idle: nothing to start
            listing = (await call(ws, 1, "programs"))["result"]
            assert [f["name"] for f in listing["files"]] == ["square.gcode"]
            assert listing["folders"] == [str(jobs.resolve())]
            assert "error" not in await call(ws, 2, "load", path=listing["files"][0]["path"])
            frame = await receive(ws, "frame", where=lambda m: m["status"]["state"] == "ready")
            assert "start" not in frame["disabled"] and "pause" in frame["disabled"]
            assert frame["readout"]["tensions"].endswith("limits 20-2500 N")

    run(scenario())


def test_a_foreign_origin_or_host_is_refused(tetherd: StartDaemon) -> None:
    daemon = tetherd(config=PRINTER9)

    async def scenario() -> None:
        async with bridge(daemon.socket_path) as (server, _), aiohttp.ClientSession() as session:
            for headers in ({"Origin": "http://evil.example"}, {"Origin": "http://127.0.0.1:1"}, {}):
                with pytest.raises(aiohttp.WSServerHandshakeError) as refused:
                    await session.ws_connect(server.make_url("/ws"), headers=headers)
                assert refused.value.status == 403
            rebound = {"Host": f"evil.example:{server.port}"}  # DNS rebinding: our address under another name
            async with session.get(server.make_url("/"), headers=rebound) as reply:
                assert reply.status == 421
            async with session.get(server.make_url("/"), headers={"Host": f"localhost:{server.port}"}) as reply:
                assert reply.status == 200 and "importmap" in await reply.text()
            async with session.get(server.make_url("/three/../../pyproject.toml")) as reply:
                assert reply.status == 404
        # Served on all addresses and reached by name, the operator names the origin; it then counts as this server.
        config = WebConfig("0.0.0.0", extra_origins=frozenset({"http://printer.local:8765"}))
        assert config.hosts() >= {"printer.local:8765"} and "http://printer.local:8765" in config.origins()

    run(scenario())


def test_tetherd_going_away_and_coming_back_is_shown_and_recovered(tetherd: StartDaemon) -> None:
    daemon = tetherd(config=PRINTER9)

    async def scenario() -> None:
        async with socket_to(daemon.socket_path) as ws:
            await receive(ws, "frame", where=lambda m: m["link"]["up"])
            daemon.exit_expected = True
            await asyncio.to_thread(daemon.terminate)
            down = await receive(ws, "frame", where=lambda m: not m["link"]["up"])
            assert daemon.socket_path in down["link"]["reason"]
            assert (await call(ws, 1, "status"))["error"]["message"].startswith("tetherd is not connected")
            await asyncio.to_thread(tetherd, config=PRINTER9, socket_path=daemon.socket_path)
            await receive(ws, "frame", where=lambda m: m["link"]["up"], timeout=20.0)
            assert (await call(ws, 2, "status"))["result"]["state"] == "idle"

    run(scenario(), timeout=60.0)


class _Socket:
    """A WebSocket whose browser reads only when told to."""

    def __init__(self, blocked: bool) -> None:
        self.sent: list[dict[str, Any]] = []
        self.closed = False
        self.readable = asyncio.Event()
        if not blocked:
            self.readable.set()

    async def send_str(self, text: str) -> None:
        await self.readable.wait()
        self.sent.append(json.loads(text))


def test_a_slow_browser_gets_the_newest_frame_and_delays_no_one() -> None:
    async def scenario() -> None:
        upstream = Upstream("/nonexistent", frame_hz=1000.0)
        config = WebConfig("127.0.0.1")
        slow, fast = _Socket(blocked=True), _Socket(blocked=False)
        viewers = [Viewer(slow, upstream, config), Viewer(fast, upstream, config)]  # type: ignore[arg-type]
        tasks = [asyncio.create_task(v.stream()) for v in viewers]
        await asyncio.sleep(0)  # both are listening
        for n in range(1, 51):
            upstream.frame_no, upstream.frame = n, json.dumps({"type": "frame", "frame": n}).encode()
            upstream._wake_all()
            await asyncio.sleep(0)
            await asyncio.sleep(0)
        assert [m["frame"] for m in fast.sent if m.get("type") == "frame"] == list(range(1, 51))
        slow.readable.set()  # the slow browser reads at last: it gets what was in flight, then the newest
        await asyncio.sleep(0.01)
        frames = [m for m in slow.sent if m.get("type") == "frame"]
        assert frames[-1]["frame"] == 50 and len(frames) <= 3
        assert frames[-1]["skipped"] == 50 - len(frames)
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)

    run(scenario())


def test_a_reload_that_changes_the_machine_changes_the_drawing(tetherd: StartDaemon) -> None:
    daemon = tetherd(config=PRINTER9)

    async def scenario() -> None:
        async with socket_to(daemon.socket_path) as ws:
            assert (await receive(ws, "scene"))["kind"] == "printer"
            daemon.write_settings((PRINTER9.parent / "spider.toml").read_text(encoding="utf-8"))
            assert "error" not in rpc_sync(daemon.socket_path, "reload", timeout=20.0)
            scene = await receive(ws, "scene", timeout=20.0)
            assert scene["kind"] == "spider" and scene["machine"] == "spider"
            frame = await receive(ws, "frame", where=lambda m: m["status"]["machine"] == "spider")
            assert {p["id"] for p in frame["primitives"]} >= {"legs", "feet"} and frame["link"]["up"]

    run(scenario(), timeout=60.0)


def test_without_three_the_page_still_serves_its_panel_and_says_what_is_missing(tetherd: StartDaemon,
                                                                               tmp_path: Any) -> None:
    daemon = tetherd(config=PRINTER9)

    async def scenario() -> None:
        config = WebConfig("127.0.0.1", three=tmp_path / "no-npm-here")
        server = TestServer(make_app(Upstream(daemon.socket_path), config), host="127.0.0.1")
        await server.start_server()
        config.port = server.port or 0
        try:
            async with aiohttp.ClientSession() as session:
                async with session.get(server.make_url("/panel.js")) as reply:
                    assert reply.status == 200
                async with session.get(server.make_url("/three/build/three.module.js")) as reply:
                    assert reply.status == 404 and "make web" in await reply.text()
                async with session.ws_connect(server.make_url("/ws"), headers=origin(server)) as ws:
                    await ws.send_json({"type": "hello"})
                    assert (await receive(ws, "access"))["three"] is False
                    assert (await receive(ws, "frame", where=lambda m: m["link"]["up"]))["status"]["state"] == "idle"
        finally:
            await server.close()

    run(scenario())


@pytest.mark.parametrize(("settings", "program", "drawn"), [
    ("lidar.toml", "lidar-scan.toml", lambda p: len(p["hits"]["points_mm"]) > 10),
    ("drone.toml", "drone-flight.toml", lambda p: p["body"]["centers_mm"][0][2] > 50.0),
])
def test_the_lidar_and_the_drone_are_drawn_from_their_topics(tetherd: StartDaemon, settings: str, program: str,
                                                             drawn: Any) -> None:
    examples = PRINTER9.parent
    text = (examples / settings).read_text(encoding="utf-8").replace('"examples/', f'"{examples}/')  # meshes
    daemon = tetherd(config_text=allowing_programs(text, examples))

    async def scenario() -> None:
        async with socket_to(daemon.socket_path) as ws:
            await ws.send_json({"type": "hello", "token": TOKEN})
            await receive(ws, "frame", where=lambda m: m["link"]["up"])
            assert "error" not in await call(ws, 1, "load", path=str(examples / program))
            assert (await call(ws, 2, "start"))["result"]["state"] == "running"
            await receive(ws, "frame", where=lambda m: drawn({p["id"]: p for p in m["primitives"]}), timeout=20.0)

    run(scenario(), timeout=60.0)
