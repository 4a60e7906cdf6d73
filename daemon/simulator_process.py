"""``tetherd --sim`` runs the protocol simulators in a process of their own, so that they behave like devices: a
stall of the simulators is a device gone quiet to the daemon's transports (a link fault with its reason), a stall
of the daemon is the daemon's, and neither holds up the other.

``SimulatorProcess`` is the daemon's side: the interface of ``SimulatorHost`` (inject and faults are coroutines
here), each call a request over the channel to a child (``python -m tether.daemon.simulator_process``, started as
tetherd's other helpers are: ``spawn.Child``) that runs a ``SimulatorHost`` on its own event loop (uvloop when
installed) and logs to the same stderr. The child ends when tetherd goes (EOF, or the kernel's PR_SET_PDEATHSIG).
A child that dies is logged as an error; its devices are gone, and their transports fault on their own, as on
hardware. The next ``reload`` starts a new child with new simulators.

Requests are ``(method, args)``; replies ``("ok", value)`` or an error's kind and what rebuilds it.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import shutil
import socket
import sys
import tempfile
from dataclasses import dataclass
from typing import Any

from tether.daemon.channel import Channel, ChannelClosed
from tether.daemon.logs import setup_logging
from tether.daemon.settings import Settings, SettingsError
from tether.daemon.simulators import Prepared, SimulatorHost
from tether.daemon.spawn import DEVICE_NICE, SIMULATOR_MODULE, Child, Spawned, become_child

log = logging.getLogger(__name__)

#: How long a request may take (starting a physics model included) before the child is taken for hung and killed.
CALL_TIMEOUT_S = 30.0
#: Stopping: how long the child may take to stop its simulators, then to exit on EOF, before it is killed.
STOP_TIMEOUT_S = 1.0
EXIT_TIMEOUT_S = 0.5


class SimulatorsGone(LookupError):
    """The simulator process is not there (it died, was killed or never started): nothing to inject into."""


@dataclass(frozen=True)
class RemotePrepared:
    settings: Settings  # what the daemon runs: simulated transports point at the child's simulators
    token: int  # the child's name for its ``Prepared``


# ----- the daemon's side -----------------------------------------------------------------------------------------


def _gone(child: Child) -> str:
    return f"the simulator process (pid {child.pid}) is gone: {child.exit_reason()}"


class SimulatorProcess:
    def __init__(self, early: tuple[Spawned, str] | None = None) -> None:
        """``early``: the process tetherd started first thing, and its folder, to use before starting one."""
        self._early = early
        self.child: Child | None = None
        self.folder: str | None = None  # the child's temporary files (its ptys' links): removed once it ended
        self._watch: asyncio.Task[None] | None = None
        self._lock = asyncio.Lock()  # one request at a time
        self._stopping = False
        self._gone: str | None = None  # why the child is not there

    @property
    def pid(self) -> int | None:
        return self.child.pid if self.child is not None else None

    def alive(self) -> bool:
        return self.child is not None and self.child.process.returncode is None

    async def _spawn(self) -> None:
        if self.child is not None:
            log.warning("starting a new simulator process (%s)", self._gone or "the last one was stopped")
            self._cleanup()
        # The simulators stand for devices with processors of their own: where permitted they run ahead of
        # tetherd's soft side (DEVICE_NICE), behind the core, so that a busy host shows as the host's stall.
        if self._early is not None:
            (spawned, self.folder), self._early = self._early, None
        else:
            self.folder = tempfile.mkdtemp(prefix="tether-sim-")
            spawned = Spawned(SIMULATOR_MODULE, self.folder, nice=DEVICE_NICE)
        self.child = await spawned.attach()
        self._gone, self._stopping = None, False
        self._watch = asyncio.get_running_loop().create_task(self._watch_exit(self.child), name="simulator-process")
        log.info("simulators run in process %d at %s", self.child.pid, spawned.niced)

    async def _watch_exit(self, child: Child) -> None:
        await child.process.wait()
        if self._stopping:
            return
        self._gone = _gone(child)
        log.error("%s; every simulated device went with it, and their transports fault when their links do",
                  self._gone)
        child.channel.close()
        self._cleanup()

    async def _call(self, method: str, *args: object) -> Any:
        async with self._lock:
            child = self.child
            if child is None:
                raise SimulatorsGone(self._gone or "the simulator process is not running")
            if not self.alive():  # its exit may be seen here before _watch_exit has run and said why
                raise SimulatorsGone(self._gone or _gone(child))
            try:
                async with asyncio.timeout(CALL_TIMEOUT_S):
                    child.channel.send((method, args))
                    reply = await child.channel.receive()
            except TimeoutError:
                self._gone = f"the simulator process (pid {child.pid}) did not answer {method} within " \
                             f"{CALL_TIMEOUT_S:g} s: killed"
                log.error("%s", self._gone)
                await self._end()
                raise SimulatorsGone(self._gone) from None
            except ChannelClosed:  # the child is going: say how it went
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(EXIT_TIMEOUT_S):
                        await child.process.wait()
                raise SimulatorsGone(self._gone or _gone(child)) from None
        return _unwrap(reply)

    async def prepare(self, settings: Settings, source: str = "--sim") -> RemotePrepared:
        if not self.alive():
            await self._spawn()
        try:
            token, simulated = await self._call("prepare", settings, source)
        except SimulatorsGone as exc:
            raise SettingsError(source, [("transports", f"the simulators did not start: {exc}")]) from None
        assert isinstance(simulated, Settings)
        return RemotePrepared(simulated, token)

    async def commit(self, prepared: RemotePrepared) -> None:
        await self._quietly("commit", prepared.token)

    async def discard(self, prepared: RemotePrepared) -> None:
        await self._quietly("discard", prepared.token)

    async def _quietly(self, method: str, *args: object) -> None:
        """Commit and discard have nothing left to do once the child is gone (which was logged when it went)."""
        with contextlib.suppress(SimulatorsGone):
            await self._call(method, *args)

    async def inject(self, transport: str, fault: str, address: int | str | None, value: float | None) -> str:
        detail: str = await self._call("inject", transport, fault, address, value)
        return detail

    async def faults(self) -> dict[str, dict[str, str]]:
        if not self.alive():
            return {}  # nothing is simulated any more
        faults: dict[str, dict[str, str]] = await self._call("faults")
        return faults

    async def state(self) -> dict[str, dict[str, Any]]:
        if not self.alive():
            return {}
        state: dict[str, dict[str, Any]] = await self._call("state")
        return state

    async def stop(self) -> None:
        """Stop the simulators and the child, within STOP_TIMEOUT_S + EXIT_TIMEOUT_S."""
        self._stopping = True  # its exit is no news now
        if self.alive():
            with contextlib.suppress(SimulatorsGone, TimeoutError):
                async with asyncio.timeout(STOP_TIMEOUT_S):
                    await self._call("stop")
        await self._end()

    async def _end(self) -> None:
        """The child goes: EOF, then SIGKILL after EXIT_TIMEOUT_S."""
        self._stopping = True
        if self.child is not None:
            self.child.channel.close()
            await self.child.stop(EXIT_TIMEOUT_S)
        if self._watch is not None:
            self._watch.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._watch
            self._watch = None
        self._cleanup()

    def _cleanup(self) -> None:
        if self.folder is not None:
            shutil.rmtree(self.folder, ignore_errors=True)
            self.folder = None


def _unwrap(reply: tuple[Any, ...]) -> Any:
    kind, *rest = reply
    if kind == "ok":
        return rest[0]
    if kind == "settings":
        raise SettingsError(rest[0], rest[1])
    if kind == "lookup":
        raise LookupError(rest[0])
    if kind == "value":
        raise ValueError(rest[0])
    raise RuntimeError(f"simulator process: {rest[0]}")


# ----- the child -------------------------------------------------------------------------------------------------


class _Child:
    def __init__(self) -> None:
        self.host = SimulatorHost(slcan=True)
        self.prepared: dict[int, Prepared] = {}
        self.tokens = itertools.count(1)

    async def handle(self, method: str, args: tuple[Any, ...]) -> Any:
        if method == "prepare":
            settings, source = args
            logging.getLogger("tether").setLevel(settings.logging.level)
            prepared = await self.host.prepare(settings, source)
            token = next(self.tokens)
            self.prepared[token] = prepared
            return token, prepared.settings
        if method == "commit":
            await self.host.commit(self.prepared.pop(args[0]))
            return None
        if method == "discard":
            await self.host.discard(self.prepared.pop(args[0]))
            return None
        if method == "inject":
            return self.host.inject(*args)
        if method == "faults":
            return self.host.faults()
        if method == "state":
            return self.host.state()
        raise ValueError(f"no request {method!r}")

    async def serve(self, channel: Channel) -> None:
        try:
            while True:
                try:
                    method, args = await channel.receive()
                except ChannelClosed:
                    return  # tetherd went
                if method == "stop":
                    await self.stop()
                    channel.send(("ok", None))
                    await channel.drain()
                    return
                try:
                    reply: tuple[Any, ...] = ("ok", await self.handle(method, args))
                except SettingsError as exc:
                    reply = ("settings", exc.source, exc.errors)
                except LookupError as exc:
                    reply = ("lookup", str(exc))
                except ValueError as exc:
                    reply = ("value", str(exc))
                except Exception as exc:
                    log.exception("simulator request %s", method)
                    reply = ("error", f"{type(exc).__name__}: {exc}")
                channel.send(reply)
                await channel.drain()
        finally:
            await self.stop()

    async def stop(self) -> None:
        for prepared in self.prepared.values():
            await self.host.discard(prepared)
        self.prepared = {}
        await self.host.stop()


async def _serve(sock: socket.socket) -> None:
    await _Child().serve(await Channel.over(sock))


def main(argv: list[str] | None = None) -> int:
    fd, folder = sys.argv[1:] if argv is None else argv
    sock = socket.socket(fileno=int(fd))
    become_child()  # it ends when tetherd says stop, or goes away
    tempfile.tempdir = folder  # the simulators' ptys' links go where tetherd removes them
    listener = setup_logging("INFO")
    try:
        try:
            import uvloop
        except ImportError:
            asyncio.run(_serve(sock))
        else:
            uvloop.run(_serve(sock))
    finally:
        shutil.rmtree(folder, ignore_errors=True)
        listener.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
