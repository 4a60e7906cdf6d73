"""The real-time core in its own process, as a user meets it: a core that crashes, a core that stalls, preflight
that can be cancelled, programs over their size cap, an idle machine that rests, the realtime option."""

from __future__ import annotations

import asyncio
import os
import signal
import time
from pathlib import Path

import pytest

from tests.e2e_util import (
    Daemon,
    StartDaemon,
    allowing_programs,
    long_program,
    run,
    status,
    until,
    wait_state,
)
from tests.machine_util import EXAMPLES
from tests.notify_util import FakeSystemd
from tests.shared import GCODE
from tether.protocol.client import Client
from tether.protocol.errors import ErrorCode, RpcError

CORE = "tether.daemon.core"
WORKER = "tether.daemon.worker"
BENCHY = GCODE / "benchy_prusaslicer.gcode"

pytestmark = pytest.mark.slow


def printer9_gcode(*folders: Path) -> str:
    return allowing_programs((EXAMPLES / "printer9.toml").read_text(encoding="utf-8"), *folders)


def test_the_core_runs_in_a_process_of_its_own(tetherd: StartDaemon) -> None:
    daemon = tetherd()
    core = daemon.child(CORE)
    assert core != daemon.pid
    assert daemon.child(WORKER) not in (core, daemon.pid)  # preflight runs apart from both


def nice_of(pid: int) -> int:
    return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[16])


@pytest.mark.skipif(os.geteuid() != 0, reason="lowering a nice value needs root (or the unit's LimitNICE=)")
def test_the_core_runs_ahead_of_the_soft_side_and_the_preflight_behind_it(tetherd: StartDaemon) -> None:
    """Priority lanes: on a busy host the tick wins the CPU from tetherd's request handling, and a preflight
    yields to both; a simulated device runs ahead of tetherd as a real one would on its own processor."""
    daemon = tetherd()
    assert nice_of(daemon.pid) == 0
    assert nice_of(daemon.child(CORE)) == -10  # loop.core_nice's default
    assert nice_of(daemon.child("tether.daemon.simulator_process")) == -5
    worker = daemon.child(WORKER)  # started after READY: it renices itself once its imports are done
    deadline = time.monotonic() + 20.0
    while nice_of(worker) != 5 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert nice_of(worker) == 5


def test_a_core_that_crashes_faults_the_machine_says_why_and_keeps_the_job(tetherd: StartDaemon,
                                                                          tmp_path: Path) -> None:
    from tests.test_gcode_journal import journaled_printer, spiral

    (tmp_path / "spiral.gcode").write_text(spiral()[0], encoding="utf-8")
    daemon = tetherd(config_text=journaled_printer(tmp_path))

    async def body() -> None:
        async with await Client.connect(daemon.socket_path) as client:
            await client.call("load", {"path": str(tmp_path / "spiral.gcode")})
            await client.call("start")
            await until(lambda: status(client), lambda s: s["job"]["progress"] > 0.1, timeout=20,
                        what="the job under way and journaled")
            old = daemon.child(CORE)
            os.kill(old, signal.SIGKILL)
            st = await until(lambda: status(client), lambda s: s["state"] == "fault", timeout=20,
                             what="the machine to fault")
            assert "real-time core stopped" in st["reason"] and "SIGKILL" in st["reason"], st["reason"]
            assert daemon.child(CORE) != old
            # Nothing moves: the new core holds the axes where the devices stopped them.
            first = [a["feedback"] for a in st["axes"]]
            await asyncio.sleep(0.3)
            assert [a["feedback"] for a in (await status(client))["axes"]] == first
            # The interrupted job is offered from the journal, as after a power loss (once the new core is up).
            st = await until(lambda: status(client), lambda s: s["interrupted"] is not None, timeout=10,
                             what="the interrupted job offered")
            assert "spiral" in st["interrupted"], st["interrupted"]
            await until(lambda: status(client), lambda s: s["transports"][0]["state"] != "closed", timeout=10,
                        what="the links up")
            await client.call("clear")
            await client.call("resume")
            st = await wait_state(client, "running")
            assert st["job"]["progress"] > 0.05  # continued, not from the start

    run(body(), timeout=60)
    assert daemon.wait_for_log(r"real-time core stopped: it was killed by SIGKILL")


