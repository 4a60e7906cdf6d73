"""The real-time core on the test's own event loop, so that a test can reach into its machine.

tetherd runs the core in a process of its own; these tests check what the soft side and the core do together
(a failing loop, a clear while braking), which does not depend on where the core runs.
"""

from __future__ import annotations

import asyncio
import os
import socket

from tether.daemon.channel import Channel
from tether.daemon.core import Core
from tether.daemon.settings import Settings
from tether.daemon.spawn import ChildProcess


class _Task:
    def __init__(self, task: asyncio.Task[None]) -> None:
        self.task = task

    @property
    def returncode(self) -> int | None:
        if not self.task.done():
            return None
        return 1 if self.task.cancelled() or self.task.exception() is not None else 0

    async def wait(self) -> int:
        await asyncio.gather(self.task, return_exceptions=True)
        code = self.returncode
        assert code is not None
        return code


class _InProcessChild:
    def __init__(self, channel: Channel, task: asyncio.Task[None]) -> None:
        self.channel = channel
        self.process = _Task(task)
        self.pid = os.getpid()

    def exit_reason(self) -> str:
        return f"its task ended with {self.process.returncode}"

    def kill(self) -> None:
        self.process.task.cancel()

    async def stop(self, timeout_s: float) -> None:
        try:
            await asyncio.wait_for(self.process.wait(), timeout_s)
        except TimeoutError:
            self.kill()
        self.channel.close()


class InProcessCore:
    """A launcher for Service(..., launch_core=...): ``core`` is the running Core once started."""

    def __init__(self) -> None:
        self.core: Core | None = None

    async def __call__(self, settings: Settings) -> ChildProcess:
        ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)

        async def run() -> None:
            channel = await Channel.over(theirs)
            _, core_settings, source, _ = await channel.receive()
            self.core = Core(channel, core_settings, source)
            try:
                await self.core.run()
            finally:
                channel.close()  # as a process's exit would

        task = asyncio.get_running_loop().create_task(run())
        return _InProcessChild(await Channel.over(ours), task)

    async def started(self) -> Core:
        while self.core is None:
            await asyncio.sleep(0.005)
        return self.core
