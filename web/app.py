"""The HTTP side of tether-web: one page, its scripts, three.js from the npm install, and the WebSocket bridge.

Every browser gets read access; it gets control only by presenting the operator's token over its WebSocket, and
only when tether-web was started with one. Read access calls only the methods whose spec says ``read``. One
method tether-web answers itself, for a control page: ``programs``, the files it may load. The
Host and Origin headers must name this server, so a page from elsewhere open in the same browser cannot reach
the bridge (DNS rebinding or a cross-site WebSocket). A malformed message gets an error reply and the socket
stays open.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from aiohttp import WSMsgType, web

from tether.protocol.errors import RpcError
from tether.web.upstream import BRIDGE_ONLY, Upstream

log = logging.getLogger(__name__)

FRONTEND = Path(__file__).resolve().parent / "frontend"
THREE = FRONTEND / "node_modules" / "three"
#: A browser message larger than this is refused (the biggest real one, a load, is not sent from the page).
MAX_MESSAGE_BYTES = 64 * 1024
PAGE_FILES = ("index.html", "panel.js", "view.js", "style.css")
LOOPBACK = ("127.0.0.1", "localhost", "[::1]")

UPSTREAM: web.AppKey[Upstream] = web.AppKey("upstream", Upstream)
CONFIG: web.AppKey[WebConfig] = web.AppKey("config")


@dataclass
class WebConfig:
    host: str
    token: str | None = None  # control for a browser that presents it; None: every browser is read-only
    extra_origins: frozenset[str] = frozenset()
    port: int = 0  # filled in once bound (``--port 0`` picks one)
    three: Path = THREE
    viewers: set[Viewer] = field(default_factory=set)

    def hosts(self) -> set[str]:
        """Host headers this server answers: its own address (every loopback name when bound to loopback) and
        those of the extra origins (``--allow-origin http://printer.local:8765`` for a page reached by name)."""
        names = set(LOOPBACK) if self.host in LOOPBACK else {self.host}
        return {f"{name}:{self.port}" for name in names} | {o.split("://", 1)[-1] for o in self.extra_origins}

    def origins(self) -> set[str]:
        return {f"http://{host}" for host in self.hosts()} | set(self.extra_origins)


class BadMessage(Exception):
    """A browser message that is not a request tether-web can forward."""


@dataclass
class Request:
    id: int | str
    method: str
    params: dict[str, Any]


def parse_message(text: str) -> Request | dict[str, Any]:
    """A call ``{"id", "method", "params"}`` or a hello ``{"type": "hello", "token"}``; BadMessage says why not."""
    try:
        message = json.loads(text)
    except json.JSONDecodeError as exc:
        raise BadMessage(f"not JSON: {exc.msg} at character {exc.pos}") from None
    if not isinstance(message, dict):
        raise BadMessage(f"a message must be a JSON object, not {type(message).__name__}")
    if message.get("type") == "hello":
        if not isinstance(message.get("token", ""), str):
            raise BadMessage("hello: token must be a string")
        return message
    request_id, method, params = message.get("id"), message.get("method"), message.get("params", {})
    if isinstance(request_id, bool) or not isinstance(request_id, int | str):
        raise BadMessage("a call needs an id (a number or a string)")
    if not isinstance(method, str) or not method:
        raise BadMessage("a call needs a method name (a string)")
    if not isinstance(params, dict):
        raise BadMessage(f"params of {method} must be an object")
    unknown = sorted(set(message) - {"id", "method", "params"})
    if unknown:
        raise BadMessage(f"unknown keys in a call: {', '.join(unknown)}")
    return Request(request_id, method, params)


UNKNOWN_METHOD, FORBIDDEN = -32601, -32005
#: The method tether-web answers itself: the program files in tetherd's program folders.
PROGRAMS = "programs"


def refusal(access: dict[str, str], level: str, method: str) -> tuple[int, str] | None:
    """The error (code, message) for a viewer at ``level`` calling ``method``; None when it may."""
    if method in BRIDGE_ONLY:
        return FORBIDDEN, f"{method}: tether-web holds the subscription and streams its frames; a page cannot " \
                          "subscribe"
    needs = access.get(method)
    if needs is None:
        return UNKNOWN_METHOD, f"no method {method!r} on this tetherd (methods: {', '.join(sorted(access))})"
    if needs == "control" and level != "control":
        return FORBIDDEN, f"{method} needs control; this page is read-only (tether-web gives control to a page " \
                          "that presents the token of --control-token-file)"
    return None


class Viewer:
    """One browser's WebSocket: sends the newest frame whenever there is one, at most one in flight, and counts
    the frames it skipped because the browser read slowly. Each viewer has its own task, so a slow one delays
    nobody else."""

    def __init__(self, ws: web.WebSocketResponse, upstream: Upstream, config: WebConfig) -> None:
        self.ws = ws
        self.upstream = upstream
        self.config = config
        self.level = "read"
        self.sent_frame = 0
        self.skipped = 0
        self._wake = asyncio.Event()
        self._scene_sent = b""
        self._lock = asyncio.Lock()
        self.calls: set[asyncio.Task[None]] = set()

    async def _send(self, text: str) -> None:
        async with self._lock:  # a reply and a frame must not interleave on the socket
            await self.ws.send_str(text)

    async def send_json(self, message: dict[str, Any]) -> None:
        await self._send(json.dumps(message, separators=(",", ":")))

    async def stream(self) -> None:
        up = self.upstream
        up.listen(self._wake.set)
        self.sent_frame = max(up.frame_no - 1, 0)  # the frame in force is sent at once; earlier ones were never missed
        self._wake.set()
        try:
            while not self.ws.closed:
                await self._wake.wait()
                self._wake.clear()
                if up.scene_message != self._scene_sent:
                    self._scene_sent = up.scene_message
                    await self._send(up.scene_message.decode())
                number, frame = up.frame_no, up.frame
                if number == 0 or number == self.sent_frame:  # none built yet, or sent already
                    continue
                self.skipped += max(number - self.sent_frame - 1, 0)
                self.sent_frame = number
                head = f'{{"skipped":{self.skipped},'.encode()
                await self._send((head + frame[1:]).decode())
        except (ConnectionResetError, RuntimeError):
            pass  # the browser went away mid-send
        finally:
            up.unlisten(self._wake.set)

    def receive(self, text: str) -> None:
        """Handle one message in a task of its own: an e-stop must not wait behind a slow call."""
        task = asyncio.create_task(self._handled(text), name="tether-web call")
        self.calls.add(task)
        task.add_done_callback(self.calls.discard)

    async def _handled(self, text: str) -> None:
        with contextlib.suppress(ConnectionResetError, RuntimeError):  # the browser left before the reply
            await self.handle(text)

    async def handle(self, text: str) -> None:
        try:
            message = parse_message(text)
        except BadMessage as exc:
            await self.send_json({"type": "error", "error": {"code": -32600, "message": str(exc)}})
            return
        if isinstance(message, dict):
            await self._hello(str(message.get("token", "")))
            return
        if not self.upstream.link["up"]:
            error = {"code": -32003, "message": f"tetherd is not connected: {self.upstream.link['reason']}"}
            await self.send_json({"type": "reply", "id": message.id, "error": error})
            return
        if message.method == PROGRAMS:
            await self._programs(message.id)
            return
        refused = refusal(self.upstream.access, self.level, message.method)
        if refused is not None:
            code, why = refused
            await self.send_json({"type": "reply", "id": message.id, "error": {"code": code, "message": why}})
            return
        try:
            result = await self.upstream.call(message.method, message.params)
        except RpcError as exc:
            error = {"code": exc.code, "message": exc.message, "data": exc.data}
            await self.send_json({"type": "reply", "id": message.id, "error": error})
            return
        await self.send_json({"type": "reply", "id": message.id, "result": result})

    async def _programs(self, request_id: int | str) -> None:
        """tether-web's own method: the files the page may load (only a page that may load asks)."""
        if self.level != "control":
            error = {"code": FORBIDDEN, "message": f"{PROGRAMS} lists the files to load, which needs control; this "
                                                   "page is read-only"}
            await self.send_json({"type": "reply", "id": request_id, "error": error})
            return
        await self.send_json({"type": "reply", "id": request_id, "result": await self.upstream.programs()})

    async def _hello(self, token: str) -> None:
        expected = self.config.token
        if expected is None:
            self.level, reason = "read", "tether-web runs read-only (no --control-token-file)"
        elif token and hmac.compare_digest(token.encode(), expected.encode()):
            self.level, reason = "control", None
        else:
            self.level, reason = "read", "the page did not present the control token" if not token \
                else "wrong control token"
        await self.send_json({"type": "access", "level": self.level, "reason": reason,
                              "three": (self.config.three / "build" / "three.module.js").is_file()})


@web.middleware
async def check_host(request: web.Request, handler: Any) -> web.StreamResponse:
    """Refuse a request whose Host is not this server (a DNS-rebinding page reaches us under its own name)."""
    config = request.app[CONFIG]
    if request.host not in config.hosts():
        raise web.HTTPMisdirectedRequest(text=f"tether-web serves {', '.join(sorted(config.hosts()))}, "
                                              f"not {request.host}\n")
    response: web.StreamResponse = await handler(request)
    return response


async def page(request: web.Request) -> web.StreamResponse:
    name = request.match_info.get("name") or "index.html"
    if name not in PAGE_FILES:
        raise web.HTTPNotFound()
    return web.FileResponse(FRONTEND / name, headers={"Cache-Control": "no-store"})


async def three(request: web.Request) -> web.StreamResponse:
    """three.js as npm installed it: the ES module build and the addons (examples/jsm)."""
    root = request.app[CONFIG].three
    path = request.match_info["path"]
    if not (path.startswith("build/") or path.startswith("examples/jsm/")) or ".." in Path(path).parts:
        raise web.HTTPNotFound()
    file = root / path
    if not file.is_file():
        raise web.HTTPNotFound(text="three.js is not installed: run `make web` (needs Node.js and npm)\n")
    return web.FileResponse(file)


async def websocket(request: web.Request) -> web.StreamResponse:
    config, upstream = request.app[CONFIG], request.app[UPSTREAM]
    origin = request.headers.get("Origin")
    if origin not in config.origins():
        log.warning("refused a WebSocket from origin %s", origin)
        raise web.HTTPForbidden(text=f"origin {origin} may not use this tether-web\n")
    ws = web.WebSocketResponse(max_msg_size=MAX_MESSAGE_BYTES, heartbeat=20.0)
    await ws.prepare(request)
    viewer = Viewer(ws, upstream, config)
    config.viewers.add(viewer)
    streamer = asyncio.create_task(viewer.stream(), name="tether-web viewer")
    try:
        async for msg in ws:
            if msg.type is WSMsgType.TEXT:
                viewer.receive(msg.data)
            elif msg.type is WSMsgType.BINARY:
                await viewer.send_json({"type": "error", "error": {"code": -32600,
                                                                   "message": "send text (JSON), not binary"}})
    finally:
        config.viewers.discard(viewer)
        for task in (streamer, *viewer.calls):
            task.cancel()
        await asyncio.gather(streamer, *viewer.calls, return_exceptions=True)
    return ws


def make_app(upstream: Upstream, config: WebConfig) -> web.Application:
    app = web.Application(middlewares=[check_host])
    app[UPSTREAM] = upstream
    app[CONFIG] = config
    app.router.add_get("/", page)
    app.router.add_get("/ws", websocket)
    app.router.add_get("/three/{path:.+}", three)
    app.router.add_get("/{name}", page)

    async def follow(app: web.Application) -> Any:
        task = asyncio.create_task(upstream.run(), name="tether-web upstream")
        yield
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        await upstream._drop_client()

    app.cleanup_ctx.append(follow)
    return app