def test_a_stalled_core_stops_the_watchdog_while_clients_are_still_served(tetherd: StartDaemon,
                                                                          tmp_path: Path) -> None:
    fake = FakeSystemd.bind(tmp_path)
    try:
        daemon = tetherd(env={"NOTIFY_SOCKET": fake.path, "WATCHDOG_USEC": "200000"})
        fake.wait_for("READY", since=0)
        time.sleep(0.5)
        core = daemon.child(CORE)

        async def body() -> None:
            async with await Client.connect(daemon.socket_path) as client:
                os.kill(core, signal.SIGSTOP)
                frozen = time.monotonic()
                try:
                    for _ in range(8):  # the soft side answers while the core is frozen
                        assert "monotonic_s" in await client.call("ping", timeout=1.0)
                        await asyncio.sleep(0.1)
                finally:
                    thawed = time.monotonic()
                    os.kill(core, signal.SIGCONT)
                assert fake.pings_between(frozen + 0.15, thawed) == []
                await asyncio.sleep(0.6)
                assert fake.pings_between(thawed, time.monotonic()), "pings did not resume after the stall"

        run(body())
    finally:
        fake.close()


def test_a_program_over_the_size_cap_is_refused_before_any_of_it_is_read(tetherd: StartDaemon,
                                                                         tmp_path: Path) -> None:
    programs = tmp_path / "programs"
    programs.mkdir()
    huge = programs / "huge.gcode"
    with huge.open("wb") as f:
        f.truncate(10 << 30)  # 10 GiB, sparse
    daemon = tetherd(config_text=printer9_gcode(programs))

    async def body() -> None:
        async with await Client.connect(daemon.socket_path) as client:
            started = time.monotonic()
            with pytest.raises(RpcError) as caught:
                await client.call("load", {"path": str(huge)})
            assert time.monotonic() - started < 1.0  # refused from its size, not after reading it
            assert caught.value.code == ErrorCode.JOB_ERROR
            assert "10.0 GiB" in caught.value.message and "server.max_program_bytes" in caught.value.message
            st = await status(client)
            assert st["state"] == "idle" and not st["planner"]["loading"]

    run(body())


def test_a_new_load_or_a_stop_cancels_a_preflight_under_way(tetherd: StartDaemon, tmp_path: Path) -> None:
    daemon = tetherd(config_text=printer9_gcode(GCODE, tmp_path))
    small = tmp_path / "small.gcode"
    small.write_text("G1 X10 F600\nG1 X0\n", encoding="utf-8")

    async def body() -> None:
        async with await Client.connect(daemon.socket_path) as a, await Client.connect(daemon.socket_path) as b:
            first = asyncio.ensure_future(a.call("load", {"path": str(BENCHY)}, timeout=60))
            await until(lambda: status(b), lambda s: s["planner"]["loading"], timeout=10, what="the preflight")
            worker = daemon.child(WORKER)
            info = await b.call("load", {"path": str(small)})  # replaces the benchy's preflight
            assert info["name"] == "small.gcode"
            with pytest.raises(RpcError) as caught:
                await first
            assert caught.value.code == ErrorCode.BUSY and "cancelled" in caught.value.message
            assert (await status(b))["job"]["name"] == "small.gcode"
            assert worker != daemon.child(WORKER)  # the cancelled preflight's process was ended

            await b.call("stop")  # ready -> idle
            slow = asyncio.ensure_future(a.call("load", {"path": str(BENCHY)}, timeout=60))
            await until(lambda: status(b), lambda s: s["planner"]["loading"], timeout=10, what="the preflight")
            reply = await b.call("stop")
            assert reply["state"] == "idle"
            with pytest.raises(RpcError, match="cancelled"):
                await slow
            st = await status(b)
            assert st["job"] is None and not st["planner"]["loading"]

    run(body(), timeout=90)


def test_sigterm_during_a_preflight_exits_within_two_seconds(tetherd: StartDaemon) -> None:
    daemon = tetherd(config_text=printer9_gcode(GCODE))

    async def body() -> None:
        async with await Client.connect(daemon.socket_path) as client:
            loading = asyncio.ensure_future(client.call("load", {"path": str(BENCHY)}, timeout=60))
            await until(lambda: status(client), lambda s: s["planner"]["loading"], timeout=10, what="the preflight")
            daemon.exit_expected = True
            started = time.monotonic()
            daemon.send_signal(signal.SIGTERM)
            code = await asyncio.to_thread(daemon.wait_exit, 10.0)
            assert code == 0
            assert time.monotonic() - started < 2.0
            loading.cancel()

    run(body())


def test_an_idle_machine_rests_and_any_command_wakes_it(tetherd: StartDaemon) -> None:
    daemon = tetherd()

    async def body() -> None:
        async with await Client.connect(daemon.socket_path) as client:
            st = await until(lambda: status(client), lambda s: s["loop"]["resting"], timeout=10,
                             what="the loop to rest")
            idle_rate = 10.0  # loop.idle_rate_hz's default
            assert st["loop"]["period_us"] == pytest.approx(1e6 / idle_rate)
            await client.call("load", {"program": long_program("wake"), "name": "wake"})
            await client.call("start")
            st = await status(client)
            assert not st["loop"]["resting"] and st["loop"]["period_us"] == pytest.approx(1e6 / 250)
            await client.call("stop")
            await until(lambda: status(client), lambda s: s["state"] == "idle" and s["loop"]["resting"],
                        timeout=10, what="the loop to rest again")

    run(body())


