"""The physics scenarios as gait scripts (the same text runs offline and as a tetherd job): stand up, walk forward
with the creep (the wave gait: one leg at a time) or the trot, turn in place."""

from __future__ import annotations

import math
from dataclasses import dataclass

from tether.planners.gait.commands import GaitKind

#: Time given to rise from the rest pose to stand before walking (s): the rise and the feet settling onto their
#: stand points take about 9 s, so a walk's own time starts from a settled stand.
STAND_S = 10.0


@dataclass(frozen=True)
class Scenario:
    name: str
    script: str
    walk_from_s: float  # travel and heading are measured from here (the robot stands)


def stand(for_s: float = STAND_S) -> Scenario:
    return Scenario("stand", _script("stand", [("pose = { name = \"stand\" }", for_s)]), 0.0)


def walk(gait: GaitKind, distance_mm: float, speed_mm_s: float) -> Scenario:
    """Walk ``distance_mm`` forward at ``speed_mm_s``. The planner ramps the speed up over a gait cycle and down
    over another after the step: the distance lost to the first is made up by the second."""
    walk_s = distance_mm / speed_mm_s
    line = f'walk = {{ direction = "forward", speed_mm_s = {speed_mm_s:g}, gait = "{gait}" }}'
    name = f"{gait} {distance_mm / 1000:g} m at {speed_mm_s:g} mm/s"
    return Scenario(name, _script(name, [('pose = { name = "stand" }', STAND_S), (line, walk_s)]), STAND_S)


def turn(angle_rad: float, yaw_rate_rad_s: float, gait: GaitKind = "creep") -> Scenario:
    turn_s = angle_rad / yaw_rate_rad_s
    line = f'walk = {{ direction = "turn-left", yaw_rate_rad_s = {yaw_rate_rad_s:g}, gait = "{gait}" }}'
    name = f"turn {math.degrees(angle_rad):g} deg ({gait})"
    return Scenario(name, _script(name, [('pose = { name = "stand" }', STAND_S), (line, turn_s)]), STAND_S)


def trot_then_turn(walk_s: float, turn_s: float, speed_mm_s: float = 40.0, yaw_rate_rad_s: float = 0.3) -> Scenario:
    """The trot forward, then turning left in place with the trot (a short tour for the HIL harness)."""
    walk = f'walk = {{ direction = "forward", speed_mm_s = {speed_mm_s:g}, gait = "trot" }}'
    turn = f'walk = {{ direction = "turn-left", yaw_rate_rad_s = {yaw_rate_rad_s:g}, gait = "trot" }}'
    name = "trot, then turn"
    return Scenario(name, _script(name, [('pose = { name = "stand" }', STAND_S), (walk, walk_s), (turn, turn_s)]),
                    STAND_S)


def _script(name: str, steps: list[tuple[str, float]]) -> str:
    body = "".join(f"\n[[steps]]\n{line}\nfor_s = {for_s:g}\n" for line, for_s in steps)
    return f'name = "{name}"\n{body}'
