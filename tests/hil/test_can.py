"""Hardware-in-loop scenarios over direct CAN: the 9-cable G-code printer (examples/printer9-can.toml: 5 ODrive
boards, 9 nodes) prints a program, and CAN faults each end in ``fault`` with the reason, motion stopped, the daemon
answering, the job kept, and ``clear`` then a new start working."""

from __future__ import annotations

import asyncio
import re
from typing import Any

import pytest

from tests.e2e_util import REPO, clear_when_at_rest, run, until
from tests.gcode_util import SQUARE
from tests.hil.conftest import HilDaemon, StartHil
from tether.protocol.client import Client
from tether.protocol.errors import RpcError

pytestmark = [pytest.mark.slow, pytest.mark.hil]

PRINTER9_CAN = REPO / "examples" / "printer9-can.toml"


def long_job(moves: int) -> str:
    """G-code: 10 mm below the effector's home, ``moves`` diagonals of 141 mm across the print area's centre and
    back at 50 mm/s (about 3 s each), which change every cable's length."""
    corners = ["X75 Y55", "X175 Y155"]
    return "\n".join(["G21", "G90", "G1 Z690 F3000", *(f"G1 {corners[k % 2]} F3000" for k in range(moves))]) + "\n"


def winches(st: dict[str, Any]) -> dict[str, Any]:
    found: dict[str, Any] = next(t for t in st["transports"] if t["name"] == "winches")
    return found


async def status(client: Client) -> dict[str, Any]:
    return await client.call("status")


async def wait_state(client: Client, state: str, timeout: float = 15.0) -> dict[str, Any]:
    return await until(lambda: status(client), lambda s: s["state"] == state, timeout=timeout,
                       what=f"state {state!r}")


async def at_rest(client: Client) -> dict[str, Any]:
    return await until(lambda: status(client), lambda s: all(abs(a["velocity"]) < 1e-9 for a in s["axes"]),
                       timeout=10.0, what="every axis at rest")


def test_printer_job_over_can(hil: StartHil) -> None:
    machine = hil(PRINTER9_CAN, simulated=["winches"])

    async def body() -> None:
        async with await machine.client() as client:
            st = await status(client)
            assert (winches(st)["kind"], winches(st)["state"]) == ("odrive_can", "active")
            assert int(winches(st)["max_rate_hz"]) == 713  # 1 Mbit/s, 9 nodes, default cyclic traffic
            await client.call("load", {"program": SQUARE, "name": "can job"})
            await client.call("start")
            await wait_state(client, "running")
            done = await wait_state(client, "idle", timeout=30.0)
            assert done["reason"] is None
            await at_rest(client)
            # The encoder estimates that come back over CAN show every winch where the job left it.
            final = await until(lambda: status(client),
                                lambda s: all(abs(a["feedback"] - a["setpoint"]) < 0.05 for a in s["axes"]
                                              if a["name"].startswith("cable")),
                                timeout=5.0, what="every winch's encoder estimate at its setpoint")
            assert winches(final)["state"] == "active"
            assert final["state"] == "idle"

    run(body(), timeout=60.0)


FAULTS = [
    # (fault, address, value, what the reason says)
    ("heartbeat_stop", 3, None, r"node 3 \(cable4\) sent no heartbeat for"),
    ("axis_error", 5, 0x40, r"node 5 \(cable6\) reports axis error 0x00000040 MOTOR_FAILED"),
    # 10 % lost: either a node's estimates fall short over a window, or three heartbeats in a row go missing
    ("drop", None, 0.1, r"of its encoder estimates over|sent no heartbeat for"),
    # The simulators are reached over SLCAN (a CANable), which reports no error frames: a garbled frame is lost
    ("garble", None, 0.3, r"of its encoder estimates over|sent no heartbeat for"),
]


