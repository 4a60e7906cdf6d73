"""The JSON-RPC 2.0 server on a Unix socket: one JSON text per line (a request, a notification or a batch).

Requests run as tasks, so replies may come out of order (clients match them by id) and a slow request holds up
nobody. Every malformed frame gets an error reply that says what is wrong (a notification gets none, as the spec
says); nothing a client sends can raise out of here.

Fair and bounded, whatever a client does:

- Frames wait in their connection's queue. A dispatcher starts them round-robin across connections, a slice of
  predicted work (SLICE_S) per pass of the event loop, so one pipelining client delays another's request by about
  a slice, not by its whole backlog. At most ``max_in_flight_requests`` of a connection's requests run at once, and
  none while the peer leaves its output unread. A connection whose queue holds ``max_frame_bytes`` is not read
  until it shrinks: its writes block.
- A request's cost is measured: the time each step of its handler takes on the event loop is charged to its
  connection's work budget (``max_work_ms_per_s`` after a burst of ``work_burst_ms``); a connection in debt gets
  -32002 busy until it has paid. The count limit (``max_requests_per_s``) stays on top.
- ``estop`` is started the moment its frame is read, ahead of every queued frame, and no cap, rate or budget
  applies to it.
- Connections: ``max_connections`` in all, of which a reserve only control peers may take (a control peer that
  finds no slot evicts the read-only connection idle longest); ``max_connections_per_uid`` per user (root and the
  daemon's own user excepted); closed after ``idle_timeout_s`` with nothing to do; dropped when the peer takes none
  of its output for ``slow_reader_timeout_s``.
"""

from __future__ import annotations

import asyncio
import contextlib
import fcntl
import logging
import math
import os
import socket
import time
from collections import deque
from collections.abc import Awaitable, Callable, Coroutine, Generator
from dataclasses import dataclass, field
from typing import Any, cast

from pydantic import BaseModel, ValidationError

from tether.daemon.access import AccessPolicy, Level, Peer, allows
from tether.daemon.pubsub import Subscription
from tether.daemon.ratelimit import TokenBucket
from tether.daemon.settings import ServerSection
from tether.protocol.errors import ErrorCode, RpcError
from tether.protocol.framing import FrameTooLarge, decode, encode, read_frame
from tether.protocol.messages import MethodSpec, first_non_finite

log = logging.getLogger(__name__)

#: A client that leaves this much of our output unread is dropped: it is not reading at all.
MAX_UNREAD_BYTES = 16 << 20
#: Output waiting for the peer above which its requests wait (and below a quarter of which they run again).
OUTPUT_HIGH_WATER_BYTES = 256 * 1024
#: Predicted work the dispatcher starts in one pass of the event loop before it lets everything else run.
SLICE_S = 0.001
#: The least a request is predicted to cost (a method not seen yet, a refused frame).
MIN_PREDICTED_S = 20e-6
#: How fast a method's predicted cost follows what its requests measured.
COST_SMOOTHING = 0.2
#: How long a connection's reader may take frames off its socket before it lets the event loop run: long
#: enough to read far ahead for an estop (a frame costs microseconds when it is only queued), short next to a tick.
READ_SLICE_S = 0.0002
#: How often connections are checked for the idle and slow-reader timeouts, at most.
SWEEP_S = 1.0


