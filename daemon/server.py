"""The JSON-RPC 2.0 server on a Unix socket: one JSON object per line.

Each request runs as its own task, so replies may come out of order (clients match them by id) and a slow
request holds up nobody. Every malformed frame gets an error reply that says what is wrong; nothing a client sends
can raise out of here into the motion loop.
"""

from __future__ import annotations

import asyncio
import contextlib
import fcntl
import logging
import os
import socket
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from pydantic import BaseModel, ValidationError

from tether.daemon.access import AccessPolicy, Peer, allows
from tether.daemon.pubsub import Subscription
from tether.daemon.ratelimit import TokenBucket
from tether.protocol.errors import ErrorCode, RpcError
from tether.protocol.framing import FrameTooLarge, decode, encode, read_frame
from tether.protocol.messages import MethodSpec

if TYPE_CHECKING:
    from tether.daemon.settings import ServerSection

log = logging.getLogger(__name__)

#: A client that leaves this much of our output unread is dropped: it is not reading at all.
MAX_UNREAD_BYTES = 16 << 20


@dataclass(eq=False)
class Connection:
    writer: asyncio.StreamWriter
    subscriptions: dict[int, Subscription] = field(default_factory=dict)
    tasks: set[asyncio.Task[None]] = field(default_factory=set)
    #: Who is at the other end (SO_PEERCRED when it connected); in-process callers are the daemon itself.
    peer: Peer = field(default_factory=Peer.myself)
    bucket: TokenBucket | None = None  # None: not rate-limited (in-process callers)
    refused: int = 0

    def send(self, message: dict[str, Any]) -> None:
        if self.writer.is_closing():
            return
        if self.writer.transport.get_write_buffer_size() > MAX_UNREAD_BYTES:
            log.warning("dropping a client that reads nothing")
            self.writer.close()
            return
        self.writer.write(encode(message))


Handler = Callable[[BaseModel, Connection], Awaitable[BaseModel]]


@dataclass(frozen=True)
class Route:
    spec: MethodSpec
    handler: Handler


def _field_errors(exc: ValidationError) -> list[dict[str, str]]:
    return [{"field": ".".join(map(str, e["loc"])) or "(params)", "message": e["msg"]} for e in exc.errors()]


class Server:
    def __init__(self, routes: dict[str, Route], *, max_frame_bytes: int, max_connections: int) -> None:
        self.routes = routes
        self.max_frame_bytes = max_frame_bytes
        self.max_connections = max_connections
        self.connections: set[Connection] = set()
        self._server: asyncio.Server | None = None
        self.policy: AccessPolicy | None = None
        self.max_requests_per_s = 0.0
        self.request_burst = 0

    def access_from(self, server: ServerSection) -> None:
        """Take the access policy and the request rate from the settings (at start and on every reload)."""
        self.policy = AccessPolicy.from_settings(server)
        self.max_requests_per_s, self.request_burst = server.max_requests_per_s, server.request_burst
        for conn in self.connections:
            if conn.bucket is not None:
                conn.bucket.rate_per_s, conn.bucket.burst = self.max_requests_per_s, self.request_burst

    async def start(self, sock: socket.socket) -> None:
        """Serve on an already bound, listening Unix socket."""
        def protocol() -> asyncio.StreamReaderProtocol:
            # Built per connection so that a reloaded max_frame_bytes applies to the next client.
            return asyncio.StreamReaderProtocol(asyncio.StreamReader(limit=self.max_frame_bytes + 1), self._serve)

        self._server = await asyncio.get_running_loop().create_unix_server(protocol, sock=sock)

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
        for conn in list(self.connections):
            conn.writer.close()
            for sub in conn.subscriptions.values():
                sub.cancel()
            for task in conn.tasks:
                task.cancel()
        if self._server is not None:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._server.wait_closed(), 2.0)

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            peer = Peer.of(writer.get_extra_info("socket"))
        except OSError as exc:
            log.warning("refusing a connection without peer credentials: %s", exc)
            writer.close()
            return
        conn = Connection(writer, peer=peer, bucket=TokenBucket(self.max_requests_per_s, self.request_burst))
        limit = self.max_frame_bytes
        if len(self.connections) >= self.max_connections:
            conn.send(_error(None, RpcError(ErrorCode.BUSY, f"too many connections (limit {self.max_connections})")))
            writer.close()
            return
        self.connections.add(conn)
        try:
            while True:
                try:
                    frame = await read_frame(reader, limit)
                except FrameTooLarge as exc:
                    conn.send(_error(None, RpcError(ErrorCode.INVALID_REQUEST, str(exc), {"limit": exc.limit})))
                    continue
                if frame is None:
                    break
                if not frame.strip():
                    continue
                task = asyncio.get_running_loop().create_task(self._handle(conn, frame))
                conn.tasks.add(task)
                task.add_done_callback(conn.tasks.discard)
        except (ConnectionError, OSError):
            pass  # the client went away mid-frame
        finally:
            self.connections.discard(conn)
            for sub in conn.subscriptions.values():
                sub.cancel()
            # In-flight requests finish (a half-done load is not cut short); their replies go nowhere.
            writer.close()

    async def _handle(self, conn: Connection, frame: bytes) -> None:
        request_id: Any = None
        try:
            message = decode(frame)
            if not isinstance(message, dict):
                raise RpcError(ErrorCode.INVALID_REQUEST, "a request must be a JSON object (batches are not supported)")
            request_id = message.get("id")
            if not isinstance(request_id, str | int | type(None)) or isinstance(request_id, bool):
                request_id = None
                raise RpcError(ErrorCode.INVALID_REQUEST, "id must be a string, an integer or null")
            if conn.bucket is not None and message.get("method") != "estop" and not conn.bucket.take():
                raise RpcError(ErrorCode.BUSY, f"over the request rate of this connection "
                               f"({self.max_requests_per_s:g}/s, bursts of {self.request_burst}); estop is never "
                               "limited", {"max_requests_per_s": self.max_requests_per_s})
            method = message.get("method")
            if isinstance(method, str) and method in self.routes:  # before params: a refusal says only that
                self._authorize(conn, method, self.routes[method].spec.access)
            route, params = self._validate(message)
            result = await route.handler(params, conn)
            if "id" in message:
                conn.send({"jsonrpc": "2.0", "id": request_id, "result": result.model_dump(mode="json")})
        except RpcError as exc:
            conn.send(_error(request_id, exc))
        except Exception as exc:
            log.exception("request failed: %.200r", frame)
            conn.send(_error(request_id, RpcError(ErrorCode.INTERNAL_ERROR, f"internal error: {exc}")))

    def _authorize(self, conn: Connection, method: str, needs: str) -> None:
        if self.policy is None:
            return
        level = self.policy.level(conn.peer)
        if allows(level, needs):
            return
        conn.refused += 1
        if conn.refused == 1:  # once per connection: a client retrying in a loop must not flood the journal
            log.warning("refused %s for %s: it has %s access", method, conn.peer.describe(), level)
        where = "server.control_users or server.control_groups" if needs == "control" else \
            "server.read_users or server.read_groups (or server.others)"
        raise RpcError(ErrorCode.FORBIDDEN, f"{method} needs {needs} access; {conn.peer.describe()} has {level} "
                       f"(name it in {where})",
                       {"method": method, "needs": needs, "access": level, "uid": conn.peer.uid})

    def _validate(self, message: dict[str, Any]) -> tuple[Route, BaseModel]:
        if message.get("jsonrpc") != "2.0":
            raise RpcError(ErrorCode.INVALID_REQUEST, 'jsonrpc must be "2.0"', {"field": "jsonrpc"})
        method = message.get("method")
        if not isinstance(method, str):
            raise RpcError(ErrorCode.INVALID_REQUEST, "method must be a string", {"field": "method"})
        extra = set(message) - {"jsonrpc", "method", "params", "id"}
        if extra:
            raise RpcError(ErrorCode.INVALID_REQUEST, f"unknown member(s): {', '.join(sorted(extra))}")
        route = self.routes.get(method)
        if route is None:
            raise RpcError(ErrorCode.METHOD_NOT_FOUND, f"unknown method {method!r}",
                           {"methods": sorted(self.routes)})
        raw = message.get("params", {})
        if not isinstance(raw, dict):
            raise RpcError(ErrorCode.INVALID_PARAMS, "params must be an object", {"field": "params"})
        try:
            params = route.spec.params.model_validate(raw)
        except ValidationError as exc:
            errors = _field_errors(exc)
            raise RpcError(ErrorCode.INVALID_PARAMS, f"{errors[0]['field']}: {errors[0]['message']}",
                           {"field": errors[0]["field"], "errors": errors}) from None
        return route, params


