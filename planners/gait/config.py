"""The gait planner's settings (``[planner.options]``): leg geometry, poses, gaits and limits.

Leg geometry is one joint chain per leg: a mount (position and yaw on the body) and joints, each turning about an
axis fixed in its parent's frame, with a bone to the next joint and the servo's range. A chain given once under
``chain`` serves every leg that does not list its own ``joints``. Joint ``name`` plus the leg's name is the axis
(``leg1.coxa``), and each joint's range must be the axis' ``min_rad`` / ``max_rad``.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from tether.planners.base import AxisSpec
from tether.planners.gait.fabrik import ITERATIONS, TOLERANCE_MM, Chains

Vector = tuple[float, float, float]
#: Joint ranges and axis limits agree when they differ by less than this (rad).
AGREE_RAD = 1e-9


class Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class JointOptions(Model):
    name: str = Field(min_length=1, description="the axis is '<leg>.<name>'")
    rotation_axis: Vector = Field(description="axis the servo turns about, in the parent's frame (the mount's for "
                                  "the first joint: x outward, z up); positive angles turn right-handed about it")
    bone_mm: Vector = Field(description="from this joint to the next (or the foot) at angle 0, in the parent's frame; "
                            "perpendicular to rotation_axis: the bone turns in the servo's plane")
    min_rad: float = Field(ge=-math.pi, le=math.pi)
    max_rad: float = Field(ge=-math.pi, le=math.pi)
    seed_rad: float = Field(0.0, description="angle the solver starts from with no previous solution; the bends "
                            "of the seed pick the knee branch")

    @model_validator(mode="after")
    def _check(self) -> JointOptions:
        axis, bone = np.array(self.rotation_axis), np.array(self.bone_mm)
        if np.linalg.norm(axis) < 1e-9:
            raise ValueError("rotation_axis must not be zero")
        if np.linalg.norm(bone) < 1e-9:
            raise ValueError("bone_mm must not be zero")
        if abs(axis @ bone) > 1e-6 * np.linalg.norm(axis) * np.linalg.norm(bone):
            raise ValueError("bone_mm must be perpendicular to rotation_axis (a servo turns its bone in one plane)")
        if not self.min_rad < self.max_rad:
            raise ValueError(f"min_rad ({self.min_rad}) must be below max_rad ({self.max_rad})")
        if not self.min_rad <= self.seed_rad <= self.max_rad:
            raise ValueError(f"seed_rad ({self.seed_rad}) must lie within [{self.min_rad}, {self.max_rad}]")
        return self


class LegOptions(Model):
    mount_mm: Vector = Field(description="the first joint's position in the body frame (x forward, y left, z up)")
    mount_yaw_rad: float = Field(description="direction the leg points out, from the body's x axis toward y")
    joints: list[JointOptions] | None = Field(None, min_length=1, description="this leg's own chain (default: chain)")


class GaitParams(Model):
    step_height_mm: float = Field(gt=0.0, le=500.0, description="how high a swinging foot lifts")
    step_length_mm: float = Field(gt=0.0, le=1000.0, description="longest stride a foot makes in one stance")
    cycle_s: float = Field(gt=0.05, le=60.0, description="one gait cycle: every leg swings once")
    duty_factor: float = Field(gt=0.0, lt=1.0, description="share of the cycle each foot is on the ground")


class PoseOptions(Model):
    height_mm: float = Field(gt=0.0, description="body (mount plane) above the ground")
    foot_out_mm: float = Field(gt=0.0, description="horizontal distance from each leg's first joint to its foot")


class GaitOptions(Model):
    chain: list[JointOptions] | None = Field(None, min_length=1, description="joints of every leg, root first")
    legs: dict[str, LegOptions] = Field(min_length=1)
    poses: dict[str, PoseOptions] = Field(
        default_factory=lambda: {"stand": PoseOptions(height_mm=90.0, foot_out_mm=130.0),
                                 "sit": PoseOptions(height_mm=50.0, foot_out_mm=130.0),
                                 "rest": PoseOptions(height_mm=25.0, foot_out_mm=130.0)})
    creep: GaitParams = GaitParams(step_height_mm=25.0, step_length_mm=90.0, cycle_s=5.2, duty_factor=0.85)
    trot: GaitParams = GaitParams(step_height_mm=12.0, step_length_mm=60.0, cycle_s=1.4, duty_factor=0.6)
    gait: Literal["creep", "trot"] = Field("creep", description="gait used when a command names none")
    stability_margin_mm: float = Field(15.0, ge=0.0, description="least distance from the centre of mass' "
                                       "projection to the edge of the support polygon, checked every tick")
    com_mm: tuple[float, float] = Field((0.0, 0.0), description="centre of mass in the body frame (x, y)")
    accel_mm_s2: float = Field(150.0, gt=0.0, description="body acceleration limit for velocity commands")
    yaw_accel_rad_s2: float = Field(1.0, gt=0.0, description="body yaw acceleration limit")
    swing_accel_mm_s2: float = Field(1200.0, gt=0.0, description="peak acceleration of a swinging foot a walk "
                                     "may ask for (it keeps the servos within their acceleration limits)")
    body_speed_mm_s: float = Field(60.0, gt=0.0, description="speed of height, shift and reach moves")
    body_accel_mm_s2: float = Field(300.0, gt=0.0, description="acceleration of height, shift and reach moves")
    tilt_speed_rad_s: float = Field(0.5, gt=0.0, description="speed of body roll and pitch changes")
    max_tilt_rad: float = Field(0.35, gt=0.0, le=1.0, description="largest roll or pitch a pose may ask for")
    joint_speed_fraction: float = Field(0.9, gt=0.0, le=1.0, description="share of each servo's speed and "
                                        "acceleration limit the planner itself stays within")
    iterations: int = Field(ITERATIONS, ge=1, le=1000, description="FABRIK iterations per solve (the thesis's 10)")
    tolerance_mm: float = Field(TOLERANCE_MM, gt=0.0, le=10.0, description="FABRIK stops early within this; a foot "
                                "still farther from its target is searched for from a grid of starts")

    @model_validator(mode="after")
    def _check(self) -> GaitOptions:
        counts = set()
        for name, leg in self.legs.items():
            joints = leg.joints or self.chain
            if joints is None:
                raise ValueError(f"legs.{name}: no joints (give chain, or joints for this leg)")
            counts.add(len(joints))
        if len(counts) > 1:
            raise ValueError("every leg needs the same number of joints (the solver runs all legs in one call)")
        if not 0.75 < self.creep.duty_factor < 1.0:
            raise ValueError("creep.duty_factor must be above 0.75: one leg swings at a time and the body shifts "
                             "between swings, on four feet")
        if not 0.5 <= self.trot.duty_factor < 1.0:
            raise ValueError("trot.duty_factor must be at least 0.5 (diagonal pairs take turns)")
        if "stand" not in self.poses:
            raise ValueError("poses.stand is needed: walking starts and ends there")
        unknown = set(self.poses) - {"stand", "sit", "rest"}
        if unknown:
            raise ValueError(f"poses: {', '.join(sorted(unknown))}: the poses are stand, sit and rest")
        return self

    def joints_of(self, leg: str) -> list[JointOptions]:
        joints = self.legs[leg].joints or self.chain
        assert joints is not None  # checked above
        return joints

    def axis_names(self) -> list[str]:
        return [f"{leg}.{joint.name}" for leg in self.legs for joint in self.joints_of(leg)]


def check_axes(options: GaitOptions, axes: AxisSpec) -> list[tuple[str, str]]:
    """Disagreements between the legs and the machine's axes: (field under planner.options, reason)."""
    errors: list[tuple[str, str]] = []
    for leg in options.legs:
        where = f"legs.{leg}.joints" if options.legs[leg].joints else "chain"
        for i, joint in enumerate(options.joints_of(leg)):
            name = f"{leg}.{joint.name}"
            field = f"{where}.{i}"
            if name not in axes.names:
                errors.append((field, f"no axis named {name!r}"))
                continue
            k = axes.index(name)
            if axes.units[k] != "rad":
                errors.append((field, f"axis {name!r} is not rotary"))
                continue
            for bound, mine, theirs in (("min_rad", joint.min_rad, axes.min_pos[k]),
                                        ("max_rad", joint.max_rad, axes.max_pos[k])):
                if abs(mine - theirs) > AGREE_RAD:
                    errors.append((f"{field}.{bound}", f"{name}: the joint's {bound} {mine:g} disagrees with "
                                   f"axes.{name}.{bound} {theirs:g}"))
    return errors


def build_chains(options: GaitOptions) -> Chains:
    """The legs as solver chains, in the order of ``options.legs``."""
    roots, frames, axes, bones, lower, upper = [], [], [], [], [], []
    for leg, spec in options.legs.items():
        joints = options.joints_of(leg)
        c, s = math.cos(spec.mount_yaw_rad), math.sin(spec.mount_yaw_rad)
        roots.append(spec.mount_mm)
        frames.append([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        axes.append([np.array(j.rotation_axis) / np.linalg.norm(j.rotation_axis) for j in joints])
        bones.append([j.bone_mm for j in joints])
        lower.append([j.min_rad for j in joints])
        upper.append([j.max_rad for j in joints])
    return Chains(root=np.array(roots, dtype=float), frame=np.array(frames, dtype=float),
                  axis=np.array(axes, dtype=float), bone=np.array(bones, dtype=float),
                  lower=np.array(lower, dtype=float), upper=np.array(upper, dtype=float))


def seed_angles(options: GaitOptions) -> np.ndarray:
    return np.array([[j.seed_rad for j in options.joints_of(leg)] for leg in options.legs], dtype=float)
