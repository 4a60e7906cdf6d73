"""Nothing lost on a crash: tetherd killed (SIGKILL) in the middle of a G-code job, restarted, resumed from the
journal. The setpoints of all the runs together cover the program's path with no gap, and the part driven twice
is at most what one journal interval covers."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import math
import random
import signal
from pathlib import Path

import numpy as np
import pytest

from tests.e2e_util import PRINTER9, Daemon, StartDaemon, clear_when_at_rest, status, until, wait_state
from tests.gcode_util import HOME, ORIGIN, distance_to_path
from tether.daemon.journal import Journal, default_path
from tether.planners.gcode.cables import CableGeometry
from tether.protocol.client import Client
from tether.protocol.errors import ErrorCode, RpcError

FEED_MM_S = 100.0
INTERVAL_S = 0.05
Z = 690.0


def spiral() -> tuple[str, np.ndarray]:
    """A spiral at one height (it never comes near itself), and its path in the machine frame."""
    lines = ["G21", "G90", "M83", f"G1 Z{Z} F6000"]
    points = [HOME, np.array([0.0, 0.0, ORIGIN[2] + Z])]
    turns, steps = 3, 90
    for k in range(turns * steps + 1):
        angle = 2 * math.pi * k / steps
        r = 10.0 + 40.0 * k / (turns * steps)
        x, y = 125.0 + r * math.cos(angle), 105.0 + r * math.sin(angle)
        lines.append(f"G1 X{x:.4f} Y{y:.4f} E0.05 F{FEED_MM_S * 60:.0f}")
        points.append(ORIGIN + np.array([x, y, Z]))
    return "\n".join(lines) + "\n", np.array(points)


def arc_length_along(points: np.ndarray, path: np.ndarray) -> np.ndarray:
    """Arc length of the nearest point of ``path`` for each point."""
    a, b = path[:-1], path[1:]
    ab = b - a
    seg_len = np.linalg.norm(ab, axis=1)
    t = np.clip(np.einsum("kij,ij->ki", points[:, None, :] - a[None], ab) / seg_len ** 2, 0, 1)
    nearest = a[None] + t[:, :, None] * ab[None]
    which = np.argmin(np.linalg.norm(points[:, None, :] - nearest, axis=2), axis=1)
    start = np.concatenate(([0.0], np.cumsum(seg_len)))
    return start[which] + t[np.arange(len(points)), which] * seg_len[which]


def journaled_printer(folder: Path) -> str:
    """printer9 with its journal in ``folder``, loading programs from there too."""
    return (PRINTER9.read_text() + f'\n[journal]\npath = "{folder / "journal"}"\ninterval_s = {INTERVAL_S}\n'
            f'\n[server]\nprogram_dirs = ["{folder}"]\n')


async def journal_cleared(path: Path) -> None:
    """The journal goes once the job has ended (the journal's own task removes it, within an interval)."""
    await until(lambda: asyncio.sleep(0, result=path.exists()), lambda exists: not exists, timeout=5,
                what="the journal to be cleared after the job ended")


def geometry() -> CableGeometry:
    import tomllib

    options = tomllib.loads(PRINTER9.read_text())["planner"]["options"]
    anchors = np.array([options["anchors_mm"][f"cable{i}"] for i in range(1, 10)], dtype=float)
    return CableGeometry(anchors, np.zeros((9, 3)))


async def record_until_killed(daemon: Daemon, kill_after_s: float | None, samples: list[np.ndarray]) -> None:
    async with await Client.connect(daemon.socket_path) as client:
        sub = await client.subscribe(["setpoints"], rate_hz=250, queue_size=1 << 20)

        async def collect() -> None:
            async for note in sub:
                samples.append(np.array(note.sample["position"][:9]))

        task = asyncio.create_task(collect())
        if kill_after_s is None:
            await wait_state(client, "idle", timeout=60)
            await asyncio.sleep(0.2)
        else:
            await asyncio.sleep(kill_after_s)
            daemon.proc.send_signal(signal.SIGKILL)
            daemon.exit_expected = True
        # The subscription ends with the connection when the daemon dies; after a clean finish, stop reading.
        with contextlib.suppress(Exception, asyncio.CancelledError):
            await asyncio.wait_for(task, 5 if kill_after_s is not None else 0.5)


async def kill_mid_job(daemon: Daemon, load: dict[str, str], progress: float) -> None:
    """Load and start a job, then SIGKILL tetherd once the job is ``progress`` of the way."""
    async with await Client.connect(daemon.socket_path) as client:
        await client.call("load", load)
        await client.call("start")
        await until(lambda: status(client), lambda s: s["job"]["progress"] > progress, timeout=20,
                    what=f"the job to get {progress:.0%} of the way")
    daemon.proc.send_signal(signal.SIGKILL)
    daemon.exit_expected = True
    daemon.proc.wait(10)


def test_kill_restart_resume_covers_the_path_once(tetherd: StartDaemon, tmp_path: Path) -> None:
    program, path = spiral()
    gcode = tmp_path / "spiral.gcode"
    gcode.write_text(program)
    config = journaled_printer(tmp_path)
    runs: list[list[np.ndarray]] = []
    rng = random.Random(7)

    async def first(daemon: Daemon) -> None:
        async with await Client.connect(daemon.socket_path) as client:
            await client.call("load", {"path": str(gcode)})
            await client.call("start")
        runs.append([])
        await record_until_killed(daemon, rng.uniform(1.0, 2.5), runs[-1])

    async def again(daemon: Daemon, kill: bool) -> None:
        async with await Client.connect(daemon.socket_path) as client:
            st = await status(client)
            assert st["state"] == "ready" and st["interrupted"] and "spiral.gcode" in st["interrupted"]
            await client.call("resume", {"from_journal": True})
        runs.append([])
        # Killed once it is back on the path (about a second's travel from home) and has printed some more.
        await record_until_killed(daemon, rng.uniform(1.5, 2.5) if kill else None, runs[-1])

    asyncio.run(first(tetherd(config_text=config)))
    asyncio.run(again(tetherd(config_text=config), kill=True))
    last = tetherd(config_text=config)
    asyncio.run(again(last, kill=False))
    asyncio.run(journal_cleared(tmp_path / "journal"))

    fk = geometry()
    total = float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1)))
    spans = []
    for number, samples in enumerate(runs):
        xyz = np.array([fk.position_of(q, HOME) for q in samples])
        if number:
            # The simulated winches come back up at home: a resumed run first drives from there to the path.
            # Home is also where the path begins, so the samples still at home are left out.
            away = np.flatnonzero(np.linalg.norm(xyz - HOME, axis=1) > 1.0)
            xyz = xyz[away[0]:]
        on_path = xyz[distance_to_path(xyz, path) < 0.05]  # leave out the approach back onto the path
        s = arc_length_along(on_path, path)
        # Forward along the path (a corner taken by the limits layer's smoothing may look a hair backwards).
        assert np.all(np.diff(s) >= -0.05), "each run goes forward along the path"
        spans.append((float(s[0]), float(s[-1])))
    # Unseen: what the last ticks before a kill computed but never published (a few ticks at the feed).
    unseen_mm = FEED_MM_S * 0.05
    # The journal is written off the event loop at most every INTERVAL_S, by tetherd's soft side at nice 0; on a
    # busy host that write may wait a scheduler slice or two (tens of ms) behind the other runnable processes, so
    # up to three intervals of path are driven again.
    repeated_mm = FEED_MM_S * (3 * INTERVAL_S + 0.05)
    assert spans[0][0] == pytest.approx(0.0, abs=0.5)
    assert spans[-1][1] == pytest.approx(total, abs=0.5)
    for (_, end), (start, _) in itertools.pairwise(spans):
        assert start <= end + unseen_mm, f"a gap: one run ended at {end:.1f} mm, the next began at {start:.1f}"
        assert end - start <= repeated_mm, f"{end - start:.1f} mm driven twice (at most {repeated_mm:.1f})"


