"""The asyncio client of tetherd's socket, used by tetherctl and the tests.

One connection carries many concurrent calls: a background reader matches replies to calls by id (they may
arrive out of order) and hands notifications to the subscription they belong to. Where the socket is and the
errors of a connection live in tether.protocol.connect (with a blocking one-call client), and are re-exported here.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import os
from abc import ABC, abstractmethod
from collections import Counter
from collections.abc import Callable
from types import TracebackType
from typing import Any, Self, TypeVar

from pydantic import BaseModel, ValidationError

from tether.protocol.connect import (
    ConnectError,
    ConnectionLost,
    ProtocolError,
    client_socket_path,
    default_socket_path,
    reply_result,
)
from tether.protocol.errors import RpcError
from tether.protocol.framing import DEFAULT_MAX_FRAME_BYTES, FrameTooLarge, decode, encode, read_frame
from tether.protocol.messages import METHODS, Notification, SubscribeParams, SubscribeResult

__all__ = ["Client", "ConnectError", "ConnectionLost", "ProtocolError", "Subscription", "client_socket_path",
           "default_socket_path", "parse"]

T = TypeVar("T")
M = TypeVar("M", bound=BaseModel)

DEFAULT_QUEUE_SIZE = 256


def parse(model: type[M], data: Any, what: str) -> M:
    """``data`` validated as ``model``; ProtocolError names ``what`` and the offending fields."""
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        fields = "; ".join(f"{'.'.join(map(str, e['loc'])) or '<root>'}: {e['msg']}" for e in exc.errors())
        raise ProtocolError(f"{what} does not match {model.__name__}: {fields}") from None


def _params_json(params: dict[str, Any] | BaseModel | None) -> dict[str, Any]:
    if params is None:
        return {}
    if isinstance(params, BaseModel):
        return params.model_dump(mode="json")
    return params


class _ClosedOnExit(ABC):
    """``async with`` closes it."""

    @abstractmethod
    async def close(self) -> None: ...

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        await self.close()


class Subscription(_ClosedOnExit):
    """An async iterator of the notifications of one subscription.

    The queue is bounded so a slow consumer cannot grow memory or stall the connection: when it is full the
    oldest notification is dropped, and the count is carried into ``missed`` of the next one on that topic.
    """

    def __init__(self, client: Client, subscription: int, topics: list[str], queue_size: int) -> None:
        self._client = client
        self.id = subscription
        self.topics = topics
        self.dropped = 0  # notifications this client dropped (the server's coalescing is in `missed`)
        # None is the end marker, queued behind the notifications that arrived before the end.
        self._queue: asyncio.Queue[Notification | None] = asyncio.Queue(maxsize=queue_size)
        self._carry: Counter[str] = Counter()
        self._ended = False
        self._end: BaseException = StopAsyncIteration()

    def _push(self, item: Notification | None) -> None:
        if self._queue.full():
            oldest = self._queue.get_nowait()
            if oldest is not None:
                self.dropped += 1
                self._carry[oldest.topic] += oldest.missed + 1
        self._queue.put_nowait(item)

    def _finish(self, error: BaseException | None) -> None:
        if self._ended:
            return
        self._ended = True
        if error is not None:
            self._end = error
        self._push(None)

    def __aiter__(self) -> Self:
        return self

    async def __anext__(self) -> Notification:
        if self._ended and self._queue.empty():
            raise self._end
        note = await self._queue.get()
        if note is None:
            raise self._end
        if carried := self._carry.pop(note.topic, 0):
            note = note.model_copy(update={"missed": note.missed + carried})
        return note

    async def close(self) -> None:
        """Unsubscribe; iteration ends once the notifications already received are consumed."""
        if self._ended:
            return
        self._finish(None)
        await self._client._unsubscribe(self.id)


class Client(_ClosedOnExit):
    """A connection to tetherd. Use ``await Client.connect(path)``, preferably as an async context manager."""

    def __init__(
        self, path: str, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, max_frame_bytes: int
    ) -> None:
        self.path = path
        self._reader = reader
        self._writer = writer
        self._max_frame_bytes = max_frame_bytes
        self._ids = itertools.count(1)
        # Each pending call has its future and the conversion the reader applies to the result before
        # resolving it; subscribe uses that to register its queue before any later notification is read.
        self._pending: dict[int, tuple[asyncio.Future[Any], Callable[[dict[str, Any]], Any]]] = {}
        self._subscriptions: dict[int, Subscription] = {}
        self._lost: str | None = None
        self._read_task = asyncio.create_task(self._read_loop(), name=f"tether-client-reader {path}")

    @classmethod
    async def connect(cls, path: str | os.PathLike[str], *, max_frame_bytes: int = DEFAULT_MAX_FRAME_BYTES) -> Client:
        path = os.fspath(path)
        try:
            # read_frame needs the stream's buffer limit above the frame limit.
            reader, writer = await asyncio.open_unix_connection(path, limit=max_frame_bytes + 1)
        except OSError as exc:
            raise ConnectError(path, exc) from exc
        return cls(path, reader, writer, max_frame_bytes)

    async def call(
        self, method: str, params: dict[str, Any] | BaseModel | None = None, *, timeout: float | None = 30.0
    ) -> dict[str, Any]:
        """The result of ``method``; raises RpcError for an error reply, ConnectionLost, or TimeoutError."""
        result: dict[str, Any] = await self._request(method, params, timeout, lambda result: result)
        return result

    async def call_typed(
        self,
        method: str,
        params: dict[str, Any] | BaseModel | None,
        result_model: type[M],
        *,
        timeout: float | None = 30.0,
    ) -> M:
        """The result of ``method`` validated as ``result_model`` (which must be the registered one)."""
        spec = METHODS.get(method)
        if spec is not None and not issubclass(result_model, spec.result):
            raise TypeError(f"{method} returns {spec.result.__name__}, not {result_model.__name__}")
        return parse(result_model, await self.call(method, params, timeout=timeout), f"reply to {method}")

    async def subscribe(
        self,
        topics: list[str],
        rate_hz: float = 10.0,
        *,
        queue_size: int = DEFAULT_QUEUE_SIZE,
        timeout: float | None = 30.0,
    ) -> Subscription:
        def register(result: dict[str, Any]) -> Subscription:
            reply = parse(SubscribeResult, result, "reply to subscribe")
            subscription = Subscription(self, reply.subscription, reply.topics, queue_size)
            self._subscriptions[reply.subscription] = subscription
            return subscription

        params = SubscribeParams(topics=topics, rate_hz=rate_hz)
        subscription: Subscription = await self._request("subscribe", params, timeout, register)
        return subscription

    async def _unsubscribe(self, subscription: int) -> None:
        self._subscriptions.pop(subscription, None)
        # A lost connection has ended the subscription on the server already.
        with contextlib.suppress(ConnectionLost):
            await self.call("unsubscribe", {"subscription": subscription})

    async def close(self) -> None:
        self._read_task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self._read_task
        self._fail("the client closed the connection")
        self._writer.close()
        with contextlib.suppress(OSError):
            await self._writer.wait_closed()

    async def _request(
        self,
        method: str,
        params: dict[str, Any] | BaseModel | None,
        timeout: float | None,
        on_result: Callable[[dict[str, Any]], T],
    ) -> T:
        if self._lost is not None:
            raise ConnectionLost(self._lost)
        request_id = next(self._ids)
        future: asyncio.Future[T] = asyncio.get_running_loop().create_future()
        self._pending[request_id] = (future, on_result)
        message = {"jsonrpc": "2.0", "id": request_id, "method": method, "params": _params_json(params)}
        try:
            async with asyncio.timeout(timeout):
                try:
                    self._writer.write(encode(message))
                    await self._writer.drain()
                except OSError as exc:
                    raise ConnectionLost(f"connection to tetherd at {self.path} lost: {exc}") from exc
                return await future
        except TimeoutError:
            raise TimeoutError(f"tetherd did not answer {method} within {timeout:g} s") from None
        finally:
            self._pending.pop(request_id, None)

    async def _read_loop(self) -> None:
        reason = f"tetherd closed the connection at {self.path}"
        try:
            while (frame := await read_frame(self._reader, self._max_frame_bytes)) is not None:
                if frame.strip():
                    self._dispatch(decode(frame))
        except FrameTooLarge as exc:
            # The lost frame may be any call's reply; failing them all beats leaving one hanging.
            reason = f"tetherd sent a message over the client's {exc.limit}-byte limit"
        except RpcError as exc:
            reason = f"tetherd sent a malformed message: {exc.message}"
        except OSError as exc:
            reason = f"connection to tetherd at {self.path} lost: {exc}"
        self._fail(reason)

    def _dispatch(self, message: Any) -> None:
        # Whatever cannot be routed belongs to nobody and is dropped: replies to calls that timed out,
        # notifications of closed subscriptions, server methods this client does not know.
        if not isinstance(message, dict):
            return
        if message.get("method") == "notify":
            try:
                note = Notification.model_validate(message.get("params"))
            except ValidationError:
                return
            subscription = self._subscriptions.get(note.subscription)
            if subscription is not None:
                subscription._push(note)
            return
        request_id = message.get("id")
        entry = self._pending.pop(request_id, None) if isinstance(request_id, int) else None
        if entry is None or entry[0].done():
            return
        future, on_result = entry
        try:
            future.set_result(on_result(reply_result(message)))
        except (RpcError, ProtocolError) as exc:
            future.set_exception(exc)

    def _fail(self, reason: str) -> None:
        """End every pending call and subscription: the connection is gone."""
        if self._lost is not None:
            return
        self._lost = reason
        for future, _ in self._pending.values():
            if not future.done():
                future.set_exception(ConnectionLost(reason))
        self._pending.clear()
        for subscription in self._subscriptions.values():
            subscription._finish(ConnectionLost(reason))
        self._subscriptions.clear()
