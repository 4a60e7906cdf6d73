"""``tetherd --sim``: transports with a protocol simulator run against it, others fall back to ``sim``;
simulators run in a process of their own, reached as devices are (ptys, an SLCAN adapter); they survive reloads
that leave them alone; the wire budget refuses what the link cannot carry."""

from __future__ import annotations

import asyncio
import logging
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.e2e_util import REPO, StartDaemon, clear_when_at_rest, run, until
from tests.gcode_util import SQUARE
from tests.machine_util import EXAMPLES
from tether.daemon.machine import Machine, WireBudgetExceeded
from tether.daemon.settings import Settings, load_settings, parse_settings
from tether.daemon.simulator_process import SimulatorProcess
from tether.daemon.simulators import SimulatorHost
from tether.daemon.state import Event, State
from tether.daemon.transports.base import LinkState
from tether.planners.base import JobSource
from tether.protocol.client import Client
from tether.protocol.errors import ErrorCode, RpcError

PRINTER9_CAN = REPO / "examples" / "printer9-can.toml"


def mixed() -> Settings:
    """printer9-can with one more transport whose kind has no protocol simulator."""
    data = load_settings(PRINTER9_CAN).model_dump(mode="json")
    data["transports"]["lift"] = {"kind": "sim", "options": {"time_constant_s": 0.02}}
    data["axes"]["cable9"]["transport"] = "lift"
    return parse_settings(data)


def test_simulated_transports_point_at_their_simulator_and_others_become_sim() -> None:
    async def body() -> None:
        host = SimulatorHost()
        prepared = await host.prepare(mixed())
        await host.commit(prepared)
        try:
            winches = prepared.settings.transports["winches"]
            assert winches.kind == "odrive_can"
            assert winches.options["interface"] == "virtual"
            assert winches.options["channel"] == host.running["winches"].simulator.channel  # type: ignore[attr-defined]
            assert winches.options["bitrate"] == 1_000_000  # the rest of the user's options stay
            assert prepared.settings.transports["lift"].kind == "sim"
            assert prepared.settings.transports["lift"].options == {}
            assert set(host.running) == {"winches"}
            machine = Machine(prepared.settings)
            await machine.open()  # the real transport comes up against the simulated nodes
            await machine.close()
        finally:
            await host.stop()

    run(body())


def test_a_reload_keeps_an_unchanged_simulator_and_replaces_a_changed_one() -> None:
    async def body() -> None:
        host = SimulatorHost()
        first = await host.prepare(load_settings(PRINTER9_CAN))
        await host.commit(first)
        simulator = host.running["winches"].simulator
        again = await host.prepare(load_settings(PRINTER9_CAN))
        assert again.started == [] and host.running["winches"].simulator is simulator
        assert again.settings == first.settings  # so a reload sees no change in the transports
        await host.commit(again)
        changed = load_settings(PRINTER9_CAN).model_dump(mode="json")
        changed["transports"]["winches"]["options"]["missed_heartbeats"] = 5
        third = await host.prepare(parse_settings(changed))
        assert third.running["winches"].simulator is not simulator
        assert simulator.bus is not None  # nothing stops before the commit
        await host.discard(third)
        assert third.running["winches"].simulator.bus is None  # type: ignore[attr-defined]
        assert host.running["winches"].simulator is simulator
        await host.stop()
        assert simulator.bus is None  # type: ignore[attr-defined]

    run(body())


def test_machine_refuses_a_load_and_a_start_the_wire_cannot_carry() -> None:
    data = load_settings(PRINTER9_CAN).model_dump(mode="json")
    data["loop"]["rate_hz"] = 1000.0
    data["transports"]["winches"]["options"]["bitrate"] = 500_000
    machine = Machine(parse_settings(data))
    with pytest.raises(WireBudgetExceeded,
                       match=r"loop.rate_hz 1000 Hz is more than the wire carries: transport winches carries at "
                             r"most 301 Hz \(500 kbit/s; feedback 990 frames/s"):
        machine.begin(machine.planner.prepare(JobSource(name="j", text=SQUARE)))
    with pytest.raises(WireBudgetExceeded):
        machine.check_wire_budget()  # what start checks too
    machine.rate_hz = 250.0
    machine.check_wire_budget()  # within budget now