@dataclass(eq=False)
class Connection:
    writer: asyncio.StreamWriter
    subscriptions: dict[int, Subscription] = field(default_factory=dict)
    tasks: set[asyncio.Task[None]] = field(default_factory=set)
    #: Who is at the other end (SO_PEERCRED when it connected); in-process callers are the daemon itself.
    peer: Peer = field(default_factory=Peer.myself)
    bucket: TokenBucket | None = None  # requests a second; None: not limited (in-process callers)
    work: TokenBucket | None = None  # seconds of daemon time a second
    refused: int = 0
    #: The peer's access when it connected: which connection slots it may take (each request is checked anew).
    level: Level = "control"
    queue: deque[bytes | _Call] = field(default_factory=deque)  # frames not started: raw, or decoded calls
    queued_bytes: int = 0
    running: int = 0
    room: asyncio.Event = field(default_factory=asyncio.Event)  # set while the queue may grow: read on
    output_blocked: bool = False  # the transport holds more output than the high-water mark
    last_active_s: float = field(default_factory=time.monotonic)
    taken_bytes: int = 0  # output the peer had taken at the last sweep
    stalled_since_s: float | None = None  # since when output waits and the peer takes none of it

    def send(self, message: dict[str, Any]) -> None:
        self.send_bytes(encode(message))

    def send_bytes(self, data: bytes) -> None:
        if self.writer.is_closing():
            return
        if self.writer.transport.get_write_buffer_size() > MAX_UNREAD_BYTES:
            log.warning("dropping a client that reads nothing")
            self.writer.close()
            return
        self.writer.write(data)

    @property
    def busy(self) -> bool:
        """Requests queued or running, or subscriptions sending: not idle."""
        return bool(self.queue or self.running or self.subscriptions)


class CountingWriter(asyncio.StreamWriter):
    """A StreamWriter that counts what it is given: less what still waits in the transport, that is what the peer
    has taken (into its socket buffer), which tells a slow reader from one that reads nothing."""

    written_bytes = 0

    def write(self, data: bytes | bytearray | memoryview) -> None:
        super().write(data)
        self.written_bytes += len(data)

    def taken_bytes(self) -> int:
        return self.written_bytes - self.transport.get_write_buffer_size()


