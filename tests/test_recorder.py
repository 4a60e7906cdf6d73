"""The flight recorder end to end: tetherd --sim records, and the independent ``mcap`` reader (not the Foxglove SDK
that wrote the files) reads them back; the live Foxglove server is read by a WebSocket client written against the
published Foxglove WebSocket protocol (JSON control messages, binary message frames: opcode 1, u32 subscription id,
u64 log time, payload, little-endian)."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import json
import os
import signal
import socket
import struct
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from mcap.exceptions import McapError
from mcap.records import Channel, Footer, Message, Metadata
from mcap.stream_reader import StreamReader

from tests.e2e_util import PRINTER9, REPO, Daemon, StartDaemon, clear_when_at_rest, status, until, wait_state
from tether.protocol.cli import main as tetherctl
from tether.protocol.client import Client
from tether.protocol.connect import ConnectionLost

pytestmark = pytest.mark.slow

FLUSH_S = 0.3
LIVE_HZ = 20.0


# ----- reading, with the mcap library only --------------------------------------------------------------------


class Recording:
    def __init__(self, path: Path) -> None:
        self.path = path
        self.meta: dict[str, str] = {}
        self.by_topic: dict[str, list[dict[str, Any]]] = {}
        self.complete = False
        self.cut_short: str | None = None
        topics: dict[int, str] = {}
        with path.open("rb") as stream:
            try:
                for record in StreamReader(stream, emit_chunks=False).records:
                    if isinstance(record, Channel):
                        topics[record.id] = record.topic
                    elif isinstance(record, Message):
                        self.by_topic.setdefault(topics[record.channel_id], []).append(json.loads(record.data))
                    elif isinstance(record, Metadata) and record.name == "tether":
                        self.meta = dict(record.metadata)
                    elif isinstance(record, Footer):
                        self.complete = True
            except McapError as exc:  # the chunk being filled when the writer died
                self.cut_short = str(exc)

    def __getitem__(self, topic: str) -> list[dict[str, Any]]:
        return self.by_topic.get(topic, [])

    def ticks(self) -> list[int]:
        return [m["tick"] for m in self["/joint_states"]]


def recordings(daemon: Daemon) -> list[Recording]:
    folder = daemon.settings_path.parent / "recordings"
    return [Recording(p) for p in sorted(folder.glob("*.mcap"))]


def stopped(daemon: Daemon) -> Daemon:
    """SIGTERM and wait: every file closed, the newest buffer file too."""
    daemon.send_signal(signal.SIGTERM)
    assert daemon.wait_exit(20) == 0
    daemon.exit_expected = True
    return daemon


def job_files(daemon: Daemon, name: str) -> list[Recording]:
    return [r for r in recordings(daemon) if r.meta.get("kind") == "job" and r.meta.get("job") == name]


def vase(tmp_path: Path, height_mm: float = 0.3) -> Path:
    out = tmp_path / "vase.gcode"
    subprocess.run([sys.executable, str(REPO / "examples" / "vase.py"), str(out), "--radius-mm", "12",
                    "--height-mm", str(height_mm)], check=True)
    return out


def printer(tmp_path: Path, extra: str = "") -> str:
    # The vase starts and ends with 700 mm of z between home and the bed: at printer9's 50 mm/s in z that is most
    # of a test's half minute; here z goes as fast as x and y (what is recorded is the same).
    text = PRINTER9.read_text().replace("max_speed_mm_s = 300.0\nmax_accel_mm_s2 = 2500.0\n",
                                        "max_speed_mm_s = 300.0\nmax_accel_mm_s2 = 2500.0\n"
                                        "axis_max_speed_mm_s = { x = 300.0, y = 300.0, z = 300.0, e = 120.0 }\n"
                                        "axis_max_accel_mm_s2 = { x = 3000.0, y = 3000.0, z = 3000.0, e = 10000.0 }\n")
    assert "axis_max_speed_mm_s" in text
    return text + f'\n[server]\nprogram_dirs = ["{tmp_path}"]\n\n[recorder]\nflush_s = {FLUSH_S}\n{extra}'


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


# ----- the live Foxglove client -------------------------------------------------------------------------------


async def live_joint_states(port: int, seconds: float) -> tuple[str, list[dict[str, Any]]]:
    """Connect, subscribe to /joint_states, collect its messages for ``seconds``: (subprotocol, messages)."""
    import aiohttp

    got: list[dict[str, Any]] = []
    async with aiohttp.ClientSession() as session, session.ws_connect(
            f"ws://127.0.0.1:{port}", protocols=("foxglove.sdk.v1", "foxglove.websocket.v1")) as ws:
        channel = None
        async with asyncio.timeout(10):
            while channel is None:
                frame = await ws.receive()
                assert frame.type == aiohttp.WSMsgType.TEXT, frame
                message = json.loads(frame.data)
                if message["op"] == "advertise":
                    channel = next((c for c in message["channels"] if c["topic"] == "/joint_states"), None)
        assert channel["encoding"] == "json" and channel["schemaName"] == "sensor_msgs/JointState"
        await ws.send_str(json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": channel["id"]}]}))
        loop = asyncio.get_running_loop()
        end = loop.time() + seconds
        while (left := end - loop.time()) > 0:
            try:
                frame = await ws.receive(timeout=left)
            except TimeoutError:
                break
            if frame.type == aiohttp.WSMsgType.BINARY and frame.data[0] == 1:
                subscription, _log_ns = struct.unpack_from("<IQ", frame.data, 1)
                assert subscription == 7
                got.append(json.loads(frame.data[13:]))
        protocol = ws.protocol or ""
    return protocol, got


# ----- the printer ------------------------------------------------------------------------------------------


def test_a_vase_print_is_recorded_tick_by_tick_with_every_command_and_the_fault(
        tetherd: StartDaemon, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Speed change, trim, pause, reverse, a link fault and its clear, to the end of the print; the live server
    on beside it."""
    program = vase(tmp_path)
    port = free_port()
    daemon = tetherd(config_text=printer(tmp_path, f"\n[foxglove]\nenabled = true\nport = {port}\n"
                                                   f"rate_hz = {LIVE_HZ}\n"))
    received: list[tuple[int, list[float]]] = []

    async def subscriber(client: Client) -> None:
        async with await client.subscribe(["setpoints"], rate_hz=50.0) as sub:
            async for note in sub:
                received.append((note.sample["tick"], note.sample["position"]))

    async def body() -> tuple[str, list[dict[str, Any]]]:
        async with await Client.connect(daemon.socket_path) as client:
            watcher = asyncio.ensure_future(subscriber(client))
            await client.call("load", {"path": str(program)})
            await client.call("start")
            await until(lambda: status(client), lambda s: s["job"]["progress"] > 0.02, timeout=20,
                        what="the print to get going")
            live = await live_joint_states(port, 2.0)
            await client.call("set", {"path": "speed_factor", "value": 3.0})
            await client.call("trim", {"cable": "cable3", "mm": 0.8})
            await client.call("pause")
            await until(lambda: status(client), lambda s: all(a["velocity"] == 0.0 for a in s["axes"]),
                        timeout=10, what="paused at rest")
            await client.call("reverse")
            await asyncio.sleep(0.5)
            await client.call("resume")
            await asyncio.sleep(0.3)
            await client.call("sim.inject", {"transport": "winches", "fault": "heartbeat_stop"})
            await wait_state(client, "fault", timeout=15)
            await client.call("sim.inject", {"transport": "winches", "fault": "clear"})
            assert (await clear_when_at_rest(client))["state"] == "ready"
            await client.call("resume")
            await wait_state(client, "idle", timeout=60)
            await asyncio.sleep(0.3)
            watcher.cancel()
            return live

    protocol, live = asyncio.run(body())
    [job] = job_files(stopped(daemon), "vase.gcode")
    assert job.complete and job.cut_short is None
    ticks = job.ticks()
    assert ticks == sorted(set(ticks)), "a tick recorded twice or out of order"
    every = [t for r in recordings(daemon) for t in r.ticks()]
    assert len(every) == len(set(every)), "a tick in two files"
    # Ticks absent from the file are deadlines the loop skipped and snapshots the core could not send (both its
    # own counts, a few times a second), none else.
    files = recordings(daemon)
    after = files[[r.path for r in files].index(job.path) + 1]  # the buffer file the recorder went on with
    first, last = job["/loop"][0], after["/loop"][0]
    counted = (last["skipped_ticks"] - first["skipped_ticks"] + last["core_dropped"] - first["core_dropped"])
    absent = sum(b - a - 1 for a, b in itertools.pairwise(ticks))
    assert absent <= counted + 5, (absent, counted)
    assert last["recorder_dropped"] == 0
    # What a subscriber was sent is what was recorded for that tick.
    recorded = {m["tick"]: m["position"] for r in recordings(daemon) for m in r["/joint_states"]}
    during = [(t, p) for t, p in received if ticks[0] <= t <= ticks[-1]]
    assert len(during) > 100
    assert all(recorded[t] == p for t, p in during)
    # Each command with its peer (this process). The load and start may land in the buffer file just before the
    # job's: the job's file opens with the first tick that has the job, after the replies.
    commands = [c for r in files for c in r["/commands"]]
    mine = [(c["method"], c["ok"]) for c in commands if c["uid"] == os.getuid() and c["pid"] == os.getpid()]
    for method in ("load", "start", "set", "trim", "pause", "reverse", "resume", "sim.inject", "clear"):
        assert (method, True) in mine, (method, mine)
    assert [c["params"] for c in commands if c["method"] == "set"] == [{"path": "speed_factor",
                                                                               "value": 3.0}]
    states = [s["state"] for s in job["/state"]]
    # The states ticks ran in (a `clear` answered by `resume` before the next tick leaves ready unseen).
    for state in ("running", "paused", "reversing", "fault"):
        assert state in states, states
    assert after["/state"][0]["state"] == "idle"  # the job ended: the buffer goes on
    [fault] = [s for s in job["/state"] if s["state"] == "fault"]
    assert "winches" in fault["reason"]
    assert any("winches" in entry["message"] and entry["level"] == 4 for entry in job["/log"])
    # The limits layer's action, the planner's view, the 3D scene.
    assert any(entry["mode"] == "follow" for entry in job["/limiter"])
    assert any(entry["mode"] == "hold" for entry in job["/limiter"])
    assert max(p["speed_factor"] for p in job["/planner"]) == 3.0
    assert any(p.get("trims_mm", {}).get("cable3") == 0.8 for p in job["/planner"])
    assert job["/printer/print"] and len(job["/printer/print"][0]["tensions_n"]) == 9
    assert {e["id"] for u in job["/scene"] for e in u["entities"]} >= {"frame", "cables"}
    # Live: the subprotocol the SDK serves, joint states at the configured rate.
    assert protocol in ("foxglove.sdk.v1", "foxglove.websocket.v1")
    assert LIVE_HZ * 2.0 * 0.7 <= len(live) <= LIVE_HZ * 2.0 * 1.3 + 2, len(live)
    assert len(live[0]["position"]) == 10 and live[0]["name"][0] == "cable1"
    # Offline, from the CLI (the daemon is gone).
    capsys.readouterr()
    assert tetherctl(["record", "list", "--dir", str(job.path.parent), "--json"]) == 0
    listed = json.loads(capsys.readouterr().out)
    assert [(e["kind"], e["job"]) for e in listed] == [("buffer", None), ("job", "vase.gcode"), ("buffer", None)]
    assert tetherctl(["record", "summary", str(job.path), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["job"] == "vase.gcode" and summary["complete"] and summary["ticks"] == len(ticks)
    assert len(summary["faults"]) == 1 and "winches" in summary["faults"][0]
    assert 0 < summary["peak_speed"]["cable1"] <= 400.0 and summary["peak_tension_n"]["cable7"] > 20.0
    out = tmp_path / "out.mcap"
    assert tetherctl(["record", "export", "vase.gcode", "--dir", str(job.path.parent), "--out", str(out)]) == 0
    assert Recording(out).ticks() == ticks


def test_kill_9_mid_job_leaves_the_recording_readable_up_to_its_last_flush(tetherd: StartDaemon,
                                                                           tmp_path: Path) -> None:
    program = vase(tmp_path, height_mm=3.0)
    daemon = tetherd(config_text=printer(tmp_path))

    at_kill: list[int] = []

    async def body() -> None:
        async with await Client.connect(daemon.socket_path) as client:
            await client.call("load", {"path": str(program)})
            await client.call("start")
            await until(lambda: status(client), lambda s: s["job"]["progress"] > 0.05, timeout=20,
                        what="the print to get going")
            async with await client.subscribe(["setpoints"], rate_hz=250.0) as sub:
                async for note in sub:
                    at_kill.append(note.sample["tick"])
                    daemon.exit_expected = True
                    os.kill(daemon.pid, signal.SIGKILL)
                    break

    with contextlib.suppress(ConnectionLost):
        asyncio.run(body())
    [tick_at_kill] = at_kill
    daemon.wait_exit(5)
    [job] = job_files(daemon, "vase.gcode")
    assert not job.complete and job.cut_short is not None  # no footer: the writer never closed it
    ticks = job.ticks()
    assert ticks[-1] - ticks[0] > 250  # over a second of the job made it to disk
    lost_s = (tick_at_kill - ticks[-1]) / 250.0
    # At most one flush interval and the recorder thread's batch are lost.
    assert 0 <= lost_s <= FLUSH_S + 0.1, lost_s


# ----- the spider and the lidar ---------------------------------------------------------------------------


def _as_text(sample: dict[str, Any]) -> str:
    return json.dumps(sample, sort_keys=True)


def test_a_spider_walk_records_its_feet_and_pose(tetherd: StartDaemon) -> None:
    examples = REPO / "examples"
    daemon = tetherd(config_text=(examples / "spider.toml").read_text()
                     + f'\n[server]\nprogram_dirs = ["{examples}"]\n')
    received: list[dict[str, Any]] = []

    async def body() -> None:
        async with await Client.connect(daemon.socket_path) as client:
            await client.call("load", {"path": str(examples / "spider-live.toml")})
            await client.call("start")
            await client.call("pose", {"name": "stand"})
            await asyncio.sleep(2.5)
            await client.call("walk", {"direction": "forward", "speed_mm_s": 20.0})
            async with await client.subscribe(["feet"], rate_hz=5.0) as sub:
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(4):
                        async for note in sub:
                            received.append(note.sample)
            await client.call("stop")
            await wait_state(client, "idle", timeout=20)
            await asyncio.sleep(0.3)

    asyncio.run(body())
    [job] = job_files(stopped(daemon), "live control")
    assert job.complete
    recorded = {_as_text(s) for s in job["/spider/feet"]}
    assert len(received) >= 10 and all(_as_text(s) in recorded for s in received)
    poses = job["/spider/pose"]
    assert poses[-1]["pose"]["position"]["x"] > poses[0]["pose"]["position"]["x"]  # it walked forward
    assert max(p["pose"]["position"]["z"] for p in poses) == pytest.approx(0.09)  # stood at its 90 mm
    swinging = [any(s["swinging"]) for s in job["/spider/feet"]]
    assert any(swinging) and not all(swinging)
    entities = {e["id"] for u in job["/scene"] for e in u["entities"]}
    assert entities >= {"feet", "body"}
    assert {t["child_frame_id"] for m in job["/tf"] for t in m["transforms"]} == {"body"}


def test_a_lidar_scan_records_the_ranges_the_planner_reported(tetherd: StartDaemon) -> None:
    examples = REPO / "examples"
    daemon = tetherd(config_text=(examples / "lidar.toml").read_text().replace('"examples/', f'"{REPO}/examples/'))
    received: list[dict[str, Any]] = []

    async def body() -> None:
        async with await Client.connect(daemon.socket_path) as client:
            async with await client.subscribe(["scan"], rate_hz=4.0) as sub:
                await client.call("load", {"program": 'name = "one turn"\nrevolutions = 1\n'})
                await client.call("start")
                async with asyncio.timeout(30):
                    async for note in sub:
                        received.append(note.sample)
                        if (await status(client))["state"] == "idle":
                            break
            await asyncio.sleep(0.3)

    asyncio.run(body())
    [job] = job_files(stopped(daemon), "one turn")
    raw = {_as_text(s) for r in recordings(daemon) for s in r["/lidar/raw"]}
    during = [s for s in received if s["beams"] > 0]
    assert len(during) >= 5 and all(_as_text(s) in raw for s in during)
    for standard, sample in zip(job["/lidar/scan"], job["/lidar/raw"], strict=True):
        assert standard["ranges"] == [None if r is None else r * 1e-3 for r in sample["ranges"]]
        assert standard["start_angle"] == sample["angle_min"] and standard["end_angle"] == sample["angle_max"]
    assert any(r is not None for r in job["/lidar/scan"][-1]["ranges"])
