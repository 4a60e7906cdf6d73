"""The service in-process: what happens when the motion loop itself fails."""

from __future__ import annotations

import asyncio
import tempfile

import pytest

from tests.machine_util import sweep, two_axis_settings
from tether.daemon.loop import TickInfo
from tether.daemon.server import bind_unix_socket
from tether.daemon.service import Service
from tether.daemon.state import Event, State
from tether.planners.base import JobSource


def test_a_dead_motion_loop_cuts_the_drives_before_the_error_surfaces() -> None:
    path = tempfile.mkdtemp(prefix="ts", dir="/tmp") + "/t.sock"
    service = Service(two_axis_settings(), "<test>")
    ticks = 0
    real_tick = service._tick

    def failing_tick(info: TickInfo) -> None:
        nonlocal ticks
        ticks += 1
        if ticks == 50:
            raise RuntimeError("loop bug")
        real_tick(info)

    service.loop._tick = failing_tick  # the loop calls this; the machine's own guard cannot catch it

    async def scenario() -> None:
        sock = bind_unix_socket(path)
        running = asyncio.get_running_loop().create_task(service.run(sock, watch=False))
        await asyncio.sleep(0.05)
        await service.machine.load(JobSource(name="t", text=sweep({"x": 90.0})))
        service.machine.fire(Event.START)
        with pytest.raises(RuntimeError, match="loop bug"):
            await asyncio.wait_for(running, 5.0)
        sock.close()

    asyncio.run(scenario())
    assert service.machine.state.state is State.ESTOP
    assert service.machine.state.reason == "the motion loop failed"
