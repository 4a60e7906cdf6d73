"""``tetherd --sim`` runs the protocol simulators in a process of their own, so that they behave like devices: a
stall of the simulators is a device gone quiet to the daemon's transports (a link fault with its reason), a stall
of the daemon is the daemon's, and neither holds up the other.

``SimulatorProcess`` is the daemon's side: the interface of ``SimulatorHost`` (inject and faults are coroutines
here), each call a request over a socketpair to a child (``python -m tether.daemon.simulator_process``) that runs
a ``SimulatorHost`` on its own event loop (uvloop when installed) and logs to the same stderr. The child ends when
the daemon goes: EOF on the channel, and on Linux SIGTERM as the parent dies (PR_SET_PDEATHSIG). A child that
dies is logged as an error; its devices are gone, and their transports fault on link silence as on hardware. The
next ``reload`` starts a new child with new simulators.

Messages are a 4-byte big-endian length and a pickle: requests ``(method, args)``, replies ``("ok", value)`` or
an error kind and what rebuilds it.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import ctypes
import itertools
import logging
import os
import pickle
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from typing import Any

from tether.daemon.logs import setup_logging
from tether.daemon.settings import Settings, SettingsError
from tether.daemon.simulators import Prepared, SimulatorHost
from tether.daemon.spawn import Process

log = logging.getLogger(__name__)

#: How long a request may take (starting a physics model included) before the child is taken for hung and killed.
CALL_TIMEOUT_S = 30.0
#: Stopping: how long the child may take to stop its simulators, then to exit after SIGTERM, before SIGKILL.
STOP_TIMEOUT_S = 1.0
EXIT_TIMEOUT_S = 0.5
PR_SET_PDEATHSIG = 1
_LENGTH = struct.Struct(">I")


class SimulatorsGone(LookupError):
    """The simulator process is not there (it died, was killed or never started): nothing to inject into."""


@dataclass(frozen=True)
class RemotePrepared:
    settings: Settings  # what the daemon runs: simulated transports point at the child's simulators
    token: int  # the child's name for its ``Prepared``


async def _send(writer: asyncio.StreamWriter, message: object) -> None:
    body = pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL)
    writer.write(_LENGTH.pack(len(body)) + body)
    await writer.drain()


async def _receive(reader: asyncio.StreamReader) -> Any:
    """The next message, or None at EOF."""
    try:
        (length,) = _LENGTH.unpack(await reader.readexactly(_LENGTH.size))
        return pickle.loads(await reader.readexactly(length))
    except asyncio.IncompleteReadError:
        return None


def describe_exit(pid: int, code: int) -> str:
    if code < 0:
        return f"the simulator process (pid {pid}) was killed by {signal.Signals(-code).name}"
    return f"the simulator process (pid {pid}) exited with code {code}"


# ----- the daemon's side -----------------------------------------------------------------------------------------


class SimulatorProcess:
    def __init__(self) -> None:
        self.proc: Process | None = None
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None
        self._watch: asyncio.Task[None] | None = None
        self._lock = asyncio.Lock()  # one request at a time
        self._stopping = False
        self._gone: str | None = None  # why the child is not there
        self.folder: str | None = None  # the child's temporary files (its ptys' links); removed when it ends

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc is not None else None

    def alive(self) -> bool:
        return self.proc is not None and self.proc.returncode is None

    async def _spawn(self) -> None:
        if self.proc is not None:
            log.warning("starting a new simulator process (%s)", self._gone or "the last one was stopped")
            self._cleanup()
        self.folder = tempfile.mkdtemp(prefix="tether-sim-")
        ours, theirs = socket.socketpair()
        level = logging.getLevelName(logging.getLogger("tether").getEffectiveLevel())
        try:
            # subprocess, not the event loop's spawn (uvloop's is refused inside the units' system-call filter).
            self.proc = Process(subprocess.Popen(
                [sys.executable, "-m", __name__, "--fd", str(theirs.fileno()), "--parent", str(os.getpid()),
                 "--log-level", level, "--folder", self.folder], pass_fds=(theirs.fileno(),),
                stdin=subprocess.DEVNULL,
                env={**os.environ, "TMPDIR": self.folder},  # the simulators' ptys and links go in this folder
                start_new_session=True))  # the terminal's Ctrl-C is the daemon's to handle, not the devices'
        finally:
            theirs.close()
        self._reader, self._writer = await asyncio.open_unix_connection(sock=ours)
        self._gone, self._stopping = None, False
        self._watch = asyncio.get_running_loop().create_task(self._watch_exit(self.proc), name="simulator-process")
        log.info("simulators run in process %d", self.proc.pid)

    async def _watch_exit(self, proc: Process) -> None:
        code = await proc.wait()
        if self._stopping:
            return
        self._gone = describe_exit(proc.pid, code)
        log.error("%s: every simulated device is gone; their transports fault when their links fall silent",
                  self._gone)
        self._close_channel()

    async def _call(self, method: str, *args: object) -> Any:
        async with self._lock:
            if self._writer is None or self._reader is None or not self.alive():
                raise SimulatorsGone(self._gone or "the simulator process is not running")
            try:
                async with asyncio.timeout(CALL_TIMEOUT_S):
                    await _send(self._writer, (method, args))
                    reply = await _receive(self._reader)
            except TimeoutError:
                self._gone = f"the simulator process (pid {self.pid}) did not answer {method} within " \
                             f"{CALL_TIMEOUT_S:g} s: killed"
                log.error("%s", self._gone)
                await self._end()
                raise SimulatorsGone(self._gone) from None
            except OSError as exc:
                reply = None
                log.debug("simulator channel: %s", exc)
            if reply is None:  # EOF: the child is going; say how it went
                assert self.proc is not None
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(EXIT_TIMEOUT_S):
                        await self.proc.wait()
                raise SimulatorsGone(self._gone or f"the simulator process (pid {self.pid}) closed its channel")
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

    async def stop(self) -> None:
        """Stop the simulators and the child, within STOP_TIMEOUT_S + 3 * EXIT_TIMEOUT_S."""
        self._stopping = True  # its exit is no news now
        if self.alive():
            with contextlib.suppress(SimulatorsGone, TimeoutError):
                async with asyncio.timeout(STOP_TIMEOUT_S):
                    await self._call("stop")
        await self._end()

    async def _end(self) -> None:
        """The child goes: EOF, then SIGTERM, then SIGKILL, each after EXIT_TIMEOUT_S."""
        self._stopping = True
        self._close_channel()
        proc = self.proc
        if proc is not None:
            for end in (None, proc.terminate, proc.kill):
                if proc.returncode is not None:
                    break
                if end is not None:
                    with contextlib.suppress(ProcessLookupError):
                        end()
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(EXIT_TIMEOUT_S):
                        await proc.wait()
        if self._watch is not None:
            self._watch.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._watch
            self._watch = None
        self._cleanup()

    def _close_channel(self) -> None:
        if self._writer is not None:
            self._writer.close()
        self._reader = self._writer = None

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
        raise ValueError(f"no request {method!r}")

    async def serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        while (request := await _receive(reader)) is not None:
            method, args = request
            if method == "stop":
                await self.stop()
                await _send(writer, ("ok", None))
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
            await _send(writer, reply)

    async def stop(self) -> None:
        for prepared in self.prepared.values():
            await self.host.discard(prepared)
        self.prepared = {}
        await self.host.stop()


async def _child_main(sock: socket.socket) -> None:
    child = _Child()
    reader, writer = await asyncio.open_unix_connection(sock=sock)
    terminated = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGHUP):
        loop.add_signal_handler(sig, terminated.set)
    serving = loop.create_task(child.serve(reader, writer))
    waiting = loop.create_task(terminated.wait())
    try:
        await asyncio.wait({serving, waiting}, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for task in (serving, waiting):
            task.cancel()
        await asyncio.gather(serving, waiting, return_exceptions=True)
        await child.stop()
        writer.close()


def _die_with(parent: int) -> None:
    """SIGTERM when the parent goes (Linux: strictly, when the thread that spawned this ends, which is the thread
    of the daemon's event loop); a parent that died before this took is seen by the ppid."""
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0) != 0:
            log.warning("prctl(PR_SET_PDEATHSIG) failed: %s", os.strerror(ctypes.get_errno()))
    if os.getppid() != parent:
        raise SystemExit(f"simulator process: the daemon (pid {parent}) is gone")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="tether.daemon.simulator_process",
                                     description="the protocol simulators of tetherd --sim (tetherd starts this)")
    parser.add_argument("--fd", type=int, required=True, help="the channel to the daemon (a socket)")
    parser.add_argument("--parent", type=int, required=True, help="the daemon's pid: exit when it goes")
    parser.add_argument("--log-level", default="INFO")
    parser.add_argument("--folder", help="the simulators' temporary files: removed at exit")
    args = parser.parse_args(argv)
    listener = setup_logging(args.log_level)
    try:
        _die_with(args.parent)
        sock = socket.socket(fileno=args.fd)
        try:
            import uvloop
        except ImportError:
            pass
        else:
            asyncio.set_event_loop_policy(uvloop.EventLoopPolicy())
        asyncio.run(_child_main(sock))
    finally:
        if args.folder:  # the daemon removes it too, unless it was killed outright
            shutil.rmtree(args.folder, ignore_errors=True)
        listener.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