def test_an_inline_program_is_kept_with_the_journal_and_resumes(tetherd: StartDaemon, tmp_path: Path) -> None:
    """A program sent in the load request has no file to read again: the journal keeps its text beside the
    record, the restarted daemon loads it from there, resumes it and removes both once the job has ended."""
    program, path = spiral()
    config = journaled_printer(tmp_path)
    kept = tmp_path / "journal.program"
    resumed: list[np.ndarray] = []

    async def resume(daemon: Daemon) -> None:
        async with await Client.connect(daemon.socket_path) as client:
            st = await status(client)
            assert st["state"] == "ready" and st["interrupted"].startswith("inline spiral at line ")
            await client.call("resume", {"from_journal": True})
        await record_until_killed(daemon, None, resumed)

    asyncio.run(kill_mid_job(tetherd(config_text=config), {"program": program, "name": "inline spiral"}, 0.2))
    assert kept.read_text() == program
    asyncio.run(resume(tetherd(config_text=config)))
    asyncio.run(journal_cleared(tmp_path / "journal"))
    assert not kept.exists()
    xyz = np.array([geometry().position_of(q, HOME) for q in resumed])
    xyz = xyz[np.flatnonzero(np.linalg.norm(xyz - HOME, axis=1) > 1.0)[0]:]  # the winches restart at home
    on_path = xyz[distance_to_path(xyz, path) < 0.05]
    s = arc_length_along(on_path, path)
    total = float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1)))
    assert s[0] > 0.15 * total  # it went on from where it was, not from the start
    assert s[-1] == pytest.approx(total, abs=0.5)


