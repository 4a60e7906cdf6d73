"""The flight recorder: every snapshot tetherd receives, and every command with its peer, written as MCAP.

On the event loop ``offer`` and ``command`` only append to a bounded deque (well under a microsecond); a thread of
its own turns them into messages (tether.daemon.recorder.messages), encodes them and hands them to the Foxglove
SDK, whose MCAP writer compresses chunks and writes them. A full deque drops snapshots and counts them; so does a
disk that refuses writes: the recorder says so, closes the file (readable up to its last flushed chunk) and tries
a new one every RETRY_S, after deleting what retention allows. Nothing here can stop the machine.

Files: one per job (continued in parts beyond ``max_file_mb``), and outside jobs buffer files of ``segment_s``
each, of which the last ``buffer_minutes`` are kept. The file is flushed (chunk closed, fsync) every ``flush_s``:
that, plus the snapshots still queued, is what a kill -9 or a power loss can lose.
"""

from __future__ import annotations

import collections
import contextlib
import datetime
import json
import logging
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from tether.daemon.recorder import messages as msg
from tether.daemon.recorder.live import Channels, Live
from tether.daemon.settings import RecorderSection, Settings
from tether.daemon.snapshot import Snapshot
from tether.protocol.recordings import default_dir, file_name, listing, safe

log = logging.getLogger(__name__)

#: How often the thread takes what the event loop queued (a batch: one GIL hand-over per batch, not per tick).
BATCH_S = 0.02
#: After a failed write, how long until a new file is tried.
RETRY_S = 5.0
#: How often the loop figures, the planner's state and the printer frame are written again.
SLOW_PERIOD_S = 0.25
SCENE_PERIOD_S = 10.0
RETAIN_PERIOD_S = 30.0
DROPPED_LOG_PERIOD_S = 5.0

Opener = Callable[[Path], IO[bytes]]


def _open_new(path: Path) -> IO[bytes]:
    return path.open("xb")


class Sink:
    """What the SDK writes to: a file that counts its bytes and, at the first error (a full disk), stops
    writing and remembers why, so the SDK goes on and the recorder notices at its next check."""

    def __init__(self, stream: IO[bytes]) -> None:
        self.stream = stream
        self.bytes = 0
        self.failed: OSError | None = None

    def write(self, data: bytes | bytearray) -> int:
        if self.failed is None:
            try:
                self.stream.write(data)
                self.bytes += len(data)
            except OSError as exc:
                self.failed = exc
        return len(data)

    def seek(self, offset: int, whence: int = 0) -> int:
        if self.failed is None:
            try:
                return self.stream.seek(offset, whence)
            except OSError as exc:  # a buffered file writes what it holds before it seeks
                self.failed = exc
        return self.bytes if whence == os.SEEK_CUR else offset

    def refuse(self, exc: Exception) -> None:
        """The SDK said a write failed (it raises RuntimeError for an I/O error it saw)."""
        if self.failed is None:
            self.failed = exc if isinstance(exc, OSError) else OSError(str(exc))

    def flush(self) -> None:
        if self.failed is None:
            try:
                self.stream.flush()
                os.fsync(self.stream.fileno())
            except OSError as exc:
                self.failed = exc
            except (AttributeError, ValueError):  # a stream without a descriptor (tests)
                pass


@dataclass
class Segment:
    path: Path
    sink: Sink
    writer: Any  # foxglove.mcap.MCAPWriter
    target: tuple[Any, ...]  # ("job", id, name) or ("buffer",)
    part: int
    opened_s: float


@dataclass(frozen=True)
class Command:
    ns: int
    method: str
    params: dict[str, Any]
    uid: int
    pid: int
    error: str | None


