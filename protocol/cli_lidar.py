"""tetherctl commands for the lidar planner: ``lidar set`` (live range and speed) and ``lidar plot``."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from rich.console import Console
from rich.text import Text

from tether.planners.lidar import LidarSettingsResult, ScanResult
from tether.protocol import cli
from tether.protocol.client import Client
from tether.protocol.scanplot import PlotUnavailable, plot_scan


def _render_settings(out: Console, result: LidarSettingsResult) -> None:
    out.print(Text(f"range {result.range_mm:g} mm, head speed {result.speed_deg_s:g} °/s"))


def _set_params(args: argparse.Namespace) -> dict[str, float]:
    params = {"range_mm": args.range_mm, "speed_deg_s": args.speed_deg_s}
    return {k: v for k, v in params.items() if v is not None}


async def _plot(client: Client, args: argparse.Namespace, out: Console) -> int:
    params = {} if args.last is None else {"last": args.last}
    scan = await client.call_typed("lidar.scan", params, ScanResult, timeout=args.timeout)
    path = Path(args.out)
    try:
        beams, hits = plot_scan(scan.model_dump(), path)
    except (PlotUnavailable, ValueError) as exc:
        Console(stderr=True, markup=False).print(Text.assemble(("error: ", "bold red"), str(exc)))
        return cli.EXIT_ERROR
    if args.json:
        out.print_json(data={"path": os.path.abspath(path), "beams": beams, "hits": hits})
    else:
        out.print(Text(f"wrote {path}: {beams} beams, {hits} hits"), soft_wrap=True)
    return cli.EXIT_OK


def register(command: cli.CommandFactory) -> None:
    lidar = cli.command_group(command("lidar"), "lidar_command")
    lidar_set = lidar("set", "change the beam range and head speed now",
                      cli._Rpc("lidar.set", LidarSettingsResult, _render_settings, _set_params))
    lidar_set.add_argument("--range-mm", type=cli._positive_float, metavar="MM")
    lidar_set.add_argument("--speed-deg-s", type=cli._positive_float, metavar="DEG_S")
    plot = lidar("plot", "draw the scan (red beams, green hits) to a .png or .svg", _plot)
    plot.add_argument("out", metavar="OUT", help="file to write; .png or .svg")
    plot.add_argument("--last", type=cli._positive_int, metavar="N", help="only the newest N beams")