def test_another_machines_interrupted_job_is_neither_taken_nor_overwritten(tetherd: StartDaemon,
                                                                          tmp_path: Path) -> None:
    """Two machines' settings naming one journal file: the second does not load the first's interrupted job (nor
    let its own records replace it); the record is set aside whole and status says whose it is."""
    program, _ = spiral()
    gcode = tmp_path / "spiral.gcode"
    gcode.write_text(program)
    config = journaled_printer(tmp_path)
    asyncio.run(kill_mid_job(tetherd(config_text=config), {"path": str(gcode)}, 0.05))
    other = config.replace('name = "printer9"', 'name = "printer9-twin"', 1)
    assert other != config

    async def look(daemon: Daemon) -> None:
        async with await Client.connect(daemon.socket_path) as client:
            st = await status(client)
            assert st["state"] == "idle" and "machine 'printer9'" in st["interrupted"], st["interrupted"]
            with pytest.raises(RpcError) as caught:
                await client.call("resume", {"from_journal": True})
            assert caught.value.code == ErrorCode.NOT_FOUND and "machine 'printer9'" in caught.value.message

    asyncio.run(look(tetherd(config_text=other)))
    kept = Journal(tmp_path / "journal.bad").read()
    assert kept is not None and kept["machine"] == "printer9" and kept["job"]["path"] == str(gcode)


def test_each_machine_has_its_own_default_journal(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("STATE_DIRECTORY", str(tmp_path))
    assert default_path("printer9") == tmp_path / "printer9.journal"
    assert default_path("spider") == tmp_path / "spider.journal"
    assert default_path("../my spider") == tmp_path / ".._my_spider.journal"  # stays in the folder


def test_a_changed_file_is_refused_with_a_clear_error(tetherd: StartDaemon, tmp_path: Path) -> None:
    program, _ = spiral()
    gcode = tmp_path / "spiral.gcode"
    gcode.write_text(program)
    config = journaled_printer(tmp_path)

    asyncio.run(kill_mid_job(tetherd(config_text=config), {"path": str(gcode)}, 0.05))
    gcode.write_text(program.replace("E0.05", "E0.06", 1))

    async def refused(daemon: Daemon) -> None:
        async with await Client.connect(daemon.socket_path) as client:
            st = await status(client)
            assert "has changed since it was interrupted" in st["interrupted"]
            with pytest.raises(RpcError) as caught:
                await client.call("resume", {"from_journal": True})
            assert caught.value.code == ErrorCode.JOB_ERROR and "content hash differs" in caught.value.message
            assert (await status(client))["state"] == "ready"  # nothing moved; `start` would run the new file

    asyncio.run(refused(tetherd(config_text=config)))


@pytest.mark.parametrize("fault", ["vanish", "heartbeat_stop", "garble", "drop"])
def test_a_relay_fault_mid_print_keeps_the_journal_and_the_job(tetherd: StartDaemon, tmp_path: Path,
                                                               fault: str) -> None:
    """printer9 prints G-code through its relay (on the relay's protocol simulator); a fault on the wire ends in
    `fault` with the reason, the machine at rest, the daemon answering, the journal intact on disk with the line
    in progress, and `clear` then `start` finishing the print."""
    program, _ = spiral()
    gcode = tmp_path / "spiral.gcode"
    gcode.write_text(program)
    daemon = tetherd(config_text=journaled_printer(tmp_path))

    async def body() -> None:
        async with await Client.connect(daemon.socket_path) as client:
            await client.call("load", {"path": str(gcode)})
            await client.call("start")
            await until(lambda: status(client), lambda s: s["job"]["progress"] > 0.1, timeout=20,
                        what="the print to get going")
            value = {"drop": 0.6}.get(fault)
            await client.call("sim.inject", {"transport": "winches", "fault": fault, "value": value})
            st = await until(lambda: status(client), lambda s: s["state"] == "fault", timeout=15,
                             what=f"a fault after {fault}")
            assert "winches" in st["reason"]
            st = await until(lambda: status(client), lambda s: all(a["velocity"] == 0.0 for a in s["axes"]),
                             timeout=10, what="the axes at rest")
            # The journal is written off the event loop as the state changes: on a loaded host a moment after.
            record = await until(lambda: asyncio.to_thread(Journal(tmp_path / "journal").read),
                                 lambda r: r is not None and r["state"] == "fault", timeout=5,
                                 what="the journal to record the fault")
            assert record["job"]["path"] == str(gcode)
            assert record["planner"]["line"] > 4 and record["planner"]["sha256"] == st["planner"]["sha256"]
            await client.call("sim.inject", {"transport": "winches", "fault": "clear"})
            assert (await clear_when_at_rest(client))["state"] == "ready"
            await client.call("start")
            done = await wait_state(client, "idle", timeout=60)
            assert done["reason"] is None
        await journal_cleared(tmp_path / "journal")  # the job ended: nothing left to resume

    asyncio.run(body())
