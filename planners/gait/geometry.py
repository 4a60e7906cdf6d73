"""The robot's fixed geometry: its legs' names, chains and solver, its gaits' schedules, the stand points of each
pose, and the change of frame between the ground and the body.

Nothing here changes while the robot moves: the moving state is in ``state``.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from tether.planners.base import AxisSpec, FloatArray
from tether.planners.gait.config import GaitOptions, build_chains, seed_angles
from tether.planners.gait.gait import Schedule, schedule
from tether.planners.gait.ik import Solver


def tilt_matrix(roll: float, pitch: float) -> FloatArray:
    """Body orientation in the ground frame: roll about x, then pitch about y."""
    cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
    return np.array([[cp, sr * sp, cr * sp], [0.0, cr, -sr], [-sp, sr * cp, cr * cp]])


def to_body_frame(ground_points: FloatArray, origin: FloatArray, rot: FloatArray) -> FloatArray:
    """Ground-frame points in a body frame whose origin and orientation in the ground frame are given."""
    return np.asarray((ground_points - origin) @ rot)


class Geometry:
    """The legs as the settings describe them, and the solver that turns their feet into joint angles."""

    def __init__(self, options: GaitOptions, axes: AxisSpec) -> None:
        self.options = options
        self.legs = list(options.legs)
        self.chains = build_chains(options)
        self.seed = seed_angles(options)
        self.ik = Solver(self.chains, iterations=options.iterations, tolerance_mm=options.tolerance_mm)
        #: Per leg, the axes of its joints in the machine's setpoints.
        self.columns = np.array([[axes.index(f"{leg}.{j.name}") for j in options.joints_of(leg)]
                                 for leg in self.legs])
        mounts = self.chains.root
        self.ccw = np.argsort(np.arctan2(mounts[:, 1], mounts[:, 0]))  # support polygons run anticlockwise
        self.schedules: dict[str, Schedule] = {"creep": schedule("creep", options.creep, mounts),
                                               "trot": schedule("trot", options.trot, mounts)}

    def neutral(self, pose: str) -> FloatArray:
        """Stand points (L, 3) of the feet in the ground frame for a pose's footprint."""
        out = self.options.poses.get(pose, self.options.poses["stand"]).foot_out_mm
        yaw = np.array([self.options.legs[leg].mount_yaw_rad for leg in self.legs])
        root = self.chains.root
        return np.column_stack([root[:, 0] + out * np.cos(yaw), root[:, 1] + out * np.sin(yaw), np.zeros(len(yaw))])

    def others(self, leg: int) -> npt.NDArray[np.intp]:
        """The legs other than ``leg``, anticlockwise: the support polygon while it is in the air."""
        return np.array([i for i in self.ccw if i != leg])

    def why(self, angles: FloatArray, leg: int) -> str:
        """Why a leg misses its target: the joint stopped at its limit, or the target beyond the leg's length."""
        joints = self.options.joints_of(self.legs[leg])
        for j, joint in enumerate(joints):
            for bound, name in ((joint.min_rad, "min"), (joint.max_rad, "max")):
                if abs(angles[j] - bound) < 1e-9:
                    return f"{self.legs[leg]}.{joint.name} at its {name} {bound:g} rad"
        return "beyond the leg's reach"
