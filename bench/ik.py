"""Benchmark: inverse kinematics for the spider's 12 servos (4 legs), tether's solver against ikpy.

    .venv/bin/python -m bench.ik [--ticks N] [--targets N] [--smoke]

Two target sets, solved in the same run with the same joint bounds (examples/spider.toml), the solvers taking
turns every 25 targets so a change of load on the host hits them alike:

- per tick: the feet of the real gait planner walking forward and turning, tick by tick at 250 Hz, and the time the
  planner's own solver took for them inside its tick (for the share of the tick budget). Each solver starts from
  its own previous solution, as a planner would (tether solves the 4 legs in one call; ikpy solves each leg on its
  own);
- cold: the feet of uniformly random angles within the joint limits (so every target is reachable), each solved
  from the configured seed.

Solvers: tether as the planner runs it (the closed form, the spider's legs allowing it), tether's general path
(constrained FABRIK and its Newton finish, what a chain without a closed form gets), and ikpy. Accuracy is
measured against the closed-form leg (tests/ik_oracle.py): foot error of each solver's angles, and how many targets
each misses by more than 1 mm. ``--smoke`` runs a tiny size in a few seconds (to catch a broken benchmark).
"""

from __future__ import annotations

import argparse
import asyncio
import time
import warnings
from collections.abc import Callable

import numpy as np
from ikpy.chain import Chain
from ikpy.link import OriginLink, URDFLink

from tests.ik_oracle import SPIDER, closed_form, foot_of, spider_options
from tether.daemon.machine import axis_spec
from tether.daemon.settings import load_settings
from tether.planners.base import Feedback, JobSource, Motion
from tether.planners.gait import commands as c
from tether.planners.gait.config import GaitOptions, build_chains, seed_angles
from tether.planners.gait.fabrik import forward_kinematics
from tether.planners.gait.ik import Solution, Solver
from tether.planners.gait.planner import GaitPlanner

DT_S = 0.004
TICK_US = DT_S * 1e6
FAIL_MM = 1.0
#: Targets each solver takes in a row before the next one's turn.
CHUNK = 25
#: A solver: (targets of all legs (L, 3), start angles (L, J)) -> angles (L, J).
Solve = Callable[[np.ndarray, np.ndarray], np.ndarray]


def ikpy_leg(options: GaitOptions, leg: str) -> Chain:
    joints = options.joints_of(leg)
    links: list[OriginLink | URDFLink] = [OriginLink()]
    offset = [0.0, 0.0, 0.0]
    for joint in joints:
        links.append(URDFLink(name=joint.name, origin_translation=offset, origin_orientation=[0.0, 0.0, 0.0],
                              rotation=list(joint.rotation_axis), bounds=(joint.min_rad, joint.max_rad)))
        offset = list(joint.bone_mm)
    links.append(URDFLink(name="foot", origin_translation=offset, origin_orientation=[0.0, 0.0, 0.0],
                          rotation=None, joint_type="fixed"))
    return Chain(links, active_links_mask=[False] + [True] * len(joints) + [False])


def ikpy_solver(options: GaitOptions) -> Solve:
    """Four ikpy solves, each leg's target turned into its mount frame."""
    legs = list(options.legs)
    chains = [ikpy_leg(options, leg) for leg in legs]
    mounts = [(np.array(options.legs[leg].mount_mm), options.legs[leg].mount_yaw_rad) for leg in legs]

    def solve(target: np.ndarray, start: np.ndarray) -> np.ndarray:
        out = np.empty_like(start)
        for i, chain in enumerate(chains):
            mount, yaw = mounts[i]
            d = target[i] - mount
            local = [np.cos(yaw) * d[0] + np.sin(yaw) * d[1], -np.sin(yaw) * d[0] + np.cos(yaw) * d[1], d[2]]
            solution = chain.inverse_kinematics(local, initial_position=np.concatenate([[0.0], start[i], [0.0]]))
            out[i] = solution[1:-1]
        return out

    return solve


