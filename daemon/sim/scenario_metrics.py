"""What a physics scenario achieved, from the recorded state alone (pure numpy, no MuJoCo): distance and heading,
body height and tilt over time, foot slip, servo torque against the limit, and whether the robot fell.

Conventions: world frame x forward at the start, z up; mm, rad, s, N m. Heading is the body's yaw; tilt the angle
between the body's z axis and the vertical. A foot slips when it moves horizontally while touching the floor: its
slip is the horizontal distance between where each stance began and where it ended (the compliant servos also
make a planted foot tremble by a millimetre or so; a path length would add that up, a net distance does not).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from tether.daemon.sim.spider_world import Frame
from tether.planners.base import FloatArray

#: The robot has fallen once its body tilts beyond this (rad), or once the body box touches the floor.
FALL_TILT_RAD = 0.6
#: Travel shorter than this (mm) has no course (a turn in place).
MOVED_MM = 20.0


@dataclass(frozen=True)
class Recording:
    """Frames stacked: N samples, L legs, A axes."""

    t_s: FloatArray  # (N,)
    body_mm: FloatArray  # (N, 3)
    body_rot: FloatArray  # (N, 3, 3)
    feet_mm: FloatArray  # (N, L, 3)
    foot_contact: np.ndarray  # (N, L)
    body_contact: np.ndarray  # (N,)
    joint_rad_s: FloatArray  # (N, A)
    torque_N_m: FloatArray  # (N, A)

    @classmethod
    def of(cls, frames: Sequence[Frame]) -> Recording:
        if not frames:
            raise ValueError("no frames recorded")
        return cls(t_s=np.array([f.t_s for f in frames]), body_mm=np.array([f.body_mm for f in frames]),
                   body_rot=np.array([f.body_rot for f in frames]), feet_mm=np.array([f.feet_mm for f in frames]),
                   foot_contact=np.array([f.foot_contact for f in frames]),
                   body_contact=np.array([f.body_contact for f in frames]),
                   joint_rad_s=np.array([f.joint_rad_s for f in frames]),
                   torque_N_m=np.array([f.torque_N_m for f in frames]))

    def since(self, t_s: float) -> Recording:
        """The samples from ``t_s`` on."""
        k = int(np.searchsorted(self.t_s, t_s))
        return Recording(self.t_s[k:], self.body_mm[k:], self.body_rot[k:], self.feet_mm[k:],
                         self.foot_contact[k:], self.body_contact[k:], self.joint_rad_s[k:], self.torque_N_m[k:])

    def heading_rad(self) -> FloatArray:
        """Body yaw over time, unwrapped."""
        return np.unwrap(np.arctan2(self.body_rot[:, 1, 0], self.body_rot[:, 0, 0]))

    def tilt_rad(self) -> FloatArray:
        return np.asarray(np.arccos(np.clip(self.body_rot[:, 2, 2], -1.0, 1.0)))

    def height_mm(self) -> FloatArray:
        return np.asarray(self.body_mm[:, 2])


@dataclass(frozen=True)
class Metrics:
    duration_s: float
    forward_mm: float  # travel along the starting heading
    lateral_mm: float  # travel to the left of it
    course_error_rad: float | None  # direction of travel against the starting heading (None: it hardly moved)
    heading_change_rad: float  # yaw turned, anticlockwise positive
    height_min_mm: float
    height_mean_mm: float
    height_max_mm: float
    tilt_max_rad: float
    slip_mm: FloatArray  # (L,) each foot's net horizontal motion over its stances, summed
    slip_max_mm: float  # the largest slip of any one stance
    peak_torque_N_m: FloatArray  # (A,) largest |torque|
    rms_torque_N_m: FloatArray  # (A,)
    saturated_share: FloatArray  # (A,) share of the time at the torque limit
    peak_power_W: FloatArray  # (A,) largest |torque x joint speed|
    fell: bool
    fell_at_s: float | None
    limit_N_m: float

    @property
    def distance_mm(self) -> float:
        return math.hypot(self.forward_mm, self.lateral_mm)


def evaluate(rec: Recording, limit_N_m: float, *, start_s: float = 0.0) -> Metrics:
    """The scenario's metrics over the samples from ``start_s`` on (a walk's, once the robot stands: standing up
    is the stand scenario's business)."""
    rec = rec.since(start_s)
    heading = rec.heading_rad()
    travel = rec.body_mm[-1, :2] - rec.body_mm[0, :2]
    h0 = float(heading[0])
    forward = float(travel[0] * math.cos(h0) + travel[1] * math.sin(h0))
    lateral = float(-travel[0] * math.sin(h0) + travel[1] * math.cos(h0))
    tilt = rec.tilt_rad()
    fallen = (tilt > FALL_TILT_RAD) | rec.body_contact
    first = int(np.argmax(fallen)) if fallen.any() else None
    stances = [stance_slips(rec.feet_mm[:, i, :2], rec.foot_contact[:, i]) for i in range(rec.feet_mm.shape[1])]
    torque = np.abs(rec.torque_N_m)
    return Metrics(
        duration_s=float(rec.t_s[-1] - rec.t_s[0]), forward_mm=forward, lateral_mm=lateral,
        course_error_rad=math.atan2(lateral, forward) if math.hypot(forward, lateral) > MOVED_MM else None,
        heading_change_rad=float(heading[-1] - h0),
        height_min_mm=float(rec.height_mm().min()), height_mean_mm=float(rec.height_mm().mean()),
        height_max_mm=float(rec.height_mm().max()), tilt_max_rad=float(tilt.max()),
        slip_mm=np.array([sum(x) for x in stances]), slip_max_mm=max(max(x, default=0.0) for x in stances),
        peak_torque_N_m=torque.max(axis=0), rms_torque_N_m=np.sqrt((rec.torque_N_m ** 2).mean(axis=0)),
        saturated_share=(torque >= limit_N_m * (1.0 - 1e-6)).mean(axis=0),
        peak_power_W=np.abs(rec.torque_N_m * rec.joint_rad_s).max(axis=0),
        fell=first is not None, fell_at_s=None if first is None else float(rec.t_s[first]), limit_N_m=limit_N_m)


def stance_slips(foot_mm: FloatArray, contact: np.ndarray) -> list[float]:
    """Per stance (a run of samples touching the floor), the foot's horizontal distance from its start to its end."""
    edges = np.diff(np.concatenate([[0], contact.astype(int), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1
    return [float(np.linalg.norm(foot_mm[e] - foot_mm[s])) for s, e in zip(starts, ends, strict=True)]
