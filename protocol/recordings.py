"""The flight recorder's files, read without the daemon: names, listing, reading what a crash left, summaries.

A recording is one MCAP file: a job's (``<machine>-<UTC start>-job-<name>-p<part>.mcap``) or a piece of the rolling
buffer kept outside jobs (``<machine>-<UTC start>-buffer.mcap``). Each begins with a ``tether`` metadata record
naming the machine, the kind and the job. Messages are JSON. A file the recorder had no time to close (kill -9,
power loss) has no summary: it is read from the start up to its last complete chunk, which is what had been
flushed (every ``recorder.flush_s``).
"""

from __future__ import annotations

import itertools
import json
import math
import os
import re
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from mcap.exceptions import McapError
from mcap.records import Message, Metadata
from mcap.stream_reader import StreamReader
from mcap.writer import Writer

SUFFIX = ".mcap"
_NAME = re.compile(r"^(?P<machine>.+?)-(?P<stamp>\d{8}T\d{6}\.\d{3}Z)-(?P<kind>job|buffer)"
                   r"(?:-(?P<job>.*)-p(?P<part>\d+))?$")


def safe(text: str) -> str:
    """A job or machine name as it can stand in a file name."""
    return re.sub(r"[^A-Za-z0-9._]+", "_", text)[:80] or "_"


def file_name(machine: str, stamp: str, kind: str, job: str | None = None, part: int = 1) -> str:
    tail = f"-{safe(job or '')}-p{part}" if kind == "job" else ""
    return f"{safe(machine)}-{stamp}-{kind}{tail}{SUFFIX}"


def default_dir() -> Path:
    """``recordings`` in $STATE_DIRECTORY (systemd's StateDirectory=), else in $XDG_STATE_HOME/tether (the
    journal's folder)."""
    state = os.environ.get("STATE_DIRECTORY")
    if state:
        return Path(state.split(":")[0]) / "recordings"
    base = os.environ.get("XDG_STATE_HOME") or os.path.join(os.path.expanduser("~"), ".local", "state")
    return Path(base) / "tether" / "recordings"


@dataclass(frozen=True)
class Entry:
    path: Path
    machine: str
    stamp: str
    kind: str
    job: str | None
    part: int
    size_bytes: int


def listing(folder: Path) -> list[Entry]:
    """The recordings in ``folder``, oldest first (by the start stamp in their names)."""
    entries = []
    try:
        names = os.listdir(folder)
    except FileNotFoundError:
        return []
    for name in names:
        match = _NAME.match(name.removesuffix(SUFFIX)) if name.endswith(SUFFIX) else None
        if match is None:
            continue
        path = folder / name
        try:
            size = path.stat().st_size
        except FileNotFoundError:  # removed by retention meanwhile
            continue
        entries.append(Entry(path, match["machine"], match["stamp"], match["kind"], match["job"],
                             int(match["part"] or 1), size))
    return sorted(entries, key=lambda e: (e.stamp, e.part))


@dataclass
class Read:
    """What one file holds, in order, and whether it ended cleanly."""

    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    messages: list[tuple[str, int, dict[str, Any]]] = field(default_factory=list)  # (topic, log_time_ns, body)
    complete: bool = False
    error: str | None = None  # why reading stopped early (an unclosed file's last, unflushed chunk)


def read(stream: IO[bytes], topics: set[str] | None = None) -> Read:
    """Every message of an MCAP stream, decoded from JSON, up to the first record that is not whole."""
    out = Read()
    channels: dict[int, str] = {}
    try:
        for record in StreamReader(stream, skip_magic=False, emit_chunks=False).records:
            if isinstance(record, Message):
                topic = channels.get(record.channel_id, "")
                if topics is None or topic in topics:
                    out.messages.append((topic, record.log_time, json.loads(record.data)))
            elif isinstance(record, Metadata):
                out.metadata[record.name] = dict(record.metadata)
            elif type(record).__name__ == "Channel":
                channels[record.id] = record.topic  # type: ignore[attr-defined]
            elif type(record).__name__ == "Footer":
                out.complete = True
    except (McapError, ValueError, EOFError) as exc:  # a file cut short: what came before it stands
        out.error = f"{type(exc).__name__}: {exc}"
    return out


def read_file(path: Path, topics: set[str] | None = None) -> Read:
    with path.open("rb") as stream:
        return read(stream, topics)