def test_a_subscriber_keeps_a_resting_loop_at_its_rate(tetherd: StartDaemon) -> None:
    daemon = tetherd()

    async def body() -> None:
        async with await Client.connect(daemon.socket_path) as client:
            sub = await client.subscribe(["setpoints"], 100)
            ticks = []
            async for note in sub:
                ticks.append(note.sample["tick"])
                if len(ticks) == 60:
                    break
            await sub.close()
            assert len(set(ticks)) == len(ticks), "a tick was sent twice"
            st = await status(client)
            assert st["loop"]["period_us"] <= 1e6 / 100 + 1

    run(body())


def _fifo(pid: int) -> bool:
    return os.sched_getscheduler(pid) == os.SCHED_FIFO


def test_the_realtime_option_runs_the_core_and_only_the_core_fifo(tetherd: StartDaemon) -> None:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
    except PermissionError:
        pytest.skip("this user may not use SCHED_FIFO (needs CAP_SYS_NICE or an RLIMIT_RTPRIO)")
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    text = (EXAMPLES / "printer9.toml").read_text(encoding="utf-8").replace(
        "rate_hz = 250", "rate_hz = 250\nrealtime_priority = 20", 1)
    daemon: Daemon = tetherd(config_text=text)
    assert _fifo(daemon.child(CORE))
    assert os.sched_getparam(daemon.child(CORE)).sched_priority == 20
    assert not _fifo(daemon.pid) and not _fifo(daemon.child(WORKER))
    assert daemon.wait_for_log(r"real-time core: SCHED_FIFO 20, memory locked")


def test_a_client_pipelining_requests_does_not_cost_the_loop_its_ticks(tetherd: StartDaemon) -> None:
    """The loop runs in the core: 2,000 status requests at once keep tetherd's soft side busy, not the ticks.
    Compared with a window of the same length without the flood, in the same run."""
    daemon = tetherd()

    async def overruns(client: Client) -> int:
        # Stalled beyond a period: a deadline skipped. (A tick a quarter period late is this VM's wake-up noise.)
        return int((await status(client))["loop"]["skipped_ticks"])

    async def body() -> None:
        async with await Client.connect(daemon.socket_path) as client:
            await client.call("load", {"program": long_program("flooded", swings=200), "name": "flooded"})
            await client.call("start")
            await asyncio.sleep(0.5)
            before = await overruns(client)
            await asyncio.sleep(2.0)
            baseline = await overruns(client) - before

            reader, writer = await asyncio.open_unix_connection(daemon.socket_path, limit=1 << 24)
            frames = b"".join(b'{"jsonrpc":"2.0","id":%d,"method":"status"}\n' % i for i in range(2000))
            before, started = await overruns(client), time.monotonic()
            writer.write(frames)
            for _ in range(2000):
                await reader.readline()
            flood_s = time.monotonic() - started
            if flood_s < 2.0:
                await asyncio.sleep(2.0 - flood_s)  # at least the baseline's window
            flooded = await overruns(client) - before
            window_s = time.monotonic() - started
            writer.close()
            assert (await status(client))["state"] == "running"
        # Per second of each window: a flood that takes longer on a loaded host is not counted against the loop.
        # The margin (25 a second: a tenth of the ticks) is for the host's bursts between the two windows (make
        # test's other process, whose cores run at the same priority as this one); a loop the flood stalled loses
        # most of its ticks (34 ticks in 24 s when the loop shared tetherd's event loop).
        assert flooded / window_s <= 2 * baseline / 2.0 + 25.0, \
            f"{flooded} skipped ticks in {window_s:.1f} s with the flood, {baseline} in 2 s without"

    run(body(), timeout=90)


def test_a_planner_method_right_after_start_finds_the_job_running(tetherd: StartDaemon) -> None:
    """`tetherctl start && tetherctl pose stand`: the pose lands after the tick that ran the start, never before
    the planner has seen the job running (it was refused as "loaded but not running")."""
    daemon = tetherd(config_text=(EXAMPLES / "spider.toml").read_text(encoding="utf-8")
                     + f'\n[server]\nprogram_dirs = ["{EXAMPLES}"]\n')

    async def body() -> None:
        async with await Client.connect(daemon.socket_path) as client:
            for _ in range(3):  # each round: the loop resting, then woken by the start
                await client.call("load", {"path": str(EXAMPLES / "spider-live.toml")})
                start, pose = client.call("start"), client.call("pose", {"name": "stand"})  # pipelined
                assert (await start)["state"] == "running"
                await pose
                await client.call("stop")
                await wait_state(client, "idle", timeout=20)

    run(body(), timeout=90)