class _Protocol(asyncio.StreamReaderProtocol):
    """One connection: a stream whose writer counts, whose output high-water mark gates its requests."""

    def __init__(self, server: Server, limit: int) -> None:
        self._in = asyncio.StreamReader(limit=limit)
        super().__init__(self._in)
        self._owner = server
        self._serving: asyncio.Task[None] | None = None
        self.conn: Connection | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        super().connection_made(transport)
        stream = cast(asyncio.WriteTransport, transport)
        stream.set_write_buffer_limits(high=OUTPUT_HIGH_WATER_BYTES, low=OUTPUT_HIGH_WATER_BYTES // 4)
        loop = asyncio.get_running_loop()
        writer = CountingWriter(stream, self, self._in, loop)
        self._serving = loop.create_task(self._owner._serve(self._in, writer, self))

    def connection_lost(self, exc: Exception | None) -> None:
        super().connection_lost(exc)
        if self.conn is not None:  # whatever its reader waits for (room in its queue), the peer is gone
            self._owner._drop(self.conn)

    def pause_writing(self) -> None:
        super().pause_writing()
        if self.conn is not None:
            self.conn.output_blocked = True

    def resume_writing(self) -> None:
        super().resume_writing()
        if self.conn is not None:
            self.conn.output_blocked = False
            self._owner._make_ready(self.conn)


class _Batch:
    """Collects the replies of a batch's calls and sends them as one array when the last is done; nothing when
    every call was a notification."""

    def __init__(self, conn: Connection, size: int) -> None:
        self.conn = conn
        self.left = size
        self.replies: list[bytes] = []

    def deliver(self, reply: bytes | None) -> None:
        if reply is not None:
            self.replies.append(reply)
        self.left -= 1
        if self.left == 0 and self.replies:
            self.conn.send_bytes(b"[" + b",".join(self.replies) + b"]\n")


@dataclass(eq=False)
class _Call:
    """One request or notification: a frame, or one element of a batch."""

    conn: Connection
    message: Any  # the decoded JSON, or the RpcError its frame gave
    size: int  # its share of the frame's bytes, held in the connection's queue
    batch: _Batch | None = None

    @property
    def method(self) -> str:
        method = self.message.get("method") if isinstance(self.message, dict) else None
        return method if isinstance(method, str) else ""

    def deliver(self, reply: bytes | None) -> None:
        if self.batch is not None:
            self.batch.deliver(reply)
        elif reply is not None:
            self.conn.send_bytes(reply + b"\n")


def _calls(conn: Connection, frame: bytes) -> list[_Call]:
    """The calls of one frame: one, or one per element of a batch."""
    try:
        message = decode(frame)
    except RpcError as exc:
        return [_Call(conn, exc, len(frame))]
    if not isinstance(message, list):
        return [_Call(conn, message, len(frame))]
    if not message:
        return [_Call(conn, RpcError(ErrorCode.INVALID_REQUEST, "an empty batch: a batch is an array of at least "
                                     "one request"), len(frame))]
    batch = _Batch(conn, len(message))
    share = len(frame) // len(message) + 1
    return [_Call(conn, element, share, batch) for element in message]


def _may_be_estop(frame: bytes) -> bool:
    """Whether a frame can hold an estop (the method's name, or a \\u escape that could spell it): only these are
    decoded as soon as they are read; the rest wait in the queue as bytes."""
    return b"estop" in frame or b"\\u" in frame


def _size(item: bytes | _Call) -> int:
    return item.size if isinstance(item, _Call) else len(item)


class _Metered:
    """Awaits a coroutine step by step and adds up the CPU time its steps take on the event loop's thread: what it
    costs the daemon, without the time it spends waiting (a worker thread, a device) or the time this process is
    preempted by others (wall time would charge a client for a busy host)."""

    def __init__(self, coro: Coroutine[Any, Any, None]) -> None:
        self._coro = coro
        self.spent_s = 0.0

    def __await__(self) -> Generator[Any, Any, None]:
        sent: Any = None
        thrown: BaseException | None = None
        while True:
            started = time.thread_time()
            try:
                yielded = self._coro.throw(thrown) if thrown is not None else self._coro.send(sent)
            except StopIteration:
                return
            finally:
                self.spent_s += time.thread_time() - started
            try:
                sent, thrown = (yield yielded), None
            except BaseException as exc:  # a cancellation, thrown into the task: pass it on
                sent, thrown = None, exc


Handler = Callable[[BaseModel, Connection], Awaitable[BaseModel]]


@dataclass(frozen=True)
class Route:
    spec: MethodSpec
    handler: Handler


def _field_errors(exc: ValidationError) -> list[dict[str, str]]:
    return [{"field": ".".join(map(str, e["loc"])) or "(params)", "message": e["msg"]} for e in exc.errors()]


def _valid_id(request_id: Any) -> bool:
    """A string, a number or null, as JSON-RPC 2.0 says (fractional and negative numbers included; not one
    beyond the float range, which no reply could carry back)."""
    if isinstance(request_id, float):
        return math.isfinite(request_id)
    return isinstance(request_id, str | int | type(None)) and not isinstance(request_id, bool)


def _check_envelope(message: dict[str, Any]) -> None:
    if message.get("jsonrpc") != "2.0":
        raise RpcError(ErrorCode.INVALID_REQUEST, 'jsonrpc must be "2.0"', {"field": "jsonrpc"})
    if not isinstance(message.get("method"), str):
        raise RpcError(ErrorCode.INVALID_REQUEST, "method must be a string", {"field": "method"})
    extra = set(message) - {"jsonrpc", "method", "params", "id"}
    if extra:
        raise RpcError(ErrorCode.INVALID_REQUEST, f"unknown member(s): {', '.join(sorted(extra))}")
    if not isinstance(message.get("params", {}), dict | list):
        raise RpcError(ErrorCode.INVALID_REQUEST, "params must be an object (or an array)", {"field": "params"})


class Server:
    def __init__(self, routes: dict[str, Route], *, max_frame_bytes: int, max_connections: int) -> None:
        self.routes = routes
        self.max_frame_bytes = max_frame_bytes
        self.max_connections = max_connections
        self.connections: set[Connection] = set()
        self._server: asyncio.Server | None = None
        self.policy: AccessPolicy | None = None
        #: The rest of [server] (rates, budgets, caps, timeouts), taken from the settings by access_from.
        self.limits = ServerSection()
        self._ready: dict[Connection, None] = {}  # connections with a request to start, in round-robin order
        self._dispatching = False
        self._cost_s: dict[str, float] = {}  # predicted cost of a request, by method
        self._sweeper: asyncio.Task[None] | None = None
        #: Told of every control command once handled: (method, params, peer uid, peer pid, refusal or None).
        self.on_command: Callable[[str, dict[str, Any], int, int, str | None], None] | None = None

    def access_from(self, server: ServerSection) -> None:
        """Take the access policy and the limits from the settings (at start and on every reload); connections
        already open get the new rates and caps at once."""
        self.policy = AccessPolicy.from_settings(server)
        self.limits = server
        self.max_frame_bytes, self.max_connections = server.max_frame_bytes, server.max_connections
        for conn in self.connections:
            self._set_budgets(conn)
            self._make_ready(conn)

    def _set_budgets(self, conn: Connection) -> None:
        limits = self.limits
        if conn.bucket is None or conn.work is None:
            conn.bucket = TokenBucket(limits.max_requests_per_s, limits.request_burst)
            conn.work = TokenBucket(limits.max_work_ms_per_s / 1000.0, limits.work_burst_ms / 1000.0)
        conn.bucket.rate_per_s, conn.bucket.burst = limits.max_requests_per_s, limits.request_burst
        conn.work.rate_per_s, conn.work.burst = limits.max_work_ms_per_s / 1000.0, limits.work_burst_ms / 1000.0

    async def start(self, sock: socket.socket) -> None:
        """Serve on an already bound, listening Unix socket."""
        loop = asyncio.get_running_loop()
        # Built per connection so that a reloaded max_frame_bytes applies to the next client.
        self._server = await loop.create_unix_server(lambda: _Protocol(self, self.max_frame_bytes + 1), sock=sock)
        self._sweeper = loop.create_task(self._sweep(), name="server-sweep")

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
        if self._sweeper is not None:
            self._sweeper.cancel()
        for conn in list(self.connections):
            self._drop(conn)
            for task in conn.tasks:
                task.cancel()
        if self._server is not None:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._server.wait_closed(), 2.0)

    async def answer(self, conn: Connection, frame: bytes) -> None:
        """Answer one frame on ``conn`` now, past the queue and the caps (in-process callers, tests)."""
        await asyncio.gather(*(self._handle(call) for call in _calls(conn, frame)))

    # ----- connections -----------------------------------------------------------------------------------------

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, protocol: _Protocol) -> None:
        peer = Peer.of_connection(writer, "tether socket")
        if peer is None:
            return
        conn = Connection(writer, peer=peer, level=self.policy.level(peer) if self.policy else "control")
        self._set_budgets(conn)
        limit = self.max_frame_bytes
        refusal = self._admit(conn)
        if refusal is not None:
            conn.send(_error(None, RpcError(ErrorCode.BUSY, refusal)))
            writer.close()
            return
        self.connections.add(conn)
        protocol.conn = conn
        conn.room.set()
        try:
            step = time.perf_counter()
            while True:
                await conn.room.wait()
                if conn not in self.connections:
                    break  # closed by the daemon (idle, evicted, shut down): what it still sent is not read
                try:
                    frame = await read_frame(reader, limit)
                except FrameTooLarge as exc:
                    conn.send(_error(None, RpcError(ErrorCode.INVALID_REQUEST, str(exc), {"limit": exc.limit})))
                    continue
                if frame is None:
                    break
                conn.last_active_s = time.monotonic()
                if frame.strip():
                    self._take(conn, frame, limit)
                if time.perf_counter() - step > READ_SLICE_S:  # a backlog of frames never holds the event loop
                    await asyncio.sleep(0)
                    step = time.perf_counter()
        except (ConnectionError, OSError):
            pass  # the client went away mid-frame
        finally:
            # In-flight requests finish (a half-done load is not cut short); their replies go nowhere.
            self._drop(conn)

    def _admit(self, conn: Connection) -> str | None:
        """None when ``conn`` may join (a control peer may take a read-only peer's slot), else why not."""
        limits = self.limits
        if self.policy is not None and not self.policy.is_operator(conn.peer):
            mine = sum(1 for c in self.connections if c.peer.uid == conn.peer.uid)
            if mine >= limits.max_connections_per_uid:
                return (f"too many connections from uid {conn.peer.uid} (limit {limits.max_connections_per_uid}, "
                        "server.max_connections_per_uid)")
        if conn.level == "control":
            if len(self.connections) < self.max_connections:
                return None
            readers = [c for c in self.connections if c.level != "control"]
            if readers:  # idle ones first, then the one quiet longest
                victim = min(readers, key=lambda c: (c.busy, c.last_active_s))
                log.warning("closing a connection of %s to make room for %s, a control peer",
                            victim.peer.describe(), conn.peer.describe())
                victim.send(_error(None, RpcError(ErrorCode.BUSY, "closed to make room for a control peer (all "
                                                  f"{self.max_connections} connections were taken)")))
                self._drop(victim)
                return None
            return f"too many connections (limit {self.max_connections})"
        reserve = min(limits.control_reserve, self.max_connections - 1)
        others = sum(1 for c in self.connections if c.level != "control")
        if len(self.connections) < self.max_connections and others < self.max_connections - reserve:
            return None
        return (f"too many connections (limit {self.max_connections}, of which {reserve} are kept for control "
                "peers: server.reserved_control_connections)")

    def _drop(self, conn: Connection) -> None:
        """Forget a connection: nothing queued on it starts; what runs finishes, its replies going nowhere."""
        self.connections.discard(conn)
        self._ready.pop(conn, None)
        conn.queue.clear()
        conn.queued_bytes = 0
        conn.room.set()
        for sub in conn.subscriptions.values():
            sub.cancel()
        conn.writer.close()

    async def _sweep(self) -> None:
        """Close idle connections and drop peers that take none of their output, a few times per timeout."""
        while True:
            limits = self.limits
            await asyncio.sleep(min(SWEEP_S, limits.idle_timeout_s / 4, limits.slow_reader_timeout_s / 4))
            now = time.monotonic()
            for conn in list(self.connections):
                self._check(conn, now)

    def _check(self, conn: Connection, now: float) -> None:
        limits = self.limits
        if not conn.busy and now - conn.last_active_s > limits.idle_timeout_s:
            log.info("closing an idle connection of %s", conn.peer.describe())
            conn.send(_error(None, RpcError(ErrorCode.BUSY, f"closed: nothing sent for {limits.idle_timeout_s:g} s "
                                            "(server.idle_timeout_s)")))
            self._drop(conn)
            return
        writer = conn.writer
        if not isinstance(writer, CountingWriter):
            return
        taken = writer.taken_bytes()
        if writer.transport.get_write_buffer_size() == 0 or taken != conn.taken_bytes:
            conn.stalled_since_s = None
        elif conn.stalled_since_s is None:
            conn.stalled_since_s = now
        elif now - conn.stalled_since_s >= limits.slow_reader_timeout_s:
            log.warning("dropping %s: it took none of its output for %g s (server.slow_reader_timeout_s)",
                        conn.peer.describe(), limits.slow_reader_timeout_s)
            writer.transport.abort()
            self._drop(conn)
            return
        conn.taken_bytes = taken

    # ----- the queue and the dispatcher ------------------------------------------------------------------------

    def _take(self, conn: Connection, frame: bytes, limit: int) -> None:
        """A frame read: an estop starts at once, anything else joins the connection's queue."""
        if not _may_be_estop(frame):
            self._enqueue(conn, frame, limit)
            return
        for call in _calls(conn, frame):
            if call.method == "estop":
                self._spawn(call)
            else:
                self._enqueue(conn, call, limit)

    def _enqueue(self, conn: Connection, item: bytes | _Call, limit: int) -> None:
        conn.queue.append(item)
        conn.queued_bytes += _size(item)
        if conn.queued_bytes >= limit:
            conn.room.clear()  # stop reading it until the queue shrinks: its writes block
        self._make_ready(conn)

    def _make_ready(self, conn: Connection) -> None:
        """Put ``conn`` in the round when it has a request that may start now."""
        if (conn.queue and conn.running < self.limits.max_in_flight_requests and not conn.output_blocked
                and conn not in self._ready and conn in self.connections):
            self._ready[conn] = None
            if not self._dispatching:
                self._dispatching = True
                asyncio.get_running_loop().call_soon(self._dispatch)

    def _dispatch(self) -> None:
        """Start requests round-robin, one per connection in turn, until a slice of predicted work is started;
        what is left waits for the next pass, after everything else the event loop has to do."""
        self._dispatching = False
        started_s = 0.0
        while self._ready and started_s < SLICE_S:
            conn = next(iter(self._ready))
            del self._ready[conn]
            call = self._next_call(conn)
            started_s += max(MIN_PREDICTED_S, self._cost_s.get(self._cost_key(call), 0.0))
            self._spawn(call)
            self._make_ready(conn)  # to the back of the round
        if self._ready and not self._dispatching:
            self._dispatching = True
            asyncio.get_running_loop().call_soon(self._dispatch)

    def _next_call(self, conn: Connection) -> _Call:
        item = conn.queue.popleft()
        conn.queued_bytes -= _size(item)
        if conn.queued_bytes < self.max_frame_bytes:
            conn.room.set()
        if isinstance(item, _Call):
            return item
        started = time.thread_time()
        first, *rest = _calls(conn, item)
        if conn.work is not None:
            conn.work.charge(time.thread_time() - started)
        conn.queue.extendleft(reversed(rest))  # a batch's other calls are next on this connection
        conn.queued_bytes += sum(call.size for call in rest)
        return first

    def _spawn(self, call: _Call) -> None:
        conn = call.conn
        conn.running += 1
        task = asyncio.get_running_loop().create_task(self._run(call))
        conn.tasks.add(task)
        task.add_done_callback(lambda done: self._finished(conn, done))

    def _finished(self, conn: Connection, task: asyncio.Task[None]) -> None:
        conn.tasks.discard(task)
        conn.running -= 1
        conn.last_active_s = time.monotonic()
        self._make_ready(conn)

    def _cost_key(self, call: _Call) -> str:
        return call.method if call.method in self.routes else ""  # fuzzed method names must not grow the table

    async def _run(self, call: _Call) -> None:
        metered = _Metered(self._handle(call))
        await metered
        if call.conn.work is not None and call.method != "estop":
            call.conn.work.charge(metered.spent_s)
        key = self._cost_key(call)
        before = self._cost_s.get(key)
        self._cost_s[key] = metered.spent_s if before is None else before + COST_SMOOTHING * (metered.spent_s
                                                                                               - before)

    # ----- one call ----------------------------------------------------------------------------------------------

    async def _handle(self, call: _Call) -> None:
        call.deliver(await self._reply(call))

    async def _reply(self, call: _Call) -> bytes | None:
        """The encoded reply to one call; None for a notification, whatever became of it."""
        message = call.message
        if isinstance(message, RpcError):
            return _encoded(_error(None, message))
        if not isinstance(message, dict):
            return _encoded(_error(None, RpcError(ErrorCode.INVALID_REQUEST, "a request must be a JSON object "
                                                  "(a batch: an array of them)")))
        request_id = message.get("id")
        if not _valid_id(request_id):
            return _encoded(_error(None, RpcError(ErrorCode.INVALID_REQUEST, "id must be a string, a number or "
                                                  "null", {"field": "id"})))
        try:
            _check_envelope(message)
        except RpcError as exc:
            return _encoded(_error(request_id, exc))
        try:
            reply = {"jsonrpc": "2.0", "id": request_id, "result": await self._result(call.conn, message)}
        except RpcError as exc:
            reply = _error(request_id, exc)
        except Exception as exc:
            log.exception("request failed: %.200r", message)
            reply = _error(request_id, RpcError(ErrorCode.INTERNAL_ERROR, f"internal error: {exc}"))
        if "id" not in message:
            return None  # a notification: no reply, even to say it failed
        try:
            return _encoded(reply)
        except ValueError as exc:  # a result that is not JSON (NaN): a bug, said as one
            log.error("%s returned what JSON cannot carry: %s", message["method"], exc)
            return _encoded(_error(request_id, RpcError(ErrorCode.INTERNAL_ERROR, f"internal error: {exc}")))

    async def _result(self, conn: Connection, message: dict[str, Any]) -> Any:
        method = message["method"]
        if method != "estop":
            self._within_budget(conn)
        route = self.routes.get(method)
        if route is None or route.spec.access != "control" or self.on_command is None:
            return await self._run_route(conn, method, message)
        raw = message.get("params")
        params = raw if isinstance(raw, dict) else {}
        try:
            result = await self._run_route(conn, method, message)
        except RpcError as exc:
            self.on_command(method, params, conn.peer.uid, conn.peer.pid, exc.message)
            raise
        self.on_command(method, params, conn.peer.uid, conn.peer.pid, None)
        return result

    async def _run_route(self, conn: Connection, method: str, message: dict[str, Any]) -> Any:
        if method in self.routes:  # before params: a refusal says only that
            self._authorize(conn, method, self.routes[method].spec.access)
        route, params = self._validate(message)
        result = await route.handler(params, conn)
        return result.model_dump(mode="json")

    def _within_budget(self, conn: Connection) -> None:
        limits = self.limits
        if conn.bucket is not None and not conn.bucket.take():
            raise RpcError(ErrorCode.BUSY, f"over the request rate of this connection "
                           f"({limits.max_requests_per_s:g}/s, bursts of {limits.request_burst}); estop is never "
                           "limited", {"max_requests_per_s": limits.max_requests_per_s})
        if conn.work is not None and not conn.work.in_credit():
            raise RpcError(ErrorCode.BUSY, f"over the work budget of this connection: its requests took more than "
                           f"{limits.max_work_ms_per_s:g} ms of daemon time a second (bursts of "
                           f"{limits.work_burst_ms:g} ms); estop is never limited",
                           {"max_work_ms_per_s": limits.max_work_ms_per_s})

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
        method = message["method"]
        route = self.routes.get(method)
        if route is None:
            raise RpcError(ErrorCode.METHOD_NOT_FOUND, f"unknown method {method!r}",
                           {"methods": sorted(self.routes)})
        raw = message.get("params", {})
        if not isinstance(raw, dict):
            raise RpcError(ErrorCode.INVALID_PARAMS, "params must be an object: every method takes its "
                           "parameters by name", {"field": "params"})
        bad = first_non_finite(raw)
        if bad is not None:
            reason = "not a finite number (beyond the range of a double)"
            raise RpcError(ErrorCode.INVALID_PARAMS, f"{bad}: {reason}",
                           {"field": bad, "errors": [{"field": bad, "message": reason}]})
        try:
            params = route.spec.params.model_validate(raw)
        except ValidationError as exc:
            errors = _field_errors(exc)
            raise RpcError(ErrorCode.INVALID_PARAMS, f"{errors[0]['field']}: {errors[0]['message']}",
                           {"field": errors[0]["field"], "errors": errors}) from None
        return route, params


def _error(request_id: Any, exc: RpcError) -> dict[str, Any]:
    return {"jsonrpc": "2.0", "id": request_id, "error": exc.to_json()}


def _encoded(message: dict[str, Any]) -> bytes:
    """One reply as JSON, without the newline (a batch joins several into an array)."""
    data: bytes = encode(message)
    return data[:-1]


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
