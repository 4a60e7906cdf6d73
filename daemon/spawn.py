"""Start one of tetherd's own helper processes (the real-time core, the preflight worker) with a channel to it."""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import os
import signal
import socket
import subprocess
import sys
from typing import Protocol

from tether.daemon.channel import Channel

#: Priority lanes by nice value, tetherd's soft side at 0: the preflight worker behind it (raising the value is
#: always allowed), the simulated devices ahead of it where permitted, behind the core (loop.core_nice, -10).
PREFLIGHT_NICE = 10
DEVICE_NICE = -5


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


class Child:
    """A child process running ``python -m MODULE FD ...`` and the channel over that socket."""

    def __init__(self, process: Process, channel: Channel) -> None:
        self.process = process
        self.channel = channel

    @classmethod
    async def start(cls, module: str, *args: str) -> Child:
        ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            popen = subprocess.Popen([sys.executable, "-m", module, str(theirs.fileno()), *args],
                                     pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL)
        except BaseException:
            ours.close()
            raise
        finally:
            theirs.close()
        return cls(Process(popen), await Channel.over(ours))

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


def renice(value: int) -> str:
    """Give this process (its calling thread, and threads it starts later) the nice value ``value``; returns what
    it runs at. Lowering it needs CAP_SYS_NICE or an RLIMIT_NICE that allows it (the unit's LimitNICE=)."""
    try:
        os.setpriority(os.PRIO_PROCESS, 0, value)
    except OSError as exc:
        return f"nice {os.getpriority(os.PRIO_PROCESS, 0)} (nice {value} was refused: {exc.strerror})"
    return f"nice {value}"