class Recorder:
    def __init__(self, settings: Settings, *, opener: Opener = _open_new) -> None:
        self.settings = settings
        self.folder = Path(settings.recorder.path) if settings.recorder.path else default_dir()
        self._opener = opener
        self._queue: collections.deque[Snapshot | Command] = collections.deque()
        self._limit = settings.recorder.queue_ticks
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.queue_dropped = 0  # snapshots the writer had no room for
        self.disk_dropped = 0  # snapshots not written because the disk refused
        self.written = 0  # snapshots written
        self.live_port: int | None = None
        self._tick = 0
        # Thread-owned:
        self._segment: Segment | None = None
        self._channels: Channels | None = None
        self._live: Live | None = None
        self._wall_offset_ns = time.time_ns() - time.monotonic_ns()
        self._state: str | None = None
        self._job_id: int | None = None
        self._transports: list[dict[str, Any]] | None = None
        self._core_dropped = 0
        self._slow_due = self._scene_due = self._flush_due = self._retain_due = 0.0
        self._retry_at = self._dropped_log_due = 0.0
        self._dropping_since: int | None = None

    @property
    def enabled(self) -> bool:
        return self.settings.recorder.enabled or self.settings.foxglove.enabled

    def planner_period_s(self) -> float | None:
        """How often the recorder wants the planner's topics sampled (None: it does not)."""
        return 1.0 / self.settings.recorder.planner_rate_hz if self.enabled else None

    # ----- the event loop's side -----------------------------------------------------------------------------

    def start(self) -> None:
        if self.enabled and self._thread is None:
            self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
            self._thread.start()

    def offer(self, snap: Snapshot) -> None:
        self._tick = snap.tick
        if self._thread is None:
            return
        if len(self._queue) >= self._limit:
            self.queue_dropped += 1
            return
        self._queue.append(snap)

    def command(self, method: str, params: dict[str, Any], uid: int, pid: int, error: str | None) -> None:
        """A control command as tetherd handled it: who sent it, and whether it was refused (and why)."""
        if self._thread is not None:
            self._queue.append(Command(time.time_ns(), method, params, uid, pid, error))

    def configure(self, settings: Settings) -> None:
        """The live fields of a reload (retention, segment length, rates): read by the thread at its next use."""
        self.settings = settings
        live = self._live
        if live is not None:
            live.period_ns = int(1e9 / settings.foxglove.rate_hz)

    def close(self) -> None:
        """Write what is queued, close the file and the live server (blocks: call it from a worker thread)."""
        thread, self._thread = self._thread, None
        if thread is not None:
            self._stop.set()
            thread.join()

    # ----- the thread --------------------------------------------------------------------------------------------

    def _run(self) -> None:
        try:
            import foxglove

            self._channels = Channels(foxglove.Context()) if self.settings.recorder.enabled else None
            if self.settings.foxglove.enabled:
                try:
                    self._live = Live(self.settings.foxglove, self.settings.machine.name)
                    self.live_port = self._live.port
                except Exception as exc:  # a port in use: the recording goes on without it
                    log.error("the Foxglove live server could not start on %s:%d: %s", self.settings.foxglove.host,
                              self.settings.foxglove.port, exc)
            while True:
                stopping = self._stop.wait(BATCH_S)
                try:
                    self._drain()
                except Exception:  # a bug in one message: log it, go on with the next batch
                    log.exception("the recorder failed on a batch of snapshots")
                if stopping:
                    break
        except Exception:
            log.exception("the recorder stopped; the machine goes on without it")
        finally:
            self._close_segment()
            if self._live is not None:
                self._live.stop()

    def _drain(self) -> None:
        queue = self._queue
        while queue:
            item = queue.popleft()
            if isinstance(item, Command):
                self._write(msg.command(item.ns, self._tick, item.method, item.params, item.uid, item.pid,
                                        item.error), item.ns, live=True)
            else:
                self._snapshot(item)
        now = time.monotonic()
        segment = self._segment
        if segment is not None and now >= self._flush_due:
            self._flush_due = now + self.settings.recorder.flush_s
            try:
                segment.writer.flush()
            except RuntimeError as exc:
                segment.sink.refuse(exc)
            segment.sink.flush()
        if segment is not None and segment.sink.failed is not None:
            self._failed(segment.sink.failed)
        if now >= self._retain_due:
            self._retain_due = now + RETAIN_PERIOD_S
            self._retain()

    def _snapshot(self, snap: Snapshot) -> None:
        ns = self._wall_offset_ns + int(snap.t * 1e9)
        self._rotate(snap)
        live = self._live is not None and self._live.due(ns)
        names = list(self.settings.axes)
        out: list[msg.Message] = []
        if snap.state.value != self._state:
            out += msg.transition(snap, ns, self._state)
            self._state = snap.state.value
        job_id = snap.job.id if snap.job else None
        if job_id != self._job_id:
            self._job_id = job_id
            job = snap.job
            out.append(("/job", {"tick": snap.tick, "job": None if job is None else {
                "id": job.id, "name": job.name, "path": job.path, "duration_s": job.duration_s,
                "summary": job.summary}}))
        if snap.transports != self._transports:
            self._transports = snap.transports
            out.append(("/transports", {"tick": snap.tick, "transports": snap.transports}))
        now = time.monotonic()
        if snap.dropped > self._core_dropped and now >= self._dropped_log_due:  # said every few seconds at most
            self._dropped_log_due = now + DROPPED_LOG_PERIOD_S
            out.append(msg.log(ns, msg.WARNING, f"the core dropped {snap.dropped - self._core_dropped} snapshots "
                               "(tetherd was not reading, or a catch-up tick came first)"))
            self._core_dropped = snap.dropped
        if now >= self._slow_due:
            self._slow_due = now + SLOW_PERIOD_S
            reached, duration, rate = snap.progress
            out.append(("/loop", {"tick": snap.tick, **snap.loop, "core_dropped": snap.dropped,
                                  "recorder_dropped": self.queue_dropped + self.disk_dropped}))
            out.append(("/planner", {"tick": snap.tick, "speed_factor": snap.speed_factor, "reached_s": reached,
                                     "duration_s": duration, "rate": rate, **snap.planner}))
        if now >= self._scene_due:
            self._scene_due = now + SCENE_PERIOD_S
            out += msg.frame_scene(self.settings, ns)
        for name, sample in snap.samples.items():
            out += msg.planner_sample(self.settings, ns, name, sample)
        self._write(msg.per_tick(snap, ns, names), ns, live=live)
        self._write(out, ns, live=True)
        if self._segment is not None:
            self.written += 1
        elif self.settings.recorder.enabled:
            self.disk_dropped += 1

    def _write(self, messages: list[msg.Message], ns: int, *, live: bool) -> None:
        segment = self._segment if self._segment is not None and self._segment.sink.failed is None else None
        to_live = self._live.channels if live and self._live is not None else None
        if segment is None and to_live is None:
            return
        for topic, body in messages:
            try:
                data = json.dumps(body, separators=(",", ":"), allow_nan=False).encode()
            except ValueError as exc:
                log.warning("not recorded: %s carries what JSON cannot (%s)", topic, exc)
                continue
            if segment is not None and self._channels is not None:
                try:
                    self._channels.log(topic, data, ns)
                except RuntimeError as exc:
                    segment.sink.refuse(exc)
                    segment = None
            if to_live is not None:
                to_live.log(topic, data, ns)

    # ----- files -----------------------------------------------------------------------------------------------

    def _rotate(self, snap: Snapshot) -> None:
        if self._channels is None:
            return
        options = self.settings.recorder
        target: tuple[Any, ...] = ("job", snap.job.id, snap.job.name) if snap.job else ("buffer",)
        segment = self._segment
        now = time.monotonic()
        part = 1
        if segment is not None:
            if segment.target == target:
                if target[0] == "buffer" and now - segment.opened_s < options.segment_s:
                    return
                if target[0] == "job" and segment.sink.bytes < options.max_file_mb * 1e6:
                    return
                part = segment.part + 1
            self._close_segment()
        elif now < self._retry_at:
            return
        self._open_segment(target, part, snap)

    def _open_segment(self, target: tuple[Any, ...], part: int, snap: Snapshot) -> None:
        import foxglove
        from foxglove.mcap import MCAPCompression, MCAPWriteOptions

        assert self._channels is not None
        machine = self.settings.machine.name
        now = datetime.datetime.now(datetime.UTC)
        stamp = now.strftime("%Y%m%dT%H%M%S.") + f"{now.microsecond // 1000:03d}Z"
        job = target[2] if target[0] == "job" else None
        path = self.folder / file_name(machine, stamp, target[0], job, part)
        sink: Sink | None = None
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            sink = Sink(self._opener(path))
            writer = foxglove.open_mcap(sink, context=self._channels.context, writer_options=MCAPWriteOptions(
                compression=MCAPCompression.Zstd, chunk_size=1 << 20, compression_threads=0))
            writer.write_metadata("tether", {
                "machine": machine, "kind": target[0], "job": job or "", "job_id": str(target[1]) if job else "",
                "part": str(part), "axes": json.dumps(list(self.settings.axes)), "planner": self.settings.planner.kind,
                "rate_hz": str(self.settings.loop.rate_hz), "first_tick": str(snap.tick)})
        except (OSError, RuntimeError) as exc:  # RuntimeError: the SDK's word for an I/O error it met
            if sink is not None:  # a file with not even its header: nothing in it to keep
                with contextlib.suppress(OSError):
                    sink.stream.close()
                with contextlib.suppress(OSError):
                    path.unlink()
            self._failed(exc if isinstance(exc, OSError) else OSError(str(exc)))
            return
        self._segment = Segment(path, sink, writer, target, part, time.monotonic())
        self._flush_due = time.monotonic() + self.settings.recorder.flush_s
        self._scene_due = self._slow_due = 0.0  # every file opens with the frame, the loop and the planner's state
        self._state = self._job_id = self._transports = None  # and with the state, the job and the links
        if self._dropping_since is not None:
            log.warning("recording again (%s): %d snapshots were not recorded", path.name,
                        self.disk_dropped - self._dropping_since)
            self._dropping_since = None
        log.debug("recording to %s", path)

    def _close_segment(self) -> None:
        segment, self._segment = self._segment, None
        if segment is None:
            return
        with contextlib.suppress(Exception):
            segment.writer.close()
        segment.sink.flush()
        with contextlib.suppress(OSError):
            segment.sink.stream.close()

    def _failed(self, exc: OSError) -> None:
        """A write refused (a full disk, a folder gone): say so once, drop until a new file can be made."""
        if self._dropping_since is None:
            log.error("the recorder cannot write (%s): it drops snapshots and tries again every %g s; the machine "
                      "goes on", exc, RETRY_S)
            self._dropping_since = self.disk_dropped
        self._retry_at = time.monotonic() + RETRY_S
        if self._segment is not None:
            self._close_segment()
        self._retain()

    def _retain(self) -> None:
        """Delete buffer files older than buffer_minutes, job files older than keep_days, then the oldest until
        the folder is within max_total_mb (the file being written is never deleted)."""
        options: RecorderSection = self.settings.recorder
        current = self._segment.path if self._segment is not None else None
        machine = safe(self.settings.machine.name)
        entries = [e for e in listing(self.folder) if e.path != current and e.machine == machine]
        now = time.time()
        kept = []
        for entry in entries:
            try:
                age_s = now - entry.path.stat().st_mtime
            except FileNotFoundError:
                continue
            limit_s = options.buffer_minutes * 60.0 if entry.kind == "buffer" else options.keep_days * 86400.0
            if age_s > limit_s:
                self._delete(entry.path)
            else:
                kept.append(entry)
        total = sum(e.size_bytes for e in kept) + (self._segment.sink.bytes if self._segment else 0)
        for entry in sorted(kept, key=lambda e: (e.kind != "buffer", e.stamp)):
            if total <= options.max_total_mb * 1e6:
                break
            self._delete(entry.path)
            total -= entry.size_bytes

    @staticmethod
    def _delete(path: Path) -> None:
        with contextlib.suppress(FileNotFoundError):
            path.unlink()
            log.info("recording %s deleted (retention)", path.name)
