"""A stand-in for tetherd in tests: NDJSON JSON-RPC 2.0 on a Unix socket, with a few scripted methods.

Besides a tiny state machine (load, start, estop, set, status, settings.get, subscribe) it has test methods:

* ``gather {"n", "value"}``: held until ``n`` gather calls are pending, then all answered in reverse order;
* ``echo {"value"}``: answers ``{"value": value}`` at once;
* ``fail {"code", "message", "data"}``: answers with that error;
* ``emit {"subscription", "topic", "count", "missed"}``: sends ``count`` notifications, then answers;
* ``drop``: closes the connection without answering.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import os
import tempfile
import threading
import time
from collections.abc import Awaitable, Callable, Iterator
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any, Self

from tether.protocol.errors import ErrorCode, RpcError
from tether.protocol.framing import DEFAULT_MAX_FRAME_BYTES, decode, encode, read_frame
from tether.protocol.messages import (
    AxisStatus,
    JobStatus,
    LoopStats,
    SettingsStatus,
    StatusResult,
    TransportStatus,
)

Reply = dict[str, Any]


def status_sample(state: str = "idle", progress: float | None = None, reason: str | None = None) -> Reply:
    """A valid StatusResult dict; ``progress`` None means no job loaded."""
    job = None
    if progress is not None:
        job = JobStatus(
            name="square", progress=progress, elapsed_s=60 * progress, duration_s=60.0, speed_factor=1.0, rate=1.0
        )
    return StatusResult(
        machine="stub",
        state=state,
        reason=reason,
        allowed=["load", "estop"] if state == "idle" else ["estop"],
        job=job,
        loop=LoopStats(
            rate_hz=1000.0,
            period_us=1000.0,
            ticks=12345,
            late_ticks=2,
            skipped_ticks=0,
            lateness_p50_us=12.0,
            lateness_p99_us=85.0,
            lateness_max_us=310.0,
            work_p50_us=40.0,
            work_p99_us=120.0,
            work_max_us=400.0,
            gc_collections=7,
            gc_in_tick=0,
            event_loop="asyncio",
        ),
        axes=[
            AxisStatus(name="x", unit="mm", setpoint=1.5, velocity=0.0, feedback=1.5),
            AxisStatus(name="y", unit="mm", setpoint=-2.0, velocity=0.0, feedback=None),
        ],
        transports=[TransportStatus(name="sim0", kind="sim", state="up", reason=None)],
        settings=SettingsStatus(source="/etc/tether/stub.toml", loaded_at=1_700_000_000.0, last_error=None),
        planner={},
        uptime_s=3725.0,
    ).model_dump(mode="json")


@dataclass(eq=False)  # identity-hashed: kept in a set of live connections
class _Connection:
    writer: asyncio.StreamWriter
    subscriptions: dict[int, list[str]] = field(default_factory=dict)

    def send(self, *messages: Reply) -> None:
        # One write for several messages: the client then finds them in one read, back to back.
        self.writer.write(b"".join(encode(message) for message in messages))


def _reply(request_id: Any, result: Reply) -> Reply:
    return {"jsonrpc": "2.0", "id": request_id, "result": result}


class StubServer:
    def __init__(self, path: str) -> None:
        self.path = path
        self.state = "idle"
        self.requests: list[Reply] = []  # every request received, in arrival order
        self.replied: list[int] = []  # ids in the order they were answered
        # Status samples sent to status subscribers after a start: (state, progress, reason).
        self.after_start: list[tuple[str, float, str | None]] = [("running", 0.5, None), ("idle", 1.0, None)]
        self._gathered: list[tuple[_Connection, Reply]] = []
        self._subscription_ids = itertools.count(1)
        self._connections: set[_Connection] = set()
        self._serving: set[asyncio.Task[Any]] = set()
        self._tasks: set[asyncio.Task[None]] = set()
        self._server: asyncio.Server | None = None

    async def __aenter__(self) -> Self:
        self._server = await asyncio.start_unix_server(self._serve, self.path, limit=DEFAULT_MAX_FRAME_BYTES + 1)
        return self

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        assert self._server is not None
        self._server.close()
        for task in self._tasks:
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        for connection in list(self._connections):
            connection.writer.close()
        # Let each connection see its end rather than be cancelled by asyncio.run (which asyncio logs).
        await asyncio.gather(*self._serving, return_exceptions=True)
        await self._server.wait_closed()

    def methods(self, name: str) -> list[Reply]:
        """The params of every request of method ``name``."""
        return [request.get("params", {}) for request in self.requests if request["method"] == name]

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        connection = _Connection(writer)
        self._connections.add(connection)
        serving = asyncio.current_task()
        assert serving is not None
        self._serving.add(serving)
        try:
            while (frame := await read_frame(reader, DEFAULT_MAX_FRAME_BYTES)) is not None:
                request = decode(frame)
                self.requests.append(request)
                # Each request runs on its own, so replies can overtake each other.
                task = asyncio.create_task(self._handle(connection, request))
                self._tasks.add(task)
                task.add_done_callback(self._tasks.discard)
        finally:
            self._connections.discard(connection)
            self._serving.discard(serving)
            writer.close()

    async def _handle(self, connection: _Connection, request: Reply) -> None:
        request_id = request["id"]
        handler = self._handlers().get(request["method"])
        try:
            if handler is None:
                raise RpcError(ErrorCode.METHOD_NOT_FOUND, f"no method {request['method']}")
            replies = await handler(connection, request)
        except RpcError as exc:
            replies = [{"jsonrpc": "2.0", "id": request_id, "error": exc.to_json()}]
        for message in replies:
            if "id" in message:
                self.replied.append(message["id"])
        connection.send(*replies)

    def _handlers(self) -> dict[str, Callable[[_Connection, Reply], Awaitable[list[Reply]]]]:
        return {
            "status": self._status,
            "load": self._load,
            "start": self._start,
            "estop": self._estop,
            "set": self._set,
            "settings.get": self._settings,
            "subscribe": self._subscribe,
            "unsubscribe": self._unsubscribe,
            "gather": self._gather,
            "echo": self._echo,
            "fail": self._fail,
            "emit": self._emit,
            "drop": self._drop,
        }

    async def _status(self, connection: _Connection, request: Reply) -> list[Reply]:
        return [_reply(request["id"], status_sample(self.state))]

    async def _load(self, connection: _Connection, request: Reply) -> list[Reply]:
        self.state = "ready"
        name = request["params"].get("name") or os.path.basename(request["params"]["path"])
        return [_reply(request["id"], {"name": name, "duration_s": 60.0, "summary": {"moves": 4}})]

    async def _start(self, connection: _Connection, request: Reply) -> list[Reply]:
        if self.state != "ready":
            raise RpcError(
                ErrorCode.ILLEGAL_TRANSITION,
                f"cannot start while {self.state}; allowed here: load, estop, fault",
                {"state": self.state, "allowed": ["load", "estop", "fault"]},
            )
        previous, self.state = self.state, "running"
        replies = [_reply(request["id"], {"state": "running", "previous": previous})]
        for state, progress, reason in self.after_start:
            replies += self._notify(connection, "status", status_sample(state, progress, reason))
        return replies

    async def _estop(self, connection: _Connection, request: Reply) -> list[Reply]:
        previous, self.state = self.state, "estop"
        return [_reply(request["id"], {"state": "estop", "previous": previous, "cut_at_s": time.monotonic()})]

    async def _set(self, connection: _Connection, request: Reply) -> list[Reply]:
        params = request["params"]
        if params["path"] == "speed_factor" and not isinstance(params["value"], int | float):
            raise RpcError(ErrorCode.INVALID_PARAMS, "speed_factor must be a number", {"field": "value"})
        return [_reply(request["id"], {"path": params["path"], "value": params["value"]})]

    async def _settings(self, connection: _Connection, request: Reply) -> list[Reply]:
        return [_reply(request["id"], {"source": "/etc/tether/stub.toml", "settings": {"logging": {"level": "info"}}})]

    async def _subscribe(self, connection: _Connection, request: Reply) -> list[Reply]:
        topics = request["params"]["topics"]
        subscription = next(self._subscription_ids)
        connection.subscriptions[subscription] = topics
        replies = [_reply(request["id"], {"subscription": subscription, "topics": topics})]
        # Like tetherd, the current status comes right behind the reply.
        if "status" in topics:
            replies += self._notify(connection, "status", status_sample(self.state))
        return replies

    async def _unsubscribe(self, connection: _Connection, request: Reply) -> list[Reply]:
        if connection.subscriptions.pop(request["params"]["subscription"], None) is None:
            raise RpcError(ErrorCode.NOT_FOUND, "no such subscription")
        return [_reply(request["id"], {})]

    async def _gather(self, connection: _Connection, request: Reply) -> list[Reply]:
        self._gathered.append((connection, request))
        if len(self._gathered) < request["params"]["n"]:
            await asyncio.Event().wait()  # answered by the last one (or cancelled when the server stops)
        gathered, self._gathered = self._gathered, []
        for waiting, held in reversed(gathered):
            self.replied.append(held["id"])
            waiting.send(_reply(held["id"], {"value": held["params"]["value"]}))
        return []

    async def _echo(self, connection: _Connection, request: Reply) -> list[Reply]:
        return [_reply(request["id"], {"value": request["params"]["value"]})]

    async def _fail(self, connection: _Connection, request: Reply) -> list[Reply]:
        params = request["params"]
        raise RpcError(params["code"], params["message"], params.get("data"))

    async def _emit(self, connection: _Connection, request: Reply) -> list[Reply]:
        params = request["params"]
        notes = []
        for seq in range(params["count"]):
            notes += self._notify(
                connection, params["topic"], {"seq": seq}, params["subscription"], params.get("missed", 0)
            )
        return [*notes, _reply(request["id"], {"sent": params["count"]})]

    async def _drop(self, connection: _Connection, request: Reply) -> list[Reply]:
        connection.writer.close()
        return []

    def _notify(
        self,
        connection: _Connection,
        topic: str,
        sample: Reply,
        subscription: int | None = None,
        missed: int = 0,
    ) -> list[Reply]:
        """Notifications of ``sample`` to ``subscription``, or to every subscription of ``topic``."""
        targets = (
            [subscription]
            if subscription is not None
            else [sub for sub, topics in connection.subscriptions.items() if topic in topics]
        )
        return [
            {
                "jsonrpc": "2.0",
                "method": "notify",
                "params": {"subscription": sub, "topic": topic, "sample": sample, "missed": missed},
            }
            for sub in targets
        ]


@contextlib.contextmanager
def socket_path() -> Iterator[str]:
    """A fresh socket path, short enough for AF_UNIX (pytest's tmp_path can exceed its 108 bytes)."""
    with tempfile.TemporaryDirectory(prefix="tether-", dir="/tmp") as directory:
        yield os.path.join(directory, "t.sock")


@contextlib.contextmanager
def stub_in_thread() -> Iterator[StubServer]:
    """A StubServer on its own event loop in a background thread, for code that runs asyncio.run itself."""
    loop = asyncio.new_event_loop()
    thread = threading.Thread(target=loop.run_forever, name="stub-server", daemon=True)
    thread.start()
    with socket_path() as path:
        server = StubServer(path)
        asyncio.run_coroutine_threadsafe(server.__aenter__(), loop).result(timeout=5)
        try:
            yield server
        finally:
            asyncio.run_coroutine_threadsafe(server.__aexit__(None, None, None), loop).result(timeout=5)
            loop.call_soon_threadsafe(loop.stop)
            thread.join(timeout=5)
            loop.close()
