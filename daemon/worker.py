"""Preflight in a process of its own: parsing, planning and hashing a program never share an interpreter with the
real-time core or the socket server, and a preflight in progress is cancelled by ending its process.

tetherd keeps one worker warm (its imports done) and sends it (settings, source); it answers with the prepared
job or the JobError's message, line and data.
"""

from __future__ import annotations

import asyncio
import gc
import logging
import socket
import sys

from tether.daemon.channel import Channel, ChannelClosed
from tether.daemon.logs import setup_logging
from tether.daemon.machine import axis_spec
from tether.daemon.plugins import planner_class
from tether.daemon.settings import Settings
from tether.daemon.spawn import PREFLIGHT_NICE, WORKER_MODULE, Child, Spawned, become_child
from tether.planners.base import Job, JobError, JobSource

log = logging.getLogger(__name__)


class PreflightCancelled(Exception):
    """A newer load, a stop or shutdown ended the preflight."""


class PreflightWorker:
    def __init__(self, early: Spawned | None = None) -> None:
        """``early``: the worker tetherd started first thing, to use before starting one."""
        self._early = early
        self._child: Child | None = None
        self._busy: asyncio.Future[Job] | None = None
        self._kind: str | None = None  # the planner whose modules a new worker imports before it is asked

    async def warm(self, kind: str | None = None) -> None:
        """Start the worker ahead of the first load, so that load does not wait for its imports (the planner
        ``kind``'s too: the G-code planner's numpy and scipy took seconds of the first load on a loaded host). It
        runs at PREFLIGHT_NICE from its first instruction: behind the soft side, far behind the core."""
        if kind is not None:
            self._kind = kind
        if self._child is None or self._child.process.returncode is not None:
            early, self._early = self._early, None
            spawned = early if early is not None else Spawned(WORKER_MODULE, nice=PREFLIGHT_NICE)
            self._child = await spawned.attach()
            if self._kind is not None:
                self._child.channel.send(self._kind)  # a planner kind: the worker imports it now

    @property
    def busy(self) -> bool:
        return self._busy is not None

    async def prepare(self, settings: Settings, source: JobSource) -> Job:
        """Prepare ``source`` under ``settings`` in the worker; raises JobError, or PreflightCancelled."""
        if self._busy is not None:
            raise RuntimeError("a preflight is under way")
        await self.warm(settings.planner.kind)
        child = self._child
        assert child is not None
        busy = self._busy = asyncio.get_running_loop().create_future()
        try:
            child.channel.send((settings, source))
            try:
                ok, value = await child.channel.receive()
            except ChannelClosed:
                if busy.cancelled():
                    raise PreflightCancelled("the preflight was cancelled") from None
                await child.process.wait()
                raise JobError(f"the preflight process failed: {child.exit_reason()}") from None
        finally:
            if self._busy is busy:
                self._busy = None
        if ok:
            assert isinstance(value, Job)
            return value
        message, line, data = value
        raise JobError(message, line=line, data=data)

    def cancel(self) -> bool:
        """End a preflight under way (its process); True when there was one."""
        if self._busy is None or self._child is None:
            return False
        self._busy.cancel()
        self._busy = None  # a newer load may start at once; the cancelled one ends when it next runs
        self._child.kill()
        self._child = None
        return True

    async def close(self) -> None:
        self.cancel()
        if self._child is not None:
            # It holds nothing worth finishing; waiting for it to see EOF would wait out its imports if it is
            # still starting (seconds, at nice 5 on a busy host).
            self._child.kill()
            await self._child.process.wait()
            self._child = None


# ----- the worker process -------------------------------------------------------------------------------------


def _prepare(settings: Settings, source: JobSource) -> tuple[bool, object]:
    cls = planner_class(settings.planner.kind)
    planner = cls(cls.Options.model_validate(settings.planner.options), axis_spec(settings))
    try:
        return True, planner.prepare(source)
    except JobError as exc:
        return False, (str(exc), exc.line, exc.data)
    except Exception as exc:  # a planner bug: the daemon reports it and goes on
        log.exception("preflight of %s failed", source.name)
        return False, (f"internal error in the preflight: {exc}", None, {})


async def _serve(sock: socket.socket) -> None:
    channel = await Channel.over(sock)
    while True:
        try:
            message = await channel.receive()
        except ChannelClosed:
            return
        if isinstance(message, str):  # a planner kind: its modules are imported now, before a load waits for them
            planner_class(message).warm()
            # The imports' objects live as long as the worker: out of the collector's generations, a full
            # collection during a preflight walks only what that preflight made (it cost one in four 38 ms).
            gc.freeze()
            continue
        settings, source = message
        logging.getLogger("tether").setLevel(settings.logging.level)
        channel.send(_prepare(settings, source))
        await channel.drain()


def main() -> int:
    sock = socket.socket(fileno=int(sys.argv[1]))
    become_child()
    listener = setup_logging("INFO")
    try:
        asyncio.run(_serve(sock))
    finally:
        listener.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