@pytest.mark.parametrize(("fault", "address", "value", "reason"), FAULTS, ids=[f[0] for f in FAULTS])
def test_can_fault_stops_the_job_and_clear_resumes_it(hil: StartHil, fault: str, address: int | None,
                                                      value: float | None, reason: str) -> None:
    machine = hil(PRINTER9_CAN, simulated=["winches"])

    async def body() -> None:
        async with await machine.client() as client:
            await client.call("load", {"program": long_job(8), "name": "long can job"})
            await client.call("start")
            await until(lambda: status(client), lambda s: s["job"] and s["job"]["progress"] > 0.05, timeout=15.0,
                        what="the job under way")
            await inject(machine, client, fault, address, value)
            faulted = await wait_state(client, "fault", timeout=20.0)
            assert re.search(reason, faulted["reason"]), faulted["reason"]
            assert winches(faulted)["state"] == "faulted"
            held = await at_rest(client)  # braked along the path, then holds
            assert held["state"] == "fault"
            assert (await client.call("ping"))["monotonic_s"] > 0  # the daemon still answers
            assert held["job"]["name"] == "long can job"  # the job is kept (journal: see the README's note)
            progress = held["job"]["progress"]

            await inject(machine, client, "clear", None, None)  # the wiring is fixed
            assert (await clear_when_at_rest(client))["state"] == "ready"
            st = await status(client)
            assert winches(st)["state"] == "active"
            # clear rejoins the job where the axes stopped: the move under way starts again, none before it
            assert 0.0 <= st["job"]["progress"] <= progress
            await client.call("start")
            resumed = await until(lambda: status(client),
                                  lambda s: s["state"] == "running" and s["job"]["progress"] > progress + 0.01,
                                  timeout=15.0, what="the job going on after clear")
            assert resumed["reason"] is None
            await client.call("stop")
            await wait_state(client, "idle")

    run(body(), timeout=90.0)


async def inject(machine: HilDaemon, client: Client, fault: str, address: int | None, value: float | None) -> None:
    detail = await machine.inject(client, "winches", fault, address, value)
    assert detail


def test_faults_are_listed_and_bad_injections_refused(hil: StartHil) -> None:
    machine = hil(PRINTER9_CAN, simulated=["winches"])

    async def body() -> None:
        async with await machine.client() as client:
            if machine.real:
                pytest.skip("fault injection needs the simulators (TETHER_HIL=sim)")
            faults = (await client.call("sim.faults"))["transports"]["winches"]
            assert {"heartbeat_stop", "axis_error", "drop", "garble", "clear"} <= set(faults)
            with pytest.raises(RpcError, match="no node 42 on winches"):
                await client.call("sim.inject", {"transport": "winches", "fault": "axis_error", "address": 42})
            with pytest.raises(RpcError, match="no simulator for transport 'lift'"):
                await client.call("sim.inject", {"transport": "lift", "fault": "drop"})
            with pytest.raises(RpcError, match="no fault 'melt'"):
                await client.call("sim.inject", {"transport": "winches", "fault": "melt"})
            assert (await status(client))["state"] == "idle"

    run(body())


def test_estop_over_can_cuts_every_node_and_clear_rearms_them(hil: StartHil) -> None:
    machine = hil(PRINTER9_CAN, simulated=["winches"])

    async def body() -> None:
        async with await machine.client() as client:
            await client.call("load", {"program": long_job(8), "name": "estopped job"})
            await client.call("start")
            await until(lambda: status(client), lambda s: s["job"] and s["job"]["progress"] > 0.05, timeout=15.0,
                        what="the job under way")
            reply = await client.call("estop", {"reason": "hand in the frame"})
            assert reply["state"] == "estop"
            st = await status(client)
            assert st["reason"] == "hand in the frame"
            # the nodes' ESTOP_REQUESTED heartbeats are expected: the transport does not call them a fault
            await asyncio.sleep(0.4)
            st = await status(client)
            assert (st["state"], st["reason"], winches(st)["reason"]) == ("estop", "hand in the frame", None)
            assert (await clear_when_at_rest(client))["state"] == "ready"
            assert winches(await status(client))["state"] == "active"
            await client.call("start")
            await wait_state(client, "running")
            await client.call("stop")
            await wait_state(client, "idle")

    run(body(), timeout=60.0)