def tether_solver(options: GaitOptions, closed_form: bool) -> Solve:
    solver = Solver(build_chains(options), iterations=options.iterations, tolerance_mm=options.tolerance_mm,
                    closed_form=closed_form)
    return lambda target, start: solver.solve(target, start).angles


class TimedSolver(Solver):
    """The planner's own solver, timing each call (wall and CPU, ns) inside the planner's tick."""

    def __init__(self, options: GaitOptions) -> None:
        super().__init__(build_chains(options), iterations=options.iterations, tolerance_mm=options.tolerance_mm)
        self.times: list[tuple[int, int]] = []

    def solve(self, target: np.ndarray, start: np.ndarray) -> Solution:
        t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
        solution = super().solve(target, start)
        self.times.append((time.perf_counter_ns() - t0, time.thread_time_ns() - c0))
        return solution


def walking_targets(ticks: int, phase_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Body-frame foot targets (ticks, 4, 3) of the gait planner standing up, walking forward, then turning, and the
    time (ticks, 2: wall, CPU in ns) its own solver took for them inside its tick."""
    settings = load_settings(SPIDER)
    axes = axis_spec(settings)
    options = GaitOptions.model_validate(settings.planner.options)
    planner = GaitPlanner(options, axes)
    planner.ik = timed = TimedSolver(options)
    planner.begin(planner.prepare(JobSource(name="live", text="live = true")), axes.home.copy())
    feedback = Feedback(np.zeros(len(axes.names)), np.zeros(len(axes.names)))
    planner.step(DT_S, Motion.FORWARD, feedback)
    commands = [c.PoseParams(name="stand"), c.WalkParams(direction="forward", speed_mm_s=20.0),
                c.WalkParams(direction="turn-left", yaw_rate_rad_s=0.1)]
    handlers = [planner._pose, planner._walk, planner._walk]
    phases = []
    for handler, command in zip(handlers, commands, strict=True):
        asyncio.run(handler(command))
        ticks_of_phase = []
        for _ in range(int(phase_s / DT_S)):
            timed.times.clear()
            planner.step(DT_S, Motion.FORWARD, feedback)
            (tick_time,) = timed.times  # one solve a tick, all legs
            ticks_of_phase.append((planner._to_body(planner.feet), tick_time))
        phases.append(ticks_of_phase)
    # Consecutive ticks from the end of the walk and of the turn (the solver warm-starts from the last one).
    half = ticks // 2
    chosen = phases[1][-half:] + phases[2][-(ticks - half):]
    return np.array([feet for feet, _ in chosen]), np.array([spent for _, spent in chosen])


def cold_targets(options: GaitOptions, count: int, rng: np.random.Generator) -> np.ndarray:
    chains = build_chains(options)
    return np.array([forward_kinematics(chains, rng.uniform(chains.lower, chains.upper))[:, -1]
                     for _ in range(count)])


def errors(options: GaitOptions, targets: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Foot error (mm) of each solution, by the closed-form forward kinematics; also checks the closed form
    itself reaches each target (so every target counted is reachable)."""
    legs = list(options.legs)
    out = np.empty(targets.shape[:2])
    for k in range(len(targets)):
        for i, leg in enumerate(legs):
            assert np.all(np.isfinite(closed_form(options, leg, targets[k, i])))
            out[k, i] = np.linalg.norm(foot_of(options, leg, angles[k, i]) - targets[k, i])
    return out


def run(rows: dict[str, tuple[Solve, np.ndarray]], targets: np.ndarray,
        warm: bool) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Each row's angles, wall time and CPU time (ns) per target: its solver from its seed (then, when ``warm``,
    from its previous solution). The rows take turns every CHUNK targets: often enough that a change of load on
    the host hits them alike, seldom enough that each runs with its own code in the caches, as in a planner's loop
    (solve by solve, ikpy's calls evict tether's and would more than triple its time)."""
    out = {name: (np.empty(targets.shape), np.empty(len(targets)), np.empty(len(targets))) for name in rows}
    starts = {name: seed for name, (_, seed) in rows.items()}
    for first in range(0, len(targets), CHUNK):
        for name, (solve, _) in rows.items():
            for k in range(first, min(first + CHUNK, len(targets))):
                t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
                angles = solve(targets[k], starts[name])
                out[name][2][k] = time.thread_time_ns() - c0
                out[name][1][k] = time.perf_counter_ns() - t0
                out[name][0][k] = angles
                if warm:
                    starts[name] = angles
    return out


def report(title: str, options: GaitOptions, targets: np.ndarray, rows: dict[str, tuple[Solve, np.ndarray]],
           warm: bool) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Print one table; returns each row's wall and CPU times (ns)."""
    print(f"\n{title}: {len(targets)} ticks x {targets.shape[1]} legs")
    print(f"{'solver':<22}{'p50 us':>9}{'p99 us':>9}{'p99 cpu us':>12}{'median mm':>11}{'max mm':>9}{'> 1 mm':>8}")
    times = {}
    for name, (angles, wall, cpu) in run(rows, targets, warm).items():
        err = errors(options, targets, angles)
        print(f"{name:<22}{np.percentile(wall, 50) / 1e3:>9.1f}{np.percentile(wall, 99) / 1e3:>9.1f}"
              f"{np.percentile(cpu, 99) / 1e3:>12.1f}{np.median(err):>11.2e}{err.max():>9.3f}"
              f"{int((err > FAIL_MM).sum()):>8}")
        times[name] = (wall, cpu)
    return times


