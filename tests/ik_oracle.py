"""The independent checks for the leg solver, sharing no code with it: a 3-joint leg in closed form (coxa by atan2,
femur and tibia by the law of cosines), written from the geometry alone; for any chain, forward kinematics by
rotation matrices, and the reachable point closest to a target by a dense search over the joint ranges refined
by a pattern search."""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from tether.daemon.settings import load_settings
from tether.planners.gait.config import GaitOptions

SPIDER = Path(__file__).resolve().parents[1] / "examples" / "spider.toml"


def spider_options() -> GaitOptions:
    return GaitOptions.model_validate(load_settings(SPIDER).planner.options)


def closed_form(options: GaitOptions, leg: str, target: np.ndarray, knee_up: bool = True,
                behind: bool = False) -> np.ndarray:
    """(coxa, femur, tibia) in rad, each in [-pi, pi], putting ``leg``'s foot on ``target`` (body frame, mm), knee
    above the foot (tibia negative) when ``knee_up``; ``behind``: the coxa turned away from the target, the leg
    reaching back over the coxa axis. NaN when out of reach. Limits are not applied."""
    spec = options.legs[leg]
    coxa_mm, femur_mm, tibia_mm = (j.bone_mm[0] for j in options.joints_of(leg))
    d = target - np.array(spec.mount_mm)
    c, s = math.cos(spec.mount_yaw_rad), math.sin(spec.mount_yaw_rad)
    x, y = c * d[0] + s * d[1], -s * d[0] + c * d[1]  # in the mount frame
    coxa = math.atan2(y, x) + (math.pi if behind else 0.0)
    r = (-1 if behind else 1) * math.hypot(x, y) - coxa_mm
    z = d[2]
    reach2 = r * r + z * z
    cos_knee = (reach2 - femur_mm**2 - tibia_mm**2) / (2 * femur_mm * tibia_mm)
    if abs(cos_knee) > 1:
        return np.full(3, np.nan)
    tibia = -math.acos(cos_knee) if knee_up else math.acos(cos_knee)
    femur = math.atan2(z, r) - math.atan2(tibia_mm * math.sin(tibia), femur_mm + tibia_mm * math.cos(tibia))
    return np.array([math.remainder(a, 2 * math.pi) for a in (coxa, femur, tibia)])


def foot_of(options: GaitOptions, leg: str, angles: np.ndarray) -> np.ndarray:
    """Forward kinematics of the same leg in closed form."""
    spec = options.legs[leg]
    coxa_mm, femur_mm, tibia_mm = (j.bone_mm[0] for j in options.joints_of(leg))
    coxa, femur, tibia = angles
    r = coxa_mm + femur_mm * math.cos(femur) + tibia_mm * math.cos(femur + tibia)
    z = femur_mm * math.sin(femur) + tibia_mm * math.sin(femur + tibia)
    yaw = spec.mount_yaw_rad + coxa
    return np.array(spec.mount_mm) + np.array([r * math.cos(yaw), r * math.sin(yaw), z])


def feet_of(options: GaitOptions, leg: str, angles: np.ndarray) -> np.ndarray:
    """``foot_of`` for many angle rows (N, 3) at once."""
    spec = options.legs[leg]
    coxa_mm, femur_mm, tibia_mm = (j.bone_mm[0] for j in options.joints_of(leg))
    coxa, femur, tibia = angles.T
    r = coxa_mm + femur_mm * np.cos(femur) + tibia_mm * np.cos(femur + tibia)
    z = femur_mm * np.sin(femur) + tibia_mm * np.sin(femur + tibia)
    yaw = spec.mount_yaw_rad + coxa
    return np.array(spec.mount_mm) + np.column_stack([r * np.cos(yaw), r * np.sin(yaw), z])


def chain_feet(root: np.ndarray, frame: np.ndarray, axes: np.ndarray, bones: np.ndarray,
               angles: np.ndarray) -> np.ndarray:
    """The end (N, 3) of any serial chain for angle rows (N, J), by rotation matrices: joint j turns about
    ``axes[j]`` and carries ``bones[j]``, both in its parent's frame (``frame`` for the first joint)."""
    turned = np.repeat(frame[None], len(angles), axis=0)
    end = np.repeat(root[None], len(angles), axis=0).astype(float)
    for j, (axis, bone) in enumerate(zip(axes, bones, strict=True)):
        unit = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
        turned = turned @ Rotation.from_rotvec(unit[None] * angles[:, j, None]).as_matrix()
        end = end + turned @ np.asarray(bone, dtype=float)
    return end


def closest_point(feet: Callable[[np.ndarray], np.ndarray], lower: np.ndarray, upper: np.ndarray,
                  target: np.ndarray, levels: int = 41, rounds: int = 36) -> tuple[float, np.ndarray]:
    """(distance, point): the reachable point nearest ``target`` for a chain whose end ``feet`` gives for angle rows
    within [lower, upper]. A dense grid over the joint ranges; from each of its local minima near the best, a
    pattern search (the best of a 5-point-per-joint stencil, its spacing halved every round) to the minimum."""
    joints = len(lower)
    axes = [np.linspace(lo, hi, levels) for lo, hi in zip(lower, upper, strict=True)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, joints)
    distance = np.linalg.norm(feet(grid) - target, axis=1).reshape((levels,) * joints)
    padded = np.pad(distance, 1, constant_values=np.inf)
    minimum = np.ones(distance.shape, dtype=bool)
    for axis in range(joints):  # no face neighbour is lower
        for shift in (-1, 1):
            minimum &= distance <= np.roll(padded, shift, axis=axis)[(slice(1, -1),) * joints]
    centres = grid[minimum.ravel() & (distance.ravel() <= distance.min() + 30.0)]
    stencil = np.array(list(itertools.product(np.arange(-2, 3), repeat=joints)), dtype=float)  # (5**J, J)
    spacing = (upper - lower) / (levels - 1)
    for _ in range(rounds):
        trial = np.clip(centres[:, None] + stencil * spacing, lower, upper)  # (C, 5**J, J)
        d = np.linalg.norm(feet(trial.reshape(-1, joints)) - target, axis=1).reshape(trial.shape[:2])
        centres = trial[np.arange(len(centres)), np.argmin(d, axis=1)]
        spacing = spacing / 2
    ends = feet(centres)
    d = np.linalg.norm(ends - target, axis=1)
    return float(d.min()), ends[int(np.argmin(d))]
