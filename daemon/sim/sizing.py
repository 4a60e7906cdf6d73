"""Servo sizing (the thesis's question "what power must the servos have"): the physics scenarios run offline for
each gait and speed, and per joint the peak and RMS torque and the peak mechanical power they asked of the servos.

``SCENARIOS`` are the full versions (1 m walks, a 90 degree turn); ``scenarios(distance_mm)`` shortens the walks.
The answer per joint kind (coxa, femur, tibia) is the largest peak over every scenario; a servo should stall at
``MARGIN`` times that at least, since a hobby servo's torque falls with speed and its gears are rated below stall.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tether.daemon.settings import Settings
from tether.daemon.sim import physics_scenarios as sc
from tether.daemon.sim.physics_offline import run_script
from tether.daemon.sim.physics_setup import physics_setup
from tether.daemon.sim.scenario_metrics import Metrics, Recording, evaluate

#: Stall torque a servo should have, as a multiple of the largest peak the scenarios asked for.
MARGIN = 2.0


def scenarios(distance_mm: float = 1000.0) -> list[sc.Scenario]:
    return [sc.stand(),
            sc.walk("creep", distance_mm, 10.0), sc.walk("creep", distance_mm, 20.0),
            sc.walk("trot", distance_mm, 20.0), sc.walk("trot", distance_mm, 40.0),
            sc.walk("trot", distance_mm, 60.0),
            sc.turn(math.pi / 2, 0.1)]


@dataclass(frozen=True)
class Result:
    scenario: sc.Scenario
    metrics: Metrics
    recording: Recording
    finished: bool
    wall_s: float


@dataclass(frozen=True)
class JointNeed:
    joint: str  # a joint name of the chain (coxa, femur, tibia): the worst of its legs
    peak_N_m: float
    rms_N_m: float
    peak_power_W: float
    worst: str  # the scenario that asked for the peak

    @property
    def stall_N_m(self) -> float:
        return MARGIN * self.peak_N_m


@dataclass(frozen=True)
class Report:
    axes: tuple[str, ...]  # the model's axes: the order of every per-joint array
    results: list[Result]


def run(settings: Settings, chosen: list[sc.Scenario]) -> Report:
    results = []
    for scenario in chosen:
        began = time.perf_counter()
        offline = run_script(settings, scenario.script)
        metrics = evaluate(offline.recording, offline.physics.torque_limit_N_m, start_s=scenario.walk_from_s)
        results.append(Result(scenario, metrics, offline.recording, offline.finished,
                              time.perf_counter() - began))
    return Report(physics_setup(settings).spider.axes, results)


def needs(report: Report) -> list[JointNeed]:
    """Per joint name, the largest peak and RMS torque and peak power over every leg and scenario."""
    axes, results = report.axes, report.results
    kinds = list(dict.fromkeys(a.split(".", 1)[1] for a in axes))
    out = []
    for kind in kinds:
        cols = [i for i, a in enumerate(axes) if a.split(".", 1)[1] == kind]
        peaks = np.array([r.metrics.peak_torque_N_m[cols].max() for r in results])
        out.append(JointNeed(
            joint=kind, peak_N_m=float(peaks.max()),
            rms_N_m=float(max(r.metrics.rms_torque_N_m[cols].max() for r in results)),
            peak_power_W=float(max(r.metrics.peak_power_W[cols].max() for r in results)),
            worst=results[int(peaks.argmax())].scenario.name))
    return out


def plot(report: Report, path: Path) -> None:
    """Body height and tilt over time per scenario, and per-joint peak and RMS torque against the limit."""
    axes, results = report.axes, report.results
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (height, tilt, torque) = plt.subplots(3, 1, figsize=(10, 11))
    for r in results:
        height.plot(r.recording.t_s, r.recording.height_mm(), label=r.scenario.name, linewidth=0.8)
        tilt.plot(r.recording.t_s, np.degrees(r.recording.tilt_rad()), linewidth=0.8)
    height.set(ylabel="body height (mm)", title="physics scenarios (offline, MuJoCo)")
    height.legend(fontsize=7, ncol=2)
    tilt.set(xlabel="time (s)", ylabel="body tilt (deg)")
    x = np.arange(len(axes))
    width = 0.8 / len(results)
    for k, r in enumerate(results):
        torque.bar(x + k * width, r.metrics.peak_torque_N_m, width, label=r.scenario.name)
        torque.scatter(x + k * width, r.metrics.rms_torque_N_m, color="black", s=4, zorder=3)
    torque.axhline(results[0].metrics.limit_N_m, color="red", linestyle="--", linewidth=1, label="torque limit")
    torque.set_xticks(x + 0.4 - width / 2, axes, rotation=45, fontsize=7)
    torque.set(ylabel="peak torque (N m); dots: RMS")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
