"""The recorder in-process, from hand-made snapshots: a full disk drops and says so, rotation and retention, the
standard-schema geometry (against scipy's rotations), and the offline summary."""

from __future__ import annotations

import logging
import math
import os
import time
from pathlib import Path
from typing import IO

import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from tests.e2e_util import PRINTER9
from tether.daemon.recorder import Recorder
from tether.daemon.recorder.messages import quaternion
from tether.daemon.settings import Settings, load_settings, with_value
from tether.daemon.snapshot import JobView, Snapshot
from tether.protocol import recordings
from tether.protocol.states import State


def settings(tmp_path: Path, **recorder: object) -> Settings:
    s = with_value(load_settings(PRINTER9), "recorder.path", str(tmp_path))
    for name, value in recorder.items():
        s = with_value(s, f"recorder.{name}", value)
    return s


def snap(tick: int, state: State = State.IDLE, job: JobView | None = None) -> Snapshot:
    n = 10
    return Snapshot(tick=tick, t=time.monotonic(), started_ns=0, state=state, reason=None, idle=job is None,
                    at_rest=True, position=[float(tick)] * n, velocity=[1.0] * n, feedback_position=[None] * n,
                    feedback_velocity=[None] * n, job=job, progress=(0.0, 0.0, 0.0), speed_factor=1.0, planner={},
                    loop={"skipped_ticks": 0}, transports=[], rate_hz=250.0,
                    requested=[float(tick) + 0.5] * n)


def run(recorder: Recorder, snaps: list[Snapshot], spacing_s: float = 0.0) -> None:
    recorder.start()
    for s in snaps:
        recorder.offer(s)
        if spacing_s:
            time.sleep(spacing_s)
    recorder.close()


def test_a_full_disk_drops_snapshots_says_so_and_recording_resumes_when_it_can(
        tmp_path: Path, caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch) -> None:
    import tether.daemon.recorder.recorder as module

    monkeypatch.setattr(module, "RETRY_S", 0.1)  # the retry, without the wait
    full = {"on": True}

    def opener(path: Path) -> IO[bytes]:
        return open("/dev/full", "wb") if full["on"] else path.open("xb")

    recorder = Recorder(settings(tmp_path, flush_s=0.05), opener=opener)
    caplog.set_level(logging.WARNING, "tether.daemon.recorder")
    recorder.start()
    for tick in range(20):
        recorder.offer(snap(tick))
        time.sleep(0.01)
    deadline = time.monotonic() + 5
    while recorder.disk_dropped == 0 and time.monotonic() < deadline:
        time.sleep(0.02)
    assert recorder.disk_dropped > 0
    assert "cannot write" in caplog.text and "No space left" in caplog.text
    full["on"] = False
    tick, seen_again = 20, None
    deadline = time.monotonic() + 5
    while (seen_again is None or tick < seen_again + 20) and time.monotonic() < deadline:
        recorder.offer(snap(tick))
        if seen_again is None and any(tmp_path.glob("*.mcap")):  # the retry found room: a file is open
            seen_again = tick
        tick += 1
        time.sleep(0.01)
    recorder.close()
    assert seen_again is not None and "recording again" in caplog.text, "no recording once the disk had room"
    [entry] = recordings.listing(tmp_path)
    ticks = [b["tick"] for _, _, b in recordings.read_file(entry.path, {"/joint_states"}).messages]
    # The first snapshots, offered to a full disk, are not in the file; from the retry that found room on, every
    # one is, in order.
    assert ticks == list(range(ticks[0], tick)) and 0 < ticks[0] <= seen_again


def test_a_job_gets_its_own_file_and_the_buffer_rotates_and_is_pruned(tmp_path: Path) -> None:
    recorder = Recorder(settings(tmp_path, segment_s=1.0, buffer_minutes=0.5))
    job = JobView(1, "part one", None, 10.0, {})
    snaps = ([snap(t) for t in range(30)] + [snap(t, State.RUNNING, job) for t in range(30, 60)]
             + [snap(t) for t in range(60, 90)])
    run(recorder, snaps, spacing_s=0.05)
    entries = recordings.listing(tmp_path)
    kinds = [(e.kind, e.job) for e in entries]
    assert ("job", "part_one") in kinds and kinds.count(("buffer", None)) >= 3  # 1.5 s each side of the job
    ticks = [b["tick"] for e in entries for _, _, b in recordings.read_file(e.path, {"/joint_states"}).messages]
    assert ticks == list(range(90))  # each exactly once, across the files
    [job_entry] = [e for e in entries if e.kind == "job"]
    job_ticks = [b["tick"] for _, _, b in recordings.read_file(job_entry.path, {"/joint_states"}).messages]
    assert job_ticks == list(range(30, 60))
    # Retention: buffer files older than buffer_minutes go, the job stays.
    old = time.time() - 3600
    for e in entries:
        os.utime(e.path, (old, old))
    recorder = Recorder(settings(tmp_path, buffer_minutes=0.5))
    run(recorder, [snap(100)])
    left = recordings.listing(tmp_path)
    assert [e.kind for e in left].count("job") == 1 and all(e.stamp > entries[-1].stamp or e.kind == "job"
                                                           for e in left)


def test_the_oldest_files_go_beyond_the_total_size(tmp_path: Path) -> None:
    for i in range(5):
        (tmp_path / recordings.file_name("printer9", f"2026010{i}T000000.000Z", "job", f"j{i}")).write_bytes(
            b"x" * 600_000)
    run(Recorder(settings(tmp_path, max_total_mb=2.0)), [snap(0)])
    left = [e.job for e in recordings.listing(tmp_path) if e.kind == "job"]
    assert left == ["j2", "j3", "j4"]


def test_summary_and_export_of_a_recording(tmp_path: Path) -> None:
    job = JobView(1, "s", None, 1.0, {})
    snaps = [snap(t, State.RUNNING, job) for t in range(10)] + [snap(12, State.FAULT, job)]
    run(Recorder(settings(tmp_path)), snaps)
    [entry] = [e for e in recordings.listing(tmp_path) if e.kind == "job"]
    found = recordings.summary(entry.path)
    assert found.ticks == 11 and found.missed_ticks == 2 and found.job == "s" and found.complete
    assert found.faults == ["fault: no reason given"] and found.peak_speed["cable1"] == 1.0
    out = tmp_path / "out" / "x.mcap"
    out.parent.mkdir()
    assert recordings.export([entry.path], out) > 11
    assert recordings.read_file(out).complete


@given(st.floats(-math.pi, math.pi), st.floats(-1.5, 1.5), st.floats(-math.pi, math.pi))
def test_quaternion_matches_scipy(roll: float, pitch: float, yaw: float) -> None:
    q = quaternion(roll, pitch, yaw)
    x, y, z, w = Rotation.from_euler("xyz", [roll, pitch, yaw]).as_quat()
    sign = 1.0 if w * q["w"] + x * q["x"] + y * q["y"] + z * q["z"] >= 0 else -1.0
    assert [q["x"], q["y"], q["z"], q["w"]] == pytest.approx([sign * x, sign * y, sign * z, sign * w], abs=1e-9)
