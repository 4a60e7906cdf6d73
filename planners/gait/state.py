"""The gait planner's moving state, as plain objects: where the feet and the body are, how the robot walks, what a
reaching foot does. The components (``walking``, ``reaching``, ``stability``, ``modes``) read and change it; none
keeps state of its own.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from tether.planners.base import FloatArray, Motion
from tether.planners.gait import commands as c
from tether.planners.gait.geometry import tilt_matrix, to_body_frame
from tether.planners.gait.ik import Solution
from tether.planners.gait.motion import PositionFollower, RateFollower


@dataclass(frozen=True)
class BodyPose:
    name: str
    height_mm: float
    roll_rad: float
    pitch_rad: float


@dataclass
class Reach:
    """One foot on its way to a point (``move``), there (``hold``), or back to its stand point (``return``), after
    the body has moved over the other three (``shift``)."""

    leg: int
    stage: Literal["shift", "move", "hold", "return"]
    goal: FloatArray  # ground frame
    shift: FloatArray  # body shift that keeps the other three feet stable
    start: FloatArray | None = None
    t_s: float = 0.0
    duration_s: float = 0.0


@dataclass
class Stride:
    """The walk: the body velocity and its command, the gait clock and the swinging feet."""

    velocity: RateFollower  # the body velocity (vx, vy in mm/s, yaw in rad/s), ramping toward ``ramp_to``
    gait: c.GaitKind
    swinging: np.ndarray  # (L,) bool
    ghost: FloatArray  # (L, 2) where a swinging foot would be had it stayed on the ground
    land: FloatArray  # (L, 2) a swinging foot's touch-down point, fixed at lift-off
    lift_z: FloatArray  # (L,) a swinging foot's height at lift-off
    command: FloatArray = field(default_factory=lambda: np.zeros(3))  # the live or script command
    applied: FloatArray = field(default_factory=lambda: np.zeros(3))  # the command taken up, before a halt
    ramp_to: FloatArray = field(default_factory=lambda: np.zeros(3))  # the velocity the ramp was planned for
    next_gait: c.GaitKind | None = None  # a new gait, taken up once the robot stands settled
    phase: float = 0.0
    shift_for: int = -1  # creep: the leg the body is shifting for, -1 for none


@dataclass
class GaitState:
    """Everything about the robot that changes from tick to tick."""

    output: FloatArray  # every axis' setpoint
    angles: FloatArray  # (L, J) the legs' joint angles
    feet: FloatArray  # (L, 3) ground frame
    pose: BodyPose
    body: PositionFollower  # height (mm), roll and pitch (rad) toward the pose's
    sway: PositionFollower  # the body's shift (x, y in mm) over the feet
    walk: Stride
    #: Where the ground frame is in the world (x, y in mm, heading in rad), integrated from the body velocity, so a
    #: viewer can draw the robot crossing the floor. It carries over from job to job, as the robot does.
    odometry: FloatArray
    reach: Reach | None = None
    motion: Motion | None = None
    margin_mm: float | None = None
    cramped: list[str] = field(default_factory=list)  # legs on the ground with a joint near its limit
    last_solution: Solution | None = None

    def frame(self) -> tuple[FloatArray, FloatArray]:
        """The body frame's origin and orientation in the ground frame, as they are this tick."""
        h, roll, pitch = self.body.value
        return np.array([self.sway.value[0], self.sway.value[1], h]), tilt_matrix(roll, pitch)

    def to_ground(self, body_points: FloatArray) -> FloatArray:
        origin, rot = self.frame()
        return np.asarray(body_points @ rot.T + origin)

    def to_body(self, ground_points: FloatArray) -> FloatArray:
        return to_body_frame(ground_points, *self.frame())
