"""The service in-process: what happens when the motion loop itself fails."""

from __future__ import annotations

import asyncio
import tempfile

import pytest

from tests.machine_util import sweep, two_axis_settings
from tether.daemon.loop import TickInfo
from tether.daemon.server import bind_unix_socket
from tether.daemon.service import Service
from tether.daemon.settings import parse_settings
from tether.daemon.sim.transport import SimTransport
from tether.daemon.state import Event, State
from tether.daemon.transports.base import LinkState
from tether.planners.base import JobSource
from tether.protocol.client import Client
from tether.protocol.errors import ErrorCode, RpcError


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


def test_clear_while_braking_is_busy_and_leaves_the_drives_alone() -> None:
    path = tempfile.mkdtemp(prefix="ts", dir="/tmp") + "/t.sock"
    # A gentle axis: braking from cruise takes a quarter of a second, time enough to ask for clear meanwhile.
    slow = parse_settings({"axes": {"x": {"kind": "linear", "min_mm": -100.0, "max_mm": 100.0,
                                          "max_speed_mm_s": 50.0, "max_accel_mm_s2": 100.0}}})
    service = Service(slow, "<test>")

    async def scenario() -> None:
        sock = bind_unix_socket(path)
        running = asyncio.get_running_loop().create_task(service.run(sock, watch=False))
        client = await Client.connect(path)
        try:
            await client.call("load", {"program": sweep({"x": 90.0})})
            await client.call("start")
            await asyncio.sleep(1.0)  # cruising at 25 mm/s
            transport = service.machine.slots[0].transport
            assert isinstance(transport, SimTransport)
            transport.vanish("cable unplugged")
            while service.machine.state.state is not State.FAULT:  # the next tick sees it and starts braking
                await asyncio.sleep(0.001)
            assert not service.machine.limiter.at_rest
            with pytest.raises(RpcError) as caught:
                await client.call("clear")
            assert caught.value.code == ErrorCode.BUSY and "braking" in caught.value.message
            assert transport.state is LinkState.FAULTED  # not re-armed while the axes still move
            while not service.machine.limiter.at_rest:
                await asyncio.sleep(0.01)
            assert (await client.call("clear"))["state"] == "ready"
            assert transport.state is LinkState.ACTIVE
        finally:
            await client.close()
            service.request_stop()
            await running
            sock.close()

    asyncio.run(scenario())
