"""One leg's inverse kinematics from a settings file, for ``tetherctl ik`` (no daemon)."""

from __future__ import annotations

from pydantic import BaseModel

from tether.planners.gait.config import GaitOptions, build_chains, seed_angles
from tether.planners.gait.fabrik import forward_kinematics
from tether.planners.gait.ik import Solver


class IkReport(BaseModel):
    leg: str
    axes: list[str]
    angles_rad: list[float]  # root joint first
    joints: list[list[float]]  # every joint from the root to the foot, mm, body frame
    foot: list[float]
    target: list[float]
    reached: bool
    error_mm: float
    iterations: int


def solve_leg(options: GaitOptions, leg: str, target: tuple[float, float, float]) -> IkReport:
    """Solve ``leg`` for a foot target in the body frame (mm), from the configured seed, as the planner would."""
    if leg not in options.legs:
        raise KeyError(f"no leg {leg!r} (legs: {', '.join(options.legs)})")
    chains = build_chains(options)
    seed = seed_angles(options)
    targets = forward_kinematics(chains, seed)[:, -1]  # the other legs stay where they are: only leg i is asked
    i = list(options.legs).index(leg)
    targets[i] = target
    solution = Solver(chains, iterations=options.iterations, tolerance_mm=options.tolerance_mm).solve(targets, seed)
    return IkReport(leg=leg, axes=[f"{leg}.{j.name}" for j in options.joints_of(leg)],
                    angles_rad=solution.angles[i].tolist(), joints=solution.joints[i].tolist(),
                    foot=solution.foot[i].tolist(), target=list(target), reached=bool(solution.reached[i]),
                    error_mm=float(solution.error_mm[i]), iterations=solution.iterations)
