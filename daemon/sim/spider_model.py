"""The spider as a MuJoCo model, built from settings: the gait planner's legs (mounts, joint axes, bones, ranges)
and the physics settings (masses, capsule radii, damping, servo gain and strength). Pure: settings -> MJCF text
-> ``mujoco.MjModel``; the indices the servos and the metrics need come with it.

The thesis's "simple method" (section 5.4): the body is a box, each bone a capsule from its joint to the next, the
foot the tibia capsule's rounded end. Each joint is a hinge about the planner's rotation axis, limited to the
joint's range, with damping and armature, driven by a position actuator (the servo: torque = gain x error, within
the torque limit). Only the floor collides with the robot; the robot's parts never collide with each other.

Frames follow the planner's chains: a leg's first body sits at the mount, turned by the mount's yaw; each later
body sits at the end of its parent's bone, unturned at angle 0, so a hinge axis given in the parent's frame is
the same vector in the child's. Lengths are mm in settings and m in MuJoCo (converted here only).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass

import mujoco
import numpy as np

from tether.daemon.sim.physics_options import PhysicsOptions
from tether.planners.gait.config import GaitOptions

M_PER_MM = 1e-3
FLOOR = "floor"
TORSO = "torso"


def _vec(values: tuple[float, ...] | list[float] | np.ndarray, scale: float = 1.0) -> str:
    return " ".join(f"{v * scale:.12g}" for v in values)


def mjcf(gait: GaitOptions, physics: PhysicsOptions) -> str:
    """The model's MJCF text. Joints and actuators are named after the axes (``leg1.coxa``), feet ``leg1.foot``."""
    root = ET.Element("mujoco", model="spider")
    ET.SubElement(root, "compiler", angle="radian", autolimits="true")
    ET.SubElement(root, "option", timestep=f"{physics.timestep_s:.12g}", integrator="implicitfast")
    world = ET.SubElement(root, "worldbody")
    ET.SubElement(world, "geom", name=FLOOR, type="plane", size="0 0 1", contype="1", conaffinity="1",
                  friction=f"{physics.foot_friction:.12g} 0.005 0.0001")
    torso = ET.SubElement(world, "body", name=TORSO)
    ET.SubElement(torso, "freejoint", name="root")
    half = [s / 2 for s in physics.body_size_mm]
    ET.SubElement(torso, "geom", name=TORSO, type="box", size=_vec(half, M_PER_MM),
                  mass=f"{physics.body_mass_kg:.12g}", contype="1", conaffinity="0")
    actuators = ET.SubElement(root, "actuator")
    limit = physics.torque_limit_N_m
    for leg, spec in gait.legs.items():
        parent = torso
        half_yaw = spec.mount_yaw_rad / 2
        pos, quat = _vec(spec.mount_mm, M_PER_MM), _vec((math.cos(half_yaw), 0.0, 0.0, math.sin(half_yaw)))
        for joint in gait.joints_of(leg):
            name = f"{leg}.{joint.name}"
            bone = physics.bones[joint.name]  # physics_setup checks that every joint has one
            body = ET.SubElement(parent, "body", name=name, pos=pos, quat=quat)
            axis = np.array(joint.rotation_axis) / np.linalg.norm(joint.rotation_axis)
            ET.SubElement(body, "joint", name=name, type="hinge", axis=_vec(axis),
                          range=f"{joint.min_rad:.12g} {joint.max_rad:.12g}",
                          damping=f"{physics.damping_N_m_s:.12g}", armature=f"{physics.armature_kg_m2:.12g}")
            ET.SubElement(body, "geom", name=name, type="capsule", fromto="0 0 0 " + _vec(joint.bone_mm, M_PER_MM),
                          size=f"{bone.radius_mm * M_PER_MM:.12g}", mass=f"{bone.mass_kg:.12g}",
                          contype="1", conaffinity="0", friction=f"{physics.foot_friction:.12g} 0.005 0.0001")
            ET.SubElement(actuators, "position", name=name, joint=name, kp=f"{physics.servo_gain_N_m_rad:.12g}",
                          ctrlrange=f"{joint.min_rad:.12g} {joint.max_rad:.12g}",
                          forcerange=f"{-limit:.12g} {limit:.12g}")
            parent, pos, quat = body, _vec(joint.bone_mm, M_PER_MM), "1 0 0 0"
        ET.SubElement(parent, "site", name=f"{leg}.foot", pos=pos)
    return ET.tostring(root, encoding="unicode")


@dataclass(frozen=True)
class SpiderModel:
    """A compiled model and where its parts are, axes in the order of ``GaitOptions.axis_names()``."""

    model: mujoco.MjModel
    axes: tuple[str, ...]
    legs: tuple[str, ...]
    qpos: np.ndarray  # per axis: its joint's address in qpos
    dof: np.ndarray  # per axis: its joint's address in qvel
    actuator: np.ndarray  # per axis: its actuator
    foot_site: np.ndarray  # per leg
    foot_geom: np.ndarray  # per leg: the last bone's capsule (its end is the foot)
    torso_body: int
    torso_geom: int
    floor_geom: int
    foot_radius_m: np.ndarray  # per leg

    @property
    def total_mass_kg(self) -> float:
        return float(self.model.body_mass.sum())


def build(gait: GaitOptions, physics: PhysicsOptions) -> SpiderModel:
    model = mujoco.MjModel.from_xml_string(mjcf(gait, physics))
    axes = tuple(gait.axis_names())
    legs = tuple(gait.legs)

    def ids(kind: mujoco.mjtObj, names: list[str]) -> np.ndarray:
        return np.array([mujoco.mj_name2id(model, kind, n) for n in names], dtype=int)

    joints = ids(mujoco.mjtObj.mjOBJ_JOINT, list(axes))
    last = [f"{leg}.{gait.joints_of(leg)[-1].name}" for leg in legs]
    foot_geom = ids(mujoco.mjtObj.mjOBJ_GEOM, last)
    return SpiderModel(
        model=model, axes=axes, legs=legs, qpos=model.jnt_qposadr[joints].copy(),
        dof=model.jnt_dofadr[joints].copy(), actuator=ids(mujoco.mjtObj.mjOBJ_ACTUATOR, list(axes)),
        foot_site=ids(mujoco.mjtObj.mjOBJ_SITE, [f"{leg}.foot" for leg in legs]), foot_geom=foot_geom,
        torso_body=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, TORSO),
        torso_geom=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, TORSO),
        floor_geom=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, FLOOR),
        foot_radius_m=model.geom_size[foot_geom, 0].copy())
