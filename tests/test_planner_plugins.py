"""A planner adds its own methods and topics; the daemon serves them like its own."""

from __future__ import annotations

import asyncio
import socket
import tempfile
from typing import Any

import pytest
from pydantic import BaseModel

from tests.core_util import InProcessCore
from tests.machine_util import two_axis_settings
from tether.daemon import machine as machine_module
from tether.daemon import service as service_module
from tether.daemon.server import bind_unix_socket
from tether.daemon.service import Service
from tether.planners.base import JobError, PlannerMethod
from tether.planners.sweep import SweepPlanner
from tether.protocol.client import Client
from tether.protocol.errors import ErrorCode, RpcError


class NudgeParams(BaseModel):
    mm: float


class NudgeResult(BaseModel):
    nudged_mm: float


class NudgePlanner(SweepPlanner):
    """A sweep planner with one extra method and one extra topic, as a third-party planner would add them."""

    total_mm = 0.0

    def methods(self) -> dict[str, PlannerMethod]:
        async def nudge(params: BaseModel) -> BaseModel:
            assert isinstance(params, NudgeParams)
            if params.mm > 10:
                raise JobError("a nudge is at most 10 mm", data={"field": "mm"})
            self.total_mm += params.mm
            return NudgeResult(nudged_mm=self.total_mm)

        return {"nudge": PlannerMethod(NudgeParams, NudgeResult, "control", "move a little", nudge)}

    def topics(self) -> dict[str, Any]:
        return {"nudges": lambda: {"total_mm": self.total_mm}}


def test_planner_methods_and_topics_are_served(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(machine_module, "planner_class", lambda name: NudgePlanner)
    monkeypatch.setattr(service_module, "planner_class", lambda name: NudgePlanner)
    path = tempfile.mkdtemp(prefix="tp", dir="/tmp") + "/t.sock"

    async def scenario() -> None:
        # The core on the test's event loop, so that it sees the planner this test defines.
        service = Service(two_axis_settings(), "<test>", launch_core=InProcessCore())
        sock: socket.socket = bind_unix_socket(path)
        running = asyncio.get_running_loop().create_task(service.run(sock, watch=False))
        client = await Client.connect(path)
        try:
            assert await client.call("nudge", {"mm": 2.5}) == {"nudged_mm": 2.5}
            with pytest.raises(RpcError) as caught:
                await client.call("nudge", {"mm": 11})
            assert caught.value.code == ErrorCode.JOB_ERROR and caught.value.data == {"field": "mm"}
            with pytest.raises(RpcError) as bad:
                await client.call("nudge", {"mm": "far"})
            assert bad.value.code == ErrorCode.INVALID_PARAMS and bad.value.data["field"] == "mm"
            schema = await client.call("schema")
            assert schema["methods"]["nudge"]["access"] == "control"
            subscription = await client.subscribe(["nudges"], rate_hz=50)
            note = await anext(aiter(subscription))
            assert note.topic == "nudges" and note.sample == {"total_mm": 2.5}
            await subscription.close()
        finally:
            await client.close()
            service.request_stop()
            await running
            sock.close()

    asyncio.run(scenario())
