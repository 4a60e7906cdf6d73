"""The service with its core on the test's event loop: what happens when the motion loop itself fails, and
a clear asked for while the axes still brake."""

from __future__ import annotations

import asyncio
import tempfile

import pytest

from tests.core_util import InProcessCore
from tests.e2e_util import until
from tests.machine_util import sweep, two_axis_settings
from tether.daemon.core import Core
from tether.daemon.loop import TickInfo
from tether.daemon.server import bind_unix_socket
from tether.daemon.service import Service
from tether.daemon.settings import parse_settings
from tether.daemon.sim.transport import SimTransport
from tether.daemon.state import State
from tether.daemon.transports.base import LinkState
from tether.protocol.client import Client
from tether.protocol.errors import ErrorCode, RpcError


def test_a_dead_motion_loop_cuts_the_drives_before_the_error_surfaces() -> None:
    path = tempfile.mkdtemp(prefix="ts", dir="/tmp") + "/t.sock"
    launcher = InProcessCore()
    service = Service(two_axis_settings(), "<test>", launch_core=launcher)
    ticks = 0

    async def scenario() -> Core:
        sock = bind_unix_socket(path)
        running = asyncio.get_running_loop().create_task(service.run(sock, watch=False))
        core = await launcher.started()
        real_tick = core._tick

        def failing_tick(info: TickInfo) -> None:
            nonlocal ticks
            ticks += core.machine.state.state is State.RUNNING
            if ticks == 50:
                raise RuntimeError("loop bug")
            real_tick(info)

        core.loop._tick = failing_tick  # the loop calls this; the machine's own guard cannot catch it
        client = await Client.connect(path)
        await client.call("load", {"program": sweep({"x": 90.0})})
        await client.call("start")
        # tetherd starts a new core, in fault with the reason.
        while launcher.core is core:
            await asyncio.sleep(0.01)
        status = await until(lambda: client.call("status"), lambda s: s["state"] == "fault", timeout=10,
                             what="the new core in fault")
        assert "real-time core stopped" in status["reason"]
        await client.close()
        service.request_stop()
        await asyncio.wait_for(running, 10.0)
        sock.close()
        return core

    core = asyncio.run(scenario())
    assert core.machine.state.state is State.ESTOP
    assert core.machine.state.reason == "the motion loop failed"


def test_clear_while_braking_is_busy_and_leaves_the_drives_alone() -> None:
    path = tempfile.mkdtemp(prefix="ts", dir="/tmp") + "/t.sock"
    # A gentle axis: braking from cruise takes a quarter of a second, time enough to ask for clear meanwhile.
    slow = parse_settings({"axes": {"x": {"kind": "linear", "min_mm": -100.0, "max_mm": 100.0,
                                          "max_speed_mm_s": 50.0, "max_accel_mm_s2": 100.0}}})
    launcher = InProcessCore()
    service = Service(slow, "<test>", launch_core=launcher)

    async def scenario() -> None:
        sock = bind_unix_socket(path)
        running = asyncio.get_running_loop().create_task(service.run(sock, watch=False))
        core = await launcher.started()
        await until_served(path)
        client = await Client.connect(path)
        try:
            await client.call("load", {"program": sweep({"x": 90.0})})
            await client.call("start")
            await asyncio.sleep(1.0)  # cruising at 25 mm/s
            transport = core.machine.slots[0].transport
            assert isinstance(transport, SimTransport)
            transport.vanish("cable unplugged")
            while core.machine.state.state is not State.FAULT:  # the next tick sees it and starts braking
                await asyncio.sleep(0.001)
            assert not core.machine.limiter.at_rest
            with pytest.raises(RpcError) as caught:
                await client.call("clear")
            assert caught.value.code == ErrorCode.BUSY and "braking" in caught.value.message
            assert transport.state is LinkState.FAULTED  # not re-armed while the axes still move
            while not core.machine.limiter.at_rest:
                await asyncio.sleep(0.01)
            assert (await client.call("clear"))["state"] == "ready"
            assert transport.state is LinkState.ACTIVE
        finally:
            await client.close()
            service.request_stop()
            await running
            sock.close()

    asyncio.run(scenario())


async def until_served(path: str) -> None:
    """The service serves its socket once the core is up and the interrupted job (none here) is looked at."""
    for _ in range(500):
        try:
            client = await Client.connect(path)
        except OSError:
            await asyncio.sleep(0.01)
            continue
        await client.close()
        return
    raise AssertionError(f"nothing served {path}")
