"""``tetherctl sim report``: the physics scenarios offline (no daemon) and the servo sizing they give: per scenario
what the robot achieved, per joint the peak and RMS torque and peak power, and the stall torque to buy."""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rich.console import Console
from rich.table import Table
from rich.text import Text

from tether.protocol.cli import EXIT_ERROR, CommandFactory, _print_json, command_group

if TYPE_CHECKING:
    from tether.daemon.sim.sizing import Report, Result

EXIT_OK = 0


def _report(args: argparse.Namespace, out: Console) -> int:
    # Imported here: the physics needs MuJoCo, which no other command loads.
    from tether.daemon.settings import SettingsError, load_settings
    from tether.daemon.sim import sizing
    from tether.planners.base import JobError

    err = Console(stderr=True, markup=False)
    try:
        settings = load_settings(Path(args.config))
        report = sizing.run(settings, sizing.scenarios(args.distance_mm))
    except (SettingsError, JobError) as exc:
        err.print(Text.assemble(("error: ", "bold red"), str(exc)), soft_wrap=True)
        return EXIT_ERROR
    if args.plot:
        sizing.plot(report, Path(args.plot))
    if args.json:
        _print_json(out, {"scenarios": [_scenario_json(r) for r in report.results],
                          "joints": [{"joint": n.joint, "peak_N_m": n.peak_N_m, "rms_N_m": n.rms_N_m,
                                      "peak_power_W": n.peak_power_W, "stall_N_m": n.stall_N_m,
                                      "worst": n.worst} for n in sizing.needs(report)]})
    else:
        print_report(report, out)
    return EXIT_OK


def print_report(report: Report, out: Console) -> None:
    """The scenarios' table, the per-joint sizing table and the answer."""
    from tether.daemon.sim import sizing

    results = report.results
    need = sizing.needs(report)
    limit = results[0].metrics.limit_N_m
    table = Table(title=f"physics scenarios (servo torque limit {limit:g} N m)", title_justify="left")
    for heading in ("scenario", "forward mm", "course deg", "turned deg", "height mm", "tilt deg", "slip mm (stance)",
                    "peak N m", "at limit", "fell"):
        table.add_column(heading, justify="left" if heading == "scenario" else "right")
    for r in results:
        m = r.metrics
        course = "-" if m.course_error_rad is None else f"{math.degrees(m.course_error_rad):.1f}"
        table.add_row(r.scenario.name, f"{m.forward_mm:.0f}", course,
                      f"{math.degrees(m.heading_change_rad):.1f}",
                      f"{m.height_min_mm:.0f}-{m.height_max_mm:.0f}", f"{math.degrees(m.tilt_max_rad):.1f}",
                      f"{m.slip_max_mm:.1f}", f"{m.peak_torque_N_m.max():.2f}",
                      f"{m.saturated_share.max():.0%}",
                      Text("FELL", "bold red") if m.fell else Text("no", "green"))
    out.print(table)
    joints = Table(title="servo sizing (worst leg, every scenario)", title_justify="left")
    for heading in ("joint", "peak N m", "RMS N m", "peak power W", f"stall >= N m (x{sizing.MARGIN:g})",
                    "peak in"):
        joints.add_column(heading, justify="left" if heading in ("joint", "peak in") else "right")
    for n in need:
        joints.add_row(n.joint, f"{n.peak_N_m:.2f}", f"{n.rms_N_m:.2f}", f"{n.peak_power_W:.2f}",
                       f"{n.stall_N_m:.2f}", n.worst)
    out.print(joints)
    strongest = max(need, key=lambda n: n.peak_N_m)
    out.print(f"The servos must stall at {strongest.stall_N_m:.2f} N m or more ({strongest.joint} peaks at "
              f"{strongest.peak_N_m:.2f} N m) and deliver {max(n.peak_power_W for n in need):.2f} W at peak.")
    if any(r.metrics.saturated_share.max() > 0.01 for r in results):
        out.print("[bold red]Some servos spent time at their torque limit: the need is above what the limit "
                  "let them show; raise torque_limit_N_m to see it.[/]")


def _scenario_json(r: Result) -> dict[str, Any]:
    m = r.metrics
    return {"name": r.scenario.name, "finished": r.finished, "forward_mm": m.forward_mm, "lateral_mm": m.lateral_mm,
            "course_error_rad": m.course_error_rad, "heading_change_rad": m.heading_change_rad,
            "height_min_mm": m.height_min_mm, "height_max_mm": m.height_max_mm, "tilt_max_rad": m.tilt_max_rad,
            "slip_mm": m.slip_mm.tolist(), "slip_max_mm": m.slip_max_mm, "peak_torque_N_m": m.peak_torque_N_m.tolist(),
            "rms_torque_N_m": m.rms_torque_N_m.tolist(), "saturated_share": m.saturated_share.tolist(),
            "peak_power_W": m.peak_power_W.tolist(), "fell": m.fell, "fell_at_s": m.fell_at_s}


def register(command: CommandFactory) -> None:
    sim = command_group(command("sim"), "sim_command")
    report = sim("report", "run the physics scenarios (stand, walk 1 m with each gait and speed, turn 90 deg) and "
                 "print what the servos must deliver", offline=_report)
    report.add_argument("--config", required=True, metavar="FILE",
                        help="settings with a gait planner and a servo_serial transport with a physics table")
    report.add_argument("--distance-mm", type=float, default=1000.0, help="length of each walk (default 1000)")
    report.add_argument("--plot", metavar="PNG", help="write body height, tilt and torques to this image")