def test_start_is_refused_when_the_rate_was_raised_past_the_budget() -> None:
    machine = Machine(load_settings(PRINTER9_CAN))
    machine.begin(machine.planner.prepare(JobSource(name="j", text=SQUARE)))
    machine.rate_hz = 800.0  # as a reload of loop.rate_hz leaves it
    with pytest.raises(WireBudgetExceeded, match=r"loop\.rate_hz 800 Hz .* at most 713 Hz"):
        machine.fire(Event.START)
    assert machine.state.state is State.READY


def test_no_wire_no_budget() -> None:
    machine = Machine(load_settings(EXAMPLES / "spider.toml"))  # in-process sim transports: no wire
    machine.rate_hz = 1000.0
    machine.check_wire_budget()


@pytest.mark.slow
def test_tetherd_sim_runs_printer9_can_through_its_simulator(tetherd: StartDaemon) -> None:
    text = PRINTER9_CAN.read_text().replace("rate_hz = 250", "rate_hz = 800")
    daemon = tetherd(config_text=text)

    async def body() -> None:
        async with await Client.connect(daemon.socket_path) as client:
            st = await client.call("status")
            winches = next(t for t in st["transports"] if t["name"] == "winches")
            assert (winches["kind"], winches["state"], int(winches["max_rate_hz"])) == ("odrive_can", "active", 713)
            with pytest.raises(RpcError) as info:
                await client.call("load", {"program": SQUARE})
            assert info.value.code == ErrorCode.INVALID_SETTINGS
            assert "loop.rate_hz 800 Hz" in info.value.message and "at most 713 Hz" in info.value.message
            channel = (await client.call("settings.get"))["settings"]["transports"]["winches"]["options"]["channel"]
            daemon.write_settings(text.replace("rate_hz = 800", "rate_hz = 500"))
            await client.call("reload")
            after = await client.call("settings.get")
            assert after["settings"]["loop"]["rate_hz"] == 500
            # the simulator survived the reload: same bus, transport still up
            assert after["settings"]["transports"]["winches"]["options"]["channel"] == channel
            assert (await client.call("status"))["transports"][0]["state"] == "active"
            await client.call("load", {"program": SQUARE})
            assert (await client.call("status"))["state"] == "ready"

    run(body())


@pytest.mark.slow
def test_tetherd_comes_up_in_fault_when_the_boards_do_not_answer(tetherd: StartDaemon) -> None:
    text = PRINTER9_CAN.read_text().replace('interface = "socketcan"', 'interface = "virtual"').replace(
        "startup_timeout_s = 3.0", "startup_timeout_s = 0.3")
    daemon = tetherd(config_text=text, sim=False)  # real transports, and no board on the bus

    async def body() -> None:
        async with await Client.connect(daemon.socket_path) as client:
            st = await until(lambda: client.call("status"), lambda s: s["state"] == "fault", timeout=5.0,
                             what="the machine in fault")
            assert "node 0 (cable1) did not reach closed loop within 0.3 s (no heartbeat)" in st["reason"]
            with pytest.raises(RpcError, match="transports did not come back"):
                await client.call("clear")
            assert (await client.call("status"))["state"] == "fault"

    run(body())


