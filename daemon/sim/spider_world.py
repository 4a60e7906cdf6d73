"""The spider's model in motion: MuJoCo state, servo commands in rad, and what a scenario records of each moment.

One ``SpiderWorld`` is stepped by one thread at a time (the offline runner, or ``RealTimePhysics``'s thread).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from tether.daemon.sim.spider_model import M_PER_MM, SpiderModel
from tether.planners.base import FloatArray

#: The robot is placed this far (mm) above the floor at the start, to settle without a jolt.
DROP_MM = 1.0


@dataclass(frozen=True)
class Frame:
    """One moment of the physics state, in the world frame, mm and rad."""

    t_s: float
    body_mm: FloatArray  # (3,) body origin
    body_rot: FloatArray  # (3, 3) body axes as columns
    feet_mm: FloatArray  # (L, 3) foot points (the centres of the foot capsules' ends)
    foot_contact: np.ndarray  # (L,) bool: the foot touches the floor
    body_contact: bool  # the body box touches the floor
    joint_rad: FloatArray  # (A,)
    joint_rad_s: FloatArray  # (A,)
    torque_N_m: FloatArray  # (A,) what each servo exerts (its actuator force, within the limit)


class SpiderWorld:
    def __init__(self, spider: SpiderModel) -> None:
        self.spider = spider
        self.model = spider.model
        self.data = mujoco.MjData(self.model)

    @property
    def time_s(self) -> float:
        return float(self.data.time)

    def place(self, angles_rad: FloatArray) -> None:
        """Start over at rest with the joints at ``angles_rad``, the body level and the lowest foot on the floor,
        every servo holding its angle."""
        s, d = self.spider, self.data
        mujoco.mj_resetData(self.model, d)
        d.qpos[s.qpos] = angles_rad
        d.qpos[3:7] = (1.0, 0.0, 0.0, 0.0)
        d.ctrl[s.actuator] = angles_rad
        mujoco.mj_kinematics(self.model, d)
        lowest = d.site_xpos[s.foot_site, 2] - s.foot_radius_m
        d.qpos[2] -= float(lowest.min()) - DROP_MM * M_PER_MM
        mujoco.mj_forward(self.model, d)

    def command(self, angles_rad: FloatArray) -> None:
        self.data.ctrl[self.spider.actuator] = angles_rad

    def step(self) -> None:
        mujoco.mj_step(self.model, self.data)

    def advance(self, seconds: float) -> None:
        """Whole physics steps covering ``seconds`` (at least one)."""
        for _ in range(max(1, round(seconds / self.model.opt.timestep))):
            mujoco.mj_step(self.model, self.data)

    def joint_rad(self) -> FloatArray:
        return np.asarray(self.data.qpos[self.spider.qpos], dtype=float).copy()

    def joint_rad_s(self) -> FloatArray:
        return np.asarray(self.data.qvel[self.spider.dof], dtype=float).copy()

    def frame(self) -> Frame:
        s, d = self.spider, self.data
        touching: set[int] = set()
        for k in range(d.ncon):
            contact = d.contact[k]
            pair = {int(contact.geom1), int(contact.geom2)}
            if s.floor_geom in pair:
                touching |= pair
        return Frame(
            t_s=float(d.time), body_mm=d.xpos[s.torso_body] / M_PER_MM,
            body_rot=d.xmat[s.torso_body].reshape(3, 3).copy(), feet_mm=d.site_xpos[s.foot_site] / M_PER_MM,
            foot_contact=np.array([int(g) in touching for g in s.foot_geom]),
            body_contact=s.torso_geom in touching, joint_rad=self.joint_rad(), joint_rad_s=self.joint_rad_s(),
            torque_N_m=np.asarray(d.actuator_force[s.actuator], dtype=float).copy())
