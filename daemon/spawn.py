"""Start one of tetherd's own helper processes (the real-time core, the preflight worker) with a channel to it."""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
from typing import Protocol

from tether.daemon.channel import Channel

#: Priority lanes by nice value, tetherd's soft side at 0: the preflight worker behind it (raising the value is
#: always allowed), the simulated devices ahead of it where permitted, behind the core (loop.core_nice, -10).
PREFLIGHT_NICE = 5
DEVICE_NICE = -5

CORE_MODULE = "tether.daemon.core"
SIMULATOR_MODULE = "tether.daemon.simulator_process"
WORKER_MODULE = "tether.daemon.worker"


class ProcessLike(Protocol):
    @property
    def returncode(self) -> int | None: ...

    async def wait(self) -> int: ...


class ChildProcess(Protocol):
    """What tetherd needs of a child: its channel, its exit, a way to end it."""

    @property
    def channel(self) -> Channel: ...

    @property
    def process(self) -> ProcessLike: ...

    @property
    def pid(self) -> int: ...

    def exit_reason(self) -> str: ...

    def kill(self) -> None: ...

    async def stop(self, timeout_s: float) -> None: ...


class Process:
    """A child started with subprocess (whose fork and exec work inside the units' system-call filter, where
    uvloop's spawn is refused), awaited through a pidfd on the event loop."""

    def __init__(self, popen: subprocess.Popen[bytes]) -> None:
        self._popen = popen
        self.pid = popen.pid
        self._exited: asyncio.Future[int] = asyncio.get_running_loop().create_future()
        self._pidfd = os.pidfd_open(popen.pid)
        asyncio.get_running_loop().add_reader(self._pidfd, self._reap)

    def _reap(self) -> None:
        if self._popen.poll() is None:
            return
        loop = asyncio.get_running_loop()
        loop.remove_reader(self._pidfd)
        os.close(self._pidfd)
        if not self._exited.done():
            self._exited.set_result(self._popen.returncode)

    @property
    def returncode(self) -> int | None:
        return self._popen.returncode if self._exited.done() else None

    async def wait(self) -> int:
        return await asyncio.shield(self._exited)

    def kill(self) -> None:
        if not self._exited.done():
            self._popen.kill()


class Spawned:
    """A child started before any event loop runs (tetherd starts its core and simulators first thing, so their
    imports run beside its own); ``attach`` joins it to the running loop as a ``Child``."""

    def __init__(self, module: str, *args: str, nice: int | None = None) -> None:
        """``nice``: the child's lane, set the moment it exists (before its imports, which it then runs at that
        priority); ``niced`` says what it got."""
        self._ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            self.popen = subprocess.Popen([sys.executable, "-m", module, str(theirs.fileno()), *args],
                                          pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL)
        except BaseException:
            self._ours.close()
            raise
        finally:
            theirs.close()
        self.niced = renice(nice, self.popen.pid) if nice is not None else "nice unchanged"

    async def attach(self) -> Child:
        return Child(Process(self.popen), await Channel.over(self._ours))

    def kill(self) -> None:
        """End a child that nothing attached (tetherd failed before it needed it)."""
        with contextlib.suppress(ProcessLookupError):
            self.popen.kill()
        self.popen.wait()
        self._ours.close()


class EarlyChildren:
    """The core's process, the preflight worker's and, under ``--sim``, the simulators' (with the folder for their
    ptys), started before tetherd imports the rest of itself; each is taken once, and what nobody took is ended
    by ``discard``."""

    def __init__(self, core: Spawned | None, simulators: tuple[Spawned, str] | None,
                 worker: Spawned | None = None) -> None:
        self._core = core
        self._simulators = simulators
        self._worker = worker

    @classmethod
    def start(cls, sim: bool) -> EarlyChildren:
        """A child that cannot start now is started later, where its failure is reported with the others."""
        try:
            core = Spawned(CORE_MODULE)
        except OSError:
            return cls(None, None)
        simulators = None
        if sim:
            folder = tempfile.mkdtemp(prefix="tether-sim-")
            try:
                simulators = (Spawned(SIMULATOR_MODULE, folder, nice=DEVICE_NICE), folder)
            except OSError:
                shutil.rmtree(folder, ignore_errors=True)
        try:
            worker: Spawned | None = Spawned(WORKER_MODULE, nice=PREFLIGHT_NICE)
        except OSError:
            worker = None
        return cls(core, simulators, worker)

    def take_worker(self) -> Spawned | None:
        worker, self._worker = self._worker, None
        return worker

    def take_core(self) -> Spawned | None:
        core, self._core = self._core, None
        return core

    def take_simulators(self) -> tuple[Spawned, str] | None:
        simulators, self._simulators = self._simulators, None
        return simulators

    def discard(self) -> None:
        for spawned in (self.take_core(), self.take_worker()):
            if spawned is not None:
                spawned.kill()
        if self._simulators is not None:
            spawned, folder = self._simulators
            spawned.kill()
            shutil.rmtree(folder, ignore_errors=True)
            self._simulators = None


class Child:
    """A child process running ``python -m MODULE FD ...`` and the channel over that socket."""

    def __init__(self, process: Process, channel: Channel) -> None:
        self.process = process
        self.channel = channel

    @classmethod
    async def start(cls, module: str, *args: str, nice: int | None = None) -> Child:
        return await Spawned(module, *args, nice=nice).attach()

    @property
    def pid(self) -> int:
        return self.process.pid

    def exit_reason(self) -> str:
        code = self.process.returncode
        if code is None:
            return "it is still running"
        if code < 0:
            return f"it was killed by {signal.Signals(-code).name}"
        return f"it exited with status {code}"

    def kill(self) -> None:
        with contextlib.suppress(ProcessLookupError):
            self.process.kill()
        self.channel.close()

    async def stop(self, timeout_s: float) -> None:
        """Wait up to ``timeout_s`` for the child to exit by itself, then kill it."""
        try:
            await asyncio.wait_for(self.process.wait(), timeout_s)
        except TimeoutError:
            self.kill()
            await self.process.wait()
        self.channel.close()


def become_child() -> None:
    """In a child: die with tetherd (the kernel kills it when its parent exits), and leave signals to tetherd,
    which stops in a controlled way first (a Ctrl-C or systemd's SIGTERM to the whole group must not cut a child
    short)."""
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


def renice(value: int, pid: int = 0) -> str:
    """Give process ``pid`` (0: this one's calling thread, and the threads it starts later) the nice value
    ``value``; returns what it runs at. Lowering it needs CAP_SYS_NICE or an RLIMIT_NICE that allows it (the
    unit's LimitNICE=)."""
    try:
        os.setpriority(os.PRIO_PROCESS, pid, value)
    except OSError as exc:
        return f"nice {os.getpriority(os.PRIO_PROCESS, pid)} (nice {value} was refused: {exc.strerror})"
    return f"nice {value}"
