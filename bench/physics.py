"""The physics scenarios in full (stand up; walk 1 m with the creep at 10 and 20 mm/s and the trot at 20, 40 and
60 mm/s; turn 90 degrees), offline on the MuJoCo model of examples/spider-physics.toml, and the servo sizing they
give (the same report as ``tetherctl sim report``), with the plot written to build/physics-sizing.png.

    python -m bench.physics [--distance-mm 1000] [--plot build/physics-sizing.png]

Speed, beside a peer measured in the same run: each scenario's physics time over its wall time (the real-time
factor: above 1, the model could be stepped in real time with that much to spare), and the same gait script run
through the planner and the limits layer alone, with no physics, as the daemon's tick would run it.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from rich.console import Console

from tether.daemon.machine import axis_spec
from tether.daemon.safety import Limiter
from tether.daemon.settings import Settings, load_settings
from tether.daemon.sim import sizing
from tether.daemon.sim.physics_offline import TRACKING_RAD
from tether.planners.base import Feedback, JobSource, Motion
from tether.planners.gait.planner import GaitPlanner
from tether.protocol.cli_physics import print_report

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "examples" / "spider-physics.toml"


def planner_only_s(settings: Settings, script: str, ticks: int) -> float:
    """Wall time of ``ticks`` planner ticks through the limits layer (no physics): the peer."""
    axes = axis_spec(settings)
    planner = GaitPlanner(GaitPlanner.Options.model_validate(settings.planner.options), axes)
    limiter = Limiter(axes, np.full(len(axes.names), TRACKING_RAD))
    limiter.reset(axes.home)
    planner.begin(planner.prepare(JobSource(name="bench", text=script)), axes.home.copy())
    feedback = Feedback(axes.home.copy(), np.zeros(len(axes.names)))
    dt_s = 1.0 / settings.loop.rate_hz
    began = time.perf_counter()
    for _ in range(ticks):
        result = planner.step(dt_s, Motion.FORWARD, feedback)
        limiter.apply(result.position, dt_s, result.velocity)
    return time.perf_counter() - began


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--distance-mm", type=float, default=1000.0)
    parser.add_argument("--plot", type=Path, default=ROOT / "build" / "physics-sizing.png")
    args = parser.parse_args()
    settings = load_settings(EXAMPLE)
    report = sizing.run(settings, sizing.scenarios(args.distance_mm))
    out = Console(width=140)
    print_report(report, out)
    args.plot.parent.mkdir(parents=True, exist_ok=True)
    sizing.plot(report, args.plot)
    out.print(f"plot: {args.plot}")
    out.print("\nspeed (offline, one core): physics s per wall s, and the planner alone on the same script")
    for r in report.results:
        physics_s = float(r.recording.t_s[-1])
        ticks = round(physics_s * settings.loop.rate_hz)
        alone = planner_only_s(settings, r.scenario.script, ticks)
        out.print(f"  {r.scenario.name:28s} {physics_s:6.1f} s of physics in {r.wall_s:5.2f} s: "
                  f"{physics_s / r.wall_s:5.1f}x real time; planner alone {alone:5.2f} s "
                  f"(physics run / planner alone = {r.wall_s / alone:4.1f}x)")


if __name__ == "__main__":
    main()