def test_servo_simulators_need_no_physics_extra() -> None:
    """MuJoCo is the `physics` extra: without it the servo controllers' simulators still load and start."""
    code = ("import sys, asyncio; sys.modules['mujoco'] = None\n"
            "from tether.daemon.sim.servos import simulator_for\n"
            "from tether.daemon.transports.servo.options import Ssc32Options\n"
            "async def main():\n"
            "    sim = simulator_for(Ssc32Options(protocol='ssc32', port='/dev/null'), [])\n"
            "    await sim.start(); await sim.stop()\n"
            "asyncio.run(main())\n"
            "print('started and stopped')\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and done.stdout == "started and stopped\n", done.stderr


# ----- the simulator process ---------------------------------------------------------------------------------


def winches_channel(settings: Settings) -> str:
    channel: str = settings.transports["winches"].options["channel"]
    return channel


def test_simulators_run_in_their_own_process_reached_over_slcan() -> None:
    async def body() -> None:
        simulators = SimulatorProcess()
        prepared = await simulators.prepare(mixed())
        await simulators.commit(prepared)
        try:
            assert simulators.pid is not None and simulators.pid != os.getpid()
            cmdline = Path(f"/proc/{simulators.pid}/cmdline").read_bytes().split(b"\0")
            assert b"tether.daemon.simulator_process" in cmdline
            winches = prepared.settings.transports["winches"].options
            assert (winches["interface"], winches["bitrate"]) == ("slcan", 1_000_000)  # as a CANable is reached
            assert os.path.realpath(winches["channel"]).startswith("/dev/pts/")
            assert prepared.settings.transports["lift"].kind == "sim"
            machine = Machine(prepared.settings)
            await machine.open()  # the real transport comes up against the nodes in the other process
            assert machine.slots[0].transport.state is LinkState.ACTIVE
            assert "axis_error" in (await simulators.faults())["winches"]
            assert "node 3" in await simulators.inject("winches", "axis_error", 3, None)
            with pytest.raises(LookupError, match="no simulator for transport 'lift'"):
                await simulators.inject("lift", "drop", None, None)
            with pytest.raises(ValueError, match="no fault 'melt'"):
                await simulators.inject("winches", "melt", None, None)
            await machine.close()
        finally:
            await simulators.stop()
        assert not simulators.alive() and not os.path.exists(winches["channel"])

    run(body())


def test_a_reload_keeps_the_process_and_an_unchanged_simulator() -> None:
    async def body() -> None:
        simulators = SimulatorProcess()
        first = await simulators.prepare(load_settings(PRINTER9_CAN))
        await simulators.commit(first)
        pid, channel = simulators.pid, winches_channel(first.settings)
        try:
            again = await simulators.prepare(load_settings(PRINTER9_CAN))
            assert again.settings == first.settings  # the same adapter: a reload sees no change in the transports
            await simulators.commit(again)
            changed = load_settings(PRINTER9_CAN).model_dump(mode="json")
            changed["transports"]["winches"]["options"]["missed_heartbeats"] = 5
            third = await simulators.prepare(parse_settings(changed))
            assert winches_channel(third.settings) != channel and os.path.exists(winches_channel(third.settings))
            await simulators.discard(third)
            assert not os.path.exists(winches_channel(third.settings)) and os.path.exists(channel)
            fourth = await simulators.prepare(parse_settings(changed))
            await simulators.commit(fourth)
            assert not os.path.exists(channel)  # the old simulator and its adapter went with the commit
            assert simulators.pid == pid
        finally:
            await simulators.stop()

    run(body())


def test_a_simulator_process_that_dies_faults_the_link_with_the_reason(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.WARNING)

    async def body() -> None:
        simulators = SimulatorProcess()
        prepared = await simulators.prepare(load_settings(PRINTER9_CAN))
        await simulators.commit(prepared)
        machine = Machine(prepared.settings)
        await machine.open()
        transport = machine.slots[0].transport
        try:
            assert simulators.pid is not None
            os.kill(simulators.pid, signal.SIGKILL)
            # no tick runs here: the transport notices the adapter gone by reading, as it would a pulled CANable
            deadline = time.monotonic() + 10.0
            while transport.state is not LinkState.FAULTED:
                assert time.monotonic() < deadline, "the link did not fault"
                await asyncio.sleep(0.01)
            assert re.fullmatch(r"winches: bus error on slcan \S+ttyCAN: receive failed: .*Input/output error.*",
                                transport.reason or ""), transport.reason
            with pytest.raises(LookupError, match=rf"simulator process \(pid {simulators.pid}\) is gone: it was "
                                                  r"killed by SIGKILL"):
                await simulators.inject("winches", "drop", None, None)
            assert await simulators.faults() == {}
            await machine.close()
            # a reload starts a new process, and a machine built on it comes up
            renewed = await simulators.prepare(load_settings(PRINTER9_CAN))
            await simulators.commit(renewed)
            assert winches_channel(renewed.settings) != winches_channel(prepared.settings)
            machine = Machine(renewed.settings)
            await machine.open()
            assert machine.slots[0].transport.state is LinkState.ACTIVE
            await machine.close()
        finally:
            await simulators.stop()

    run(body())
    messages = [r.getMessage() for r in caplog.records]
    assert any(re.search(r"simulator process \(pid \d+\) is gone: it was killed by SIGKILL; every simulated device",
                         m) for m in messages), messages
    assert not [m for m in messages if "Exception in callback" in m]  # the dead adapter is not read in a loop


def test_stopping_kills_a_simulator_process_that_does_not_answer() -> None:
    async def body() -> None:
        simulators = SimulatorProcess()
        await simulators.commit(await simulators.prepare(load_settings(PRINTER9_CAN)))
        assert simulators.pid is not None and simulators.child is not None
        os.kill(simulators.pid, signal.SIGSTOP)  # hung: it answers nothing, and does not read its EOF
        await simulators.stop()
        assert simulators.child.process.returncode == -signal.SIGKILL

    run(body())


def test_the_simulator_process_ends_with_its_daemon(tmp_path: Path) -> None:
    script = ("import asyncio, pathlib, sys\n"
              "from tether.daemon.settings import load_settings\n"
              "from tether.daemon.simulator_process import SimulatorProcess\n"
              "async def main():\n"
              "    simulators = SimulatorProcess()\n"
              f"    prepared = await simulators.prepare(load_settings(pathlib.Path({str(PRINTER9_CAN)!r})))\n"
              "    await simulators.commit(prepared)\n"
              "    print(simulators.pid, simulators.folder, flush=True)\n"
              "    await asyncio.sleep(60)\n"
              "asyncio.run(main())\n")
    daemon = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        assert daemon.stdout is not None
        pid, folder = daemon.stdout.readline().split()
        child = int(pid)
        assert running(child)
        daemon.kill()  # no chance to stop anything: the kernel ends the child (PR_SET_PDEATHSIG)
        daemon.wait()
        deadline = time.monotonic() + 15.0
        while running(child):
            assert time.monotonic() < deadline, f"simulator process {child} outlived its daemon"
            time.sleep(0.05)
    finally:
        daemon.kill()
        daemon.wait()
    shutil.rmtree(folder, ignore_errors=True)  # the daemon that would have removed it was killed


def running(pid: int) -> bool:
    """Alive and not a zombie."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


@pytest.mark.slow
def test_tetherd_reports_a_dead_simulator_process_and_a_reload_brings_new_devices(tetherd: StartDaemon) -> None:
    daemon = tetherd(config=PRINTER9_CAN)
    children = [int(pid) for path in Path(f"/proc/{daemon.pid}/task").glob("*/children")
                for pid in path.read_text().split()]
    [child] = [pid for pid in children
               if b"tether.daemon.simulator_process" in Path(f"/proc/{pid}/cmdline").read_bytes()]

    async def body() -> None:
        async with await Client.connect(daemon.socket_path) as client:
            os.kill(child, signal.SIGKILL)
            st = await until(lambda: client.call("status"), lambda s: s["state"] == "fault", timeout=10.0,
                             what="the machine in fault")
            assert "winches: bus error on slcan" in st["reason"], st["reason"]
            with pytest.raises(RpcError, match=rf"simulator process \(pid {child}\) is gone: it was killed by "
                                               r"SIGKILL") as info:
                await client.call("sim.inject", {"transport": "winches", "fault": "drop"})
            assert info.value.code == ErrorCode.NOT_FOUND
            await client.call("reload")  # a new simulator process, new devices: the machine is rebuilt on them
            assert (await clear_when_at_rest(client))["state"] == "idle"
            assert (await client.call("status"))["transports"][0]["state"] == "active"
        assert re.search(rf"simulator process \(pid {child}\) is gone: it was killed by SIGKILL", daemon.stderr())

    run(body())
