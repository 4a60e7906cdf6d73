"""``tetherctl record list | export JOB --out FILE.mcap | summary FILE``: the flight recorder's files, offline (no
daemon needed: they are read from the recordings folder with the ``mcap`` reader)."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from rich.console import Console
from rich.table import Table
from rich.text import Text

from tether.protocol import recordings
from tether.protocol.cli import EXIT_ERROR, EXIT_OK, CommandFactory, _print_json, command_group


def _folder(args: argparse.Namespace) -> Path:
    return Path(args.dir) if args.dir else recordings.default_dir()


def _error(text: str) -> int:
    Console(stderr=True, markup=False).print(Text.assemble(("error: ", "bold red"), text), soft_wrap=True)
    return EXIT_ERROR


def _list(args: argparse.Namespace, out: Console) -> int:
    entries = recordings.listing(_folder(args))
    if args.json:
        _print_json(out, [{"path": str(e.path), "machine": e.machine, "started": e.stamp, "kind": e.kind,
                           "job": e.job, "part": e.part, "size_bytes": e.size_bytes} for e in entries])
        return EXIT_OK
    if not entries:
        out.print(Text(f"no recordings in {_folder(args)}"))
        return EXIT_OK
    table = Table("started (UTC)", "machine", "kind", "job", "part", "MB", "file")
    for e in entries:
        table.add_row(e.stamp, e.machine, e.kind, e.job or "", str(e.part), f"{e.size_bytes / 1e6:.2f}", e.path.name)
    out.print(table)
    return EXIT_OK


def _export(args: argparse.Namespace, out: Console) -> int:
    wanted = recordings.safe(args.job)
    parts = [e for e in recordings.listing(_folder(args)) if e.kind == "job" and e.job == wanted]
    if not parts:
        return _error(f"no recording of a job named {args.job!r} in {_folder(args)} (`tetherctl record list`)")
    # The newest run of that job: its last first part and the parts that continue it.
    first = max((i for i, e in enumerate(parts) if e.part == 1), default=0)
    chosen = [parts[first]]
    for entry in parts[first + 1:]:
        if entry.part != chosen[-1].part + 1:
            break
        chosen.append(entry)
    count = recordings.export([e.path for e in chosen], Path(args.out))
    if args.json:
        _print_json(out, {"out": args.out, "parts": [str(e.path) for e in chosen], "messages": count})
    else:
        out.print(Text(f"wrote {args.out}: {count} messages from {len(chosen)} file(s)"), soft_wrap=True)
    return EXIT_OK


def _summary(args: argparse.Namespace, out: Console) -> int:
    path = Path(args.file)
    if not path.is_file():
        return _error(f"{path}: no such file")
    found = recordings.summary(path)
    if args.json:
        _print_json(out, dataclasses.asdict(found))
        return EXIT_OK
    what = f"job {found.job}" if found.job else found.kind
    out.print(Text(f"{path.name}: {found.machine}, {what}, {found.duration_s:.1f} s, {found.ticks} ticks, "
                   f"{found.missed_ticks} missed, {found.commands} commands"
                   + ("" if found.complete else " (not closed: read up to its last flushed chunk)")), soft_wrap=True)
    for fault in found.faults:
        out.print(Text(f"  {fault}", style="red"), soft_wrap=True)
    table = Table("axis", "peak speed /s", "peak tension N")
    for axis, speed in found.peak_speed.items():
        tension = found.peak_tension_n.get(axis)
        table.add_row(axis, f"{speed:.1f}", "" if tension is None else f"{tension:.0f}")
    out.print(table)
    return EXIT_OK


def register(command: CommandFactory) -> None:
    record = command_group(command("record"), "record_command")
    for name, run, help in (("list", _list, "the recordings, oldest first"),
                            ("export", _export, "a job's recording (its parts joined) as one MCAP file"),
                            ("summary", _summary, "duration, faults, peak cable speeds and tensions, missed ticks")):
        sub = record(name, help, offline=run)
        sub.add_argument("--dir", metavar="DIR", help="the recordings folder (default: $STATE_DIRECTORY/recordings, "
                         "else $XDG_STATE_HOME/tether/recordings)")
        if name == "export":
            sub.add_argument("job", metavar="JOB", help="the job's name (as `record list` shows it)")
            sub.add_argument("--out", required=True, metavar="FILE.mcap")
        elif name == "summary":
            sub.add_argument("file", metavar="FILE")
