"""tetherd's side of the real-time core: spawn it, send it commands, follow its snapshots, notice if it dies.

Commands are written the moment they are made (an e-stop waits for nothing tetherd has queued), replies are
matched by number, and every snapshot is handed to ``on_snapshot`` as it arrives.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
from collections.abc import Awaitable, Callable
from typing import Any

from tether.daemon.channel import ChannelClosed
from tether.daemon.settings import Settings
from tether.daemon.snapshot import Snapshot
from tether.daemon.spawn import Child, ChildProcess
from tether.daemon.transports.base import TransportError
from tether.protocol.errors import ErrorCode, RpcError

log = logging.getLogger(__name__)

#: How long the core may take to open its transports and report ready.
START_TIMEOUT_S = 60.0
#: How long closing waits for the core to close its transports and exit.
CLOSE_TIMEOUT_S = 5.0


class CoreGone(Exception):
    """The core process is not running (it crashed, or was never started)."""


Launch = Callable[[Settings], Awaitable[ChildProcess]]


async def spawn_core(settings: Settings) -> ChildProcess:
    return await Child.start("tether.daemon.core", *(("uvloop",) if settings.loop.uvloop else ()))


class EarlyLaunch:
    """A launch that hands out a core spawned ahead of time first (its imports overlap tetherd's start-up), then
    spawns afresh (a core restarted after a crash)."""

    def __init__(self, child: ChildProcess) -> None:
        self._early: ChildProcess | None = child

    async def __call__(self, settings: Settings) -> ChildProcess:
        child, self._early = self._early, None
        return child if child is not None else await spawn_core(settings)

    async def discard(self) -> None:
        """End the early core if nothing took it (tetherd failed before it started the core)."""
        if self._early is not None:
            self._early.kill()
            await self._early.process.wait()
            self._early = None


class CoreLink:
    def __init__(self, on_snapshot: Callable[[Snapshot], None], on_exit: Callable[[str], None],
                 launch: Launch = spawn_core) -> None:
        self._on_snapshot = on_snapshot
        self._on_exit = on_exit
        self._launch = launch
        self._child: ChildProcess | None = None
        self._ids = itertools.count(1)
        self._pending: dict[int, asyncio.Future[Any]] = {}
        self._reader: asyncio.Task[None] | None = None
        self._closing = False
        self.latest: Snapshot | None = None
        self.samples: dict[str, tuple[int, dict[str, Any]]] = {}  # planner topic -> (tick, newest sample)
        self.sequence = 0  # counts the snapshots received: what caches of anything built from them key on

    @property
    def pid(self) -> int | None:
        return self._child.pid if self._child is not None else None

    async def start(self, settings: Settings, source: str) -> Snapshot:
        """Spawn the core with ``settings``; returns its first snapshot once its transports are open."""
        child = self._child = await self._launch(settings)
        self._closing = False
        child.channel.send(("init", settings, source, settings.loop.realtime_priority))
        ready: asyncio.Future[Snapshot] = asyncio.get_running_loop().create_future()
        self._reader = asyncio.get_running_loop().create_task(self._read(child, ready), name="core-reader")
        try:
            self.latest = await asyncio.wait_for(ready, START_TIMEOUT_S)
        except TransportError:
            await child.stop(CLOSE_TIMEOUT_S)
            raise
        except (TimeoutError, CoreGone):
            child.kill()
            await child.process.wait()
            raise CoreGone(f"the real-time core did not start: {child.exit_reason()}") from None
        return self.latest

    async def _read(self, child: ChildProcess, ready: asyncio.Future[Snapshot]) -> None:
        try:
            while True:
                message = await child.channel.receive()
                kind = message[0]
                if kind == "snap":  # a tick's
                    snap = self.latest = message[1]
                    self.sequence += 1
                    for name, sample in snap.samples.items():
                        self.samples[name] = (snap.tick, sample)
                    self._on_snapshot(snap)
                elif kind == "state":  # the machine as a command left it, just before the command's reply
                    self.latest = message[1]
                    self.sequence += 1
                elif kind == "reply":
                    _, request_id, ok, value = message
                    future = self._pending.pop(request_id, None)
                    if future is not None and not future.done():
                        if ok:
                            future.set_result(value)
                        else:
                            code, text, data = value
                            future.set_exception(RpcError(ErrorCode(code), text, data))
                elif kind == "ready" and not ready.done():
                    ready.set_result(message[1])
                elif kind == "failed" and not ready.done():  # it could not build the machine: the reason says why
                    ready.set_exception(TransportError(message[1]))
        except ChannelClosed:
            pass
        await child.process.wait()
        reason = f"the real-time core stopped: {child.exit_reason()}"
        for future in self._pending.values():
            if not future.done():
                future.set_exception(CoreGone(reason))
        self._pending.clear()
        if not ready.done():
            ready.set_exception(CoreGone(reason))
        elif not self._closing:
            log.error("%s", reason)
            self._on_exit(reason)

    def send(self, name: str, *args: Any) -> asyncio.Future[Any]:
        """Send a command now; the future holds its reply (RpcError for a refusal, CoreGone if the core died)."""
        future: asyncio.Future[Any] = asyncio.get_running_loop().create_future()
        if self._child is None or self._child.process.returncode is not None:
            future.set_exception(CoreGone("the real-time core is not running"))
            return future
        request_id = next(self._ids)
        self._pending[request_id] = future
        try:
            self._child.channel.send((request_id, name, args))
        except ChannelClosed as exc:
            self._pending.pop(request_id, None)
            future.set_exception(CoreGone(str(exc)))
        return future

    async def call(self, name: str, *args: Any) -> Any:
        return await self.send(name, *args)

    def tell(self, name: str, *args: Any) -> None:
        """Send a command whose reply nobody waits for; a refusal is logged."""
        def logged(future: asyncio.Future[Any]) -> None:
            if not future.cancelled() and future.exception() is not None:
                log.warning("core command %s: %s", name, future.exception())

        self.send(name, *args).add_done_callback(logged)

    async def close(self) -> None:
        """Ask the core to close its transports and exit; kill it if it does not."""
        child = self._child
        if child is None:
            return
        self._closing = True
        if child.process.returncode is None:
            with contextlib.suppress(TimeoutError, CoreGone, RpcError):
                await asyncio.wait_for(self.send("close"), CLOSE_TIMEOUT_S)
            await child.stop(CLOSE_TIMEOUT_S)
        if self._reader is not None:
            await asyncio.gather(self._reader, return_exceptions=True)
        self._child = None