def export(paths: list[Path], out: Path) -> int:
    """Join the files (a job's parts, in order) into one closed MCAP file; returns the messages written. A file
    left unclosed by a crash is taken up to its last flushed chunk."""
    writer_stream = out.open("wb")
    writer = Writer(writer_stream)
    writer.start(profile="", library="tether record export")
    schema_ids: dict[str, int] = {}
    channel_ids: dict[str, int] = {}
    count = 0
    with writer_stream:
        for path in paths:
            with path.open("rb") as stream:
                for name, data in read_raw(stream):
                    if name.startswith("metadata:"):
                        writer.add_metadata(name.removeprefix("metadata:"), json.loads(data))
                        continue
                    topic, schema_name, schema, log_time = name.split("\0", 3)
                    if topic not in channel_ids:
                        if schema_name not in schema_ids:
                            schema_ids[schema_name] = writer.register_schema(schema_name, "jsonschema",
                                                                             schema.encode())
                        channel_ids[topic] = writer.register_channel(topic, "json", schema_ids[schema_name])
                    writer.add_message(channel_ids[topic], int(log_time), data, int(log_time))
                    count += 1
        writer.finish()  # type: ignore[no-untyped-call]
    return count


def read_raw(stream: IO[bytes]) -> Iterator[tuple[str, bytes]]:
    """Messages as ("topic\\0schema name\\0schema\\0log time", data) and metadata as ("metadata:NAME", JSON),
    up to the first record that is not whole."""
    schemas: dict[int, tuple[str, str]] = {}
    channels: dict[int, tuple[str, int]] = {}
    try:
        for record in StreamReader(stream, emit_chunks=False).records:
            kind = type(record).__name__
            if kind == "Schema":
                schemas[record.id] = (record.name, record.data.decode())  # type: ignore[attr-defined]
            elif kind == "Channel":
                channels[record.id] = (record.topic, record.schema_id)  # type: ignore[attr-defined]
            elif isinstance(record, Metadata):
                yield f"metadata:{record.name}", json.dumps(dict(record.metadata)).encode()
            elif isinstance(record, Message):
                topic, schema_id = channels[record.channel_id]
                schema_name, schema = schemas.get(schema_id, ("", "{}"))
                yield f"{topic}\0{schema_name}\0{schema}\0{record.log_time}", record.data
    except (McapError, ValueError, EOFError):
        return


@dataclass
class Summary:
    machine: str
    kind: str
    job: str | None
    complete: bool
    duration_s: float
    ticks: int
    missed_ticks: int  # deadlines the loop skipped (its own count) plus ticks absent from the file
    faults: list[str]
    peak_speed: dict[str, float]  # axis -> peak |velocity| of the setpoints, in the axis' unit per s
    peak_tension_n: dict[str, float]
    commands: int


def summary(path: Path) -> Summary:
    found = read_file(path)
    meta = found.metadata.get("tether", {})
    ticks: list[int] = []
    peak: dict[str, float] = {}
    tension: dict[str, float] = {}
    faults: list[str] = []
    missed_first: int | None = None
    missed_last = 0
    times = [t for _, t, _ in found.messages]
    commands = 0
    for topic, _, body in found.messages:
        if topic == "/joint_states":
            ticks.append(int(body["tick"]))
            for name, velocity in zip(body["name"], body["velocity"], strict=True):
                peak[name] = max(peak.get(name, 0.0), abs(velocity))
        elif topic == "/state" and body["state"] in ("fault", "estop"):
            faults.append(f"{body['state']}: {body.get('reason') or 'no reason given'}")
        elif topic == "/loop" and "skipped_ticks" in body:
            missed_first = body["skipped_ticks"] if missed_first is None else missed_first
            missed_last = body["skipped_ticks"]
        elif topic == "/commands":
            commands += 1
        elif topic == "/printer/print" and "tensions_n" in body:
            for name, value in zip(body["cables"], body["tensions_n"], strict=True):
                tension[name] = max(tension.get(name, -math.inf), value)
    absent = sum(b - a - 1 for a, b in itertools.pairwise(ticks) if b > a + 1)
    skipped = missed_last - (missed_first or 0)
    return Summary(machine=meta.get("machine", "?"), kind=meta.get("kind", "?"), job=meta.get("job") or None,
                   complete=found.complete, duration_s=(max(times) - min(times)) / 1e9 if times else 0.0,
                   ticks=len(ticks), missed_ticks=max(absent, skipped), faults=faults, peak_speed=peak,
                   peak_tension_n=tension, commands=commands)
