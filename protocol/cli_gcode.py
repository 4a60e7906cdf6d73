"""tetherctl commands of the G-code cable printer: ``plan`` (offline preflight) and ``trim`` (live)."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table
from rich.text import Text

from tether.protocol.cli import EXIT_ERROR, EXIT_OK, CommandFactory, _clock, _finite_float, _print_json, _Rpc
from tether.protocol.client import Client

EXIT_USAGE = 2


def _plan(args: argparse.Namespace, out: Console) -> int:
    """Parse, plan and check FILE for the machine in --config; no daemon needed."""
    from tether.daemon.machine import Machine
    from tether.daemon.settings import SettingsError, load_settings
    from tether.planners.gcode.planner import GcodePlanner

    err = Console(stderr=True, markup=False)

    def usage(message: str) -> int:
        err.print(Text.assemble(("error: ", "bold red"), message), soft_wrap=True)
        return EXIT_USAGE

    try:
        settings = load_settings(Path(args.config))
    except SettingsError as exc:
        return usage(str(exc))
    if settings.planner.kind != "gcode":
        return usage(f"{args.config} drives the {settings.planner.kind!r} planner, not gcode")
    if not Path(args.file).is_file():
        return usage(f"{args.file}: no such file")
    machine = Machine(settings)  # built, not opened: the planner, and the transports for their wire budgets
    planner = machine.planner
    assert isinstance(planner, GcodePlanner)
    logging.getLogger("tether").setLevel(logging.ERROR)  # unsupported codes are in the report, once each
    report = planner.plan_report(args.file, args.rate or settings.loop.rate_hz).as_dict()
    report["wire"] = {}
    for slot in machine.slots:
        budget = slot.transport.wire_budget()
        if budget is None:
            continue
        report["wire"][slot.transport.name] = {"max_rate_hz": budget.max_rate_hz, "detail": budget.detail}
        if settings.loop.rate_hz > budget.max_rate_hz:
            report["violations"].append({"line": 0, "kind": "wire_budget", "message": (
                f"loop.rate_hz {settings.loop.rate_hz:g} Hz is more than transport {slot.transport.name} carries "
                f"({budget.max_rate_hz:.0f} Hz: {budget.detail})")})
    if args.json:
        _print_json(out, report)
    else:
        _render_plan(out, args.file, report)
    return EXIT_ERROR if report["violations"] else EXIT_OK


def _render_plan(out: Console, path: str, r: dict[str, Any]) -> None:
    head = Table.grid(padding=(0, 2))
    head.add_row("program", path)
    head.add_row("lines", f"{r['lines']:,}")
    head.add_row("moves", f"{r['moves']:,} ({r['segments']:,} segments)")
    head.add_row("estimated time", _clock(r["duration_s"]))
    head.add_row("path length", f"{r['path_length_mm'] / 1000:,.2f} m ({r['extrude_length_mm'] / 1000:,.2f} m "
                                "extruding)")
    if r["extent_mm"]:
        lo, hi = r["extent_mm"]["min"], r["extent_mm"]["max"]
        head.add_row("extent", " ".join(f"{a} {lo[i]:.1f}..{hi[i]:.1f}" for i, a in enumerate("xyz")) + " mm")
    out.print(head)
    cables = Table(title="cables")
    for heading in ("cable", "min mm", "max mm", "peak mm/s"):
        cables.add_column(heading, justify="left" if heading == "cable" else "right")
    for name, c in r["cables"].items():
        cables.add_row(name, f"{c['min_mm']:.1f}", f"{c['max_mm']:.1f}", f"{c['peak_speed_mm_s']:.1f}")
    out.print(cables)
    if r["unsupported"]:
        out.print("unsupported (ignored): " + ", ".join(f"{code} x{n}" for code, n in sorted(r["unsupported"].items())))
    for name, wire in r.get("wire", {}).items():
        out.print(f"wire budget of {name}: {wire['max_rate_hz']:.0f} Hz ({wire['detail']})")
    for note in r["notes"]:
        out.print(f"note: line {note['line']}: {note['message']}")
    if r["violations"]:
        table = Table(title=f"violations ({', '.join(f'{n} {k}' for k, n in r['violation_counts'].items())})")
        for heading in ("line", "kind", "message"):
            table.add_column(heading)
        for v in r["violations"]:
            table.add_row(str(v["line"]), v["kind"], v["message"])
        out.print(table)
    else:
        out.print(Text("no violations", style="green"))


def _render_trims(out: Console, result: Any) -> None:
    out.print(" ".join(f"{name} {mm:+.3f}" for name, mm in result.trims_mm.items()))


def register(command: CommandFactory) -> None:
    plan = command("plan", offline=_plan)
    plan.add_argument("file", metavar="FILE")
    plan.add_argument("--config", metavar="SETTINGS", required=True, help="the machine's settings file")
    plan.add_argument("--rate", metavar="HZ", type=float, help="sample rate of the cable check (default: the "
                      "loop rate in the settings)")

    from tether.planners.gcode.planner import TrimResult

    async def run_trim(client: Client, args: argparse.Namespace, out: Console) -> int:
        rpc = _Rpc("trim", TrimResult, _render_trims,
                   lambda a: {"cable": a.cable, "mm": a.mm, "relative": not a.set})
        return await rpc(client, args, out)

    trim = command("trim", run=run_trim)
    trim.add_argument("cable", metavar="CABLE")
    trim.add_argument("mm", metavar="MM", type=_finite_float, help="change in mm (+ longer, - shorter)")
    trim.add_argument("--set", action="store_true", help="set the trim to MM instead of adding to it")