def _error(request_id: Any, exc: RpcError) -> dict[str, Any]:
    return {"jsonrpc": "2.0", "id": request_id, "error": exc.to_json()}


class SocketInUse(Exception):
    pass


def lock_socket_path(path: str) -> int:
    """Hold ``path``.lock for the daemon's life, so two daemons starting at once cannot both take the socket."""
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    fd = os.open(path + ".lock", os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise SocketInUse(f"another tetherd is already serving {path}") from None
    return fd


class SocketGroupRefused(Exception):
    """The daemon's user may not give its socket to ``server.socket_group``: a restart cannot fix that."""


def bind_unix_socket(path: str, mode: int = 0o660, group: int | None = None) -> socket.socket:
    """Bind ``path`` (the caller holds its lock): refuse when another daemon answers there, replace a stale
    socket file left by a crash. ``group`` owns the socket file when given. A socket that cannot be set up is
    closed and its file removed, so a failed start leaves nothing behind."""
    if os.path.exists(path):
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            probe.connect(path)
        except (ConnectionRefusedError, FileNotFoundError):
            log.info("removing stale socket %s", path)
            with contextlib.suppress(FileNotFoundError):
                os.unlink(path)
        except OSError as exc:
            raise SocketInUse(f"{path} exists and is not a usable socket: {exc.strerror}") from None
        else:
            raise SocketInUse(f"another tetherd is already serving {path}")
        finally:
            probe.close()
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        sock.bind(path)
    except OSError as exc:
        sock.close()
        raise SocketInUse(f"cannot bind {path}: {exc.strerror}") from None
    try:
        _set_up(sock, path, mode, group)
    except BaseException:
        sock.close()
        with contextlib.suppress(FileNotFoundError):
            os.unlink(path)
        raise
    sock.setblocking(False)
    return sock


def _set_up(sock: socket.socket, path: str, mode: int, group: int | None) -> None:
    if group is not None:
        try:
            os.chown(path, -1, group)
        except PermissionError as exc:
            raise SocketGroupRefused(
                f"uid {os.getuid()} may not give {path} to gid {group} ({exc.strerror}): the daemon's user must "
                "be a member of that group (under systemd the socket unit's SocketGroup= sets the group instead)"
            ) from None
    try:
        os.chmod(path, mode)
        sock.listen(128)
    except OSError as exc:
        raise SocketInUse(f"cannot listen on {path}: {exc.strerror}") from None
