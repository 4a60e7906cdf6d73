"""tetherctl commands for legged robots (the gait planner): walk, move, reach, pose, and the offline ik check."""

from __future__ import annotations

import argparse
from pathlib import Path

from rich.console import Console
from rich.table import Table
from rich.text import Text

from tether.planners.gait.commands import (
    DEFAULT_SPEED_MM_S,
    DEFAULT_YAW_RATE_RAD_S,
    DIRECTIONS,
    MAX_TARGET_MM,
    PoseReply,
    ReachReply,
    VelocityReply,
)
from tether.protocol.cli import EXIT_ERROR, EXIT_OK, CommandFactory, _finite_float, _Rpc

EXIT_UNREACHED = 1


def _coordinate_mm(text: str) -> float:
    """A foot target's coordinate: finite and within the solver's range (refused up front, as a usage error)."""
    value = _finite_float(text)
    if abs(value) > MAX_TARGET_MM:
        raise argparse.ArgumentTypeError(f"must be within ±{MAX_TARGET_MM:g} mm, not {text}")
    return value


def _mm(values: list[float]) -> str:
    return "(" + ", ".join(f"{v:.2f}" for v in values) + ")"


def _render_velocity(out: Console, r: VelocityReply) -> None:
    out.print(f"{r.gait}: vx {r.vx_mm_s:g} mm/s, vy {r.vy_mm_s:g} mm/s, yaw {r.yaw_rad_s:g} rad/s "
              f"(cycle {r.cycle_s:g} s, stride {r.stride_mm:.0f} mm)")


def _render_reach(out: Console, r: ReachReply) -> None:
    out.print(f"{r.leg} reaching: angles " + ", ".join(f"{a:.4f}" for a in r.angles_rad) + " rad")


def _render_pose(out: Console, r: PoseReply) -> None:
    out.print(f"{r.name}: height {r.height_mm:g} mm, roll {r.roll_rad:g} rad, pitch {r.pitch_rad:g} rad")


def _ik(args: argparse.Namespace, out: Console) -> int:
    # Imported here: the solver needs numpy, which no other command loads.
    from tether.daemon.settings import SettingsError, load_settings
    from tether.planners.gait.config import GaitOptions
    from tether.planners.gait.offline import solve_leg

    err = Console(stderr=True, markup=False)
    try:
        settings = load_settings(Path(args.config))
    except SettingsError as exc:
        err.print(Text.assemble(("error: ", "bold red"), str(exc)), soft_wrap=True)
        return EXIT_ERROR
    if settings.planner.kind != "gait":
        err.print(f"error: {args.config}: planner.kind is {settings.planner.kind!r}, not 'gait': no legs to solve",
                  soft_wrap=True)
        return EXIT_ERROR
    try:
        report = solve_leg(GaitOptions.model_validate(settings.planner.options), args.leg, (args.x, args.y, args.z))
    except KeyError as exc:
        err.print(f"error: {exc.args[0]}", soft_wrap=True)
        return EXIT_ERROR
    if args.json:  # allow_nan=False: a NaN would be a solver bug, never invalid JSON on stdout
        out.print_json(data=report.model_dump(mode="json", exclude={"leg", "axes", "target", "iterations"}),
                       allow_nan=False)
    else:
        table = Table(title=f"{report.leg} to {_mm(report.target)} mm (body frame)", title_justify="left")
        table.add_column("joint")
        table.add_column("angle rad", justify="right")
        table.add_column("position mm", justify="right")
        for name, angle, joint in zip(report.axes, report.angles_rad, report.joints, strict=False):
            table.add_row(name, f"{angle:.5f}", _mm(joint))
        table.add_row("foot", "", _mm(report.foot))
        out.print(table)
        verdict = "reached" if report.reached else "NOT reached: the closest point the servos allow"
        fabrik = f" after {report.iterations} FABRIK iterations" if report.iterations else ""
        out.print(f"{verdict}, error {report.error_mm:.4f} mm{fabrik}")
    return EXIT_OK if report.reached else EXIT_UNREACHED


def register(command: CommandFactory) -> None:
    walk = command("walk", run=_Rpc(
        "walk", VelocityReply, _render_velocity,
        lambda a: {"direction": a.direction, "speed_mm_s": a.speed, "yaw_rate_rad_s": a.yaw_rate,
                   **({"gait": a.gait} if a.gait else {})}))
    walk.add_argument("direction", choices=list(DIRECTIONS))
    walk.add_argument("--speed", metavar="MM_S", type=_finite_float, default=DEFAULT_SPEED_MM_S,
                      help=f"for forward, backward, left, right (default {DEFAULT_SPEED_MM_S:g})")
    walk.add_argument("--yaw-rate", metavar="RAD_S", type=_finite_float, default=DEFAULT_YAW_RATE_RAD_S,
                      help=f"for the turns (default {DEFAULT_YAW_RATE_RAD_S:g})")
    walk.add_argument("--gait", choices=["creep", "trot"], help="default: the settings' gait")

    move = command("move", run=_Rpc(
        "move", VelocityReply, _render_velocity,
        lambda a: {"vx_mm_s": a.vx, "vy_mm_s": a.vy, "yaw_rad_s": a.yaw, **({"gait": a.gait} if a.gait else {})}))
    move.add_argument("--vx", metavar="MM_S", type=_finite_float, default=0.0, help="forward")
    move.add_argument("--vy", metavar="MM_S", type=_finite_float, default=0.0, help="to the left")
    move.add_argument("--yaw", metavar="RAD_S", type=_finite_float, default=0.0, help="anticlockwise from above")
    move.add_argument("--gait", choices=["creep", "trot"])

    reach = command("reach", run=_Rpc("reach", ReachReply, _render_reach,
                                      lambda a: {"leg": a.leg, "x_mm": a.x, "y_mm": a.y, "z_mm": a.z}))
    reach.add_argument("leg", metavar="LEG")
    for name in ("x", "y", "z"):
        reach.add_argument(name, metavar=name.upper(), type=_coordinate_mm)

    pose = command("pose", run=_Rpc(
        "pose", PoseReply, _render_pose,
        lambda a: {"name": a.name, "roll_rad": a.roll, "pitch_rad": a.pitch,
                   **({"height_mm": a.height} if a.height is not None else {})}))
    pose.add_argument("name", choices=["stand", "sit", "rest"])
    pose.add_argument("--height", metavar="MM", type=_finite_float, help="body height (default: the pose's)")
    pose.add_argument("--roll", metavar="RAD", type=_finite_float, default=0.0)
    pose.add_argument("--pitch", metavar="RAD", type=_finite_float, default=0.0)

    ik = command("ik", offline=_ik)
    ik.add_argument("leg", metavar="LEG")
    for name in ("x", "y", "z"):
        ik.add_argument(name, metavar=name.upper(), type=_coordinate_mm)
    ik.add_argument("--config", required=True, metavar="FILE", help="settings file with the gait planner's legs")