def ratio(times: dict[str, tuple[np.ndarray, np.ndarray]], peer: str, name: str) -> str:
    return f"{np.percentile(times[peer][0], 50) / np.percentile(times[name][0], 50):.0f}x"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ticks", type=int, default=400)
    parser.add_argument("--targets", type=int, default=250)
    parser.add_argument("--smoke", action="store_true", help="a tiny size, a few seconds")
    args = parser.parse_args()
    ticks, count, phase_s = (20, 10, 1.0) if args.smoke else (args.ticks, args.targets, 10.0)
    warnings.filterwarnings("ignore")  # ikpy warns about the fixed origin link on every chain
    options = spider_options()
    seed = seed_angles(options)
    tether, fabrik, ikpy = (tether_solver(options, closed_form=True), tether_solver(options, closed_form=False),
                            ikpy_solver(options))
    rows = {"tether (closed form)": (tether, seed), "tether, FABRIK path": (fabrik, seed),
            "ikpy (4 solves)": (ikpy, seed)}
    targets, in_planner = walking_targets(ticks, phase_s)
    walk = report("per tick, walking (warm start)", options, targets, rows, warm=True)
    wall, cpu = (np.percentile(in_planner[:, i], 99) / 1e3 for i in (0, 1))
    print(f"p50: ikpy / tether = {ratio(walk, 'ikpy (4 solves)', 'tether (closed form)')} (target >= 150x), "
          f"ikpy / FABRIK path = {ratio(walk, 'ikpy (4 solves)', 'tether, FABRIK path')}\n"
          f"inside the planner's tick: p50 {np.percentile(in_planner[:, 0], 50) / 1e3:.1f} us, p99 {wall:.1f} us "
          f"= {100 * wall / TICK_US:.1f} % of a 250 Hz tick ({100 * cpu / TICK_US:.1f} % in CPU time; target <= 5 %)")
    rows["ikpy, start at 0"] = (ikpy, np.zeros_like(seed))  # as ikpy is usually called
    cold = report("cold, random reachable targets (any angles within the limits)", options,
                  cold_targets(options, count, np.random.default_rng(1)), rows, warm=False)
    print(f"p50: ikpy / tether = {ratio(cold, 'ikpy (4 solves)', 'tether (closed form)')} (target >= 100x), "
          f"ikpy / FABRIK path = {ratio(cold, 'ikpy (4 solves)', 'tether, FABRIK path')}")

if __name__ == "__main__":
    main()
