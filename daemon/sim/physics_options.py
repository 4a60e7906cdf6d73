"""Settings of the physics-backed servo simulator (``[transports.NAME.options.physics]`` of a ``servo_serial``
transport, read only when the simulator runs): the spider's masses and collision shapes, the joints' damping and
the servos' strength. Geometry (bone lengths, mounts, joint ranges) comes from the gait planner's own settings.

Defaults are a hobby-servo spider of the thesis's size with MG996R-class servos:

- torque: TowerPro's MG996R sheet gives 9.4 kgf cm stall at 4.8 V and 11 kgf cm at 6 V (0.92 and 1.08 N m);
  ``torque_limit_N_m = 1.0`` sits between them;
- speed: the same sheet gives 0.17 s / 60 degrees at 4.8 V (6.2 rad/s). A DC servo's torque falls linearly with
  speed to zero at its no-load speed, so the joint damping is stall torque / no-load speed, 1.0 / 6.0 N m s/rad;
- masses: an MG996R weighs 55 g. The body carries the four coxa servos, the controller and a 2S battery
  (about 0.6 kg in all); the coxa link carries the femur servo, the femur link the tibia servo;
- armature: reflected rotor inertia of a small DC motor (about 5e-8 kg m^2) through a gear train of about 1:200;
- foot friction: rubber feet on a wooden floor, about 1.0.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

Vector = tuple[float, float, float]


class Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class BoneOptions(Model):
    radius_mm: float = Field(gt=0.0, le=100.0, description="radius of the bone's capsule (its collision shape)")
    mass_kg: float = Field(gt=0.0, le=50.0, description="mass of the link, with the servo it carries")


class PhysicsOptions(Model):
    timestep_s: float = Field(0.002, gt=0.0, le=0.01, description="physics step")
    body_size_mm: Vector = Field((140.0, 140.0, 40.0), description="the body's box (x, y, z), centred on the "
                                 "body frame's origin (the plane the legs are mounted in)")
    body_mass_kg: float = Field(0.6, gt=0.0, le=500.0, description="the body with everything it carries")
    bones: dict[str, BoneOptions] = Field(
        default_factory=lambda: {"coxa": BoneOptions(radius_mm=12.0, mass_kg=0.065),
                                 "femur": BoneOptions(radius_mm=10.0, mass_kg=0.075),
                                 "tibia": BoneOptions(radius_mm=7.0, mass_kg=0.03)},
        description="per joint name of the chain: the bone from that joint to the next (or the foot)")
    damping_N_m_s: float = Field(1.0 / 6.0, ge=0.0, le=100.0, description="joint damping, N m per rad/s (the "
                                 "servo's torque-speed slope: stall torque / no-load speed)")
    armature_kg_m2: float = Field(0.002, ge=0.0, le=10.0, description="reflected rotor inertia of each joint")
    foot_friction: float = Field(1.0, gt=0.0, le=5.0, description="sliding friction between a foot and the floor")
    servo_gain_N_m_rad: float = Field(10.0, gt=0.0, le=10_000.0, description="servo position gain: torque per "
                                      "rad of error, up to the limit")
    torque_limit_N_m: float = Field(1.0, gt=0.0, le=1000.0, description="the servo's stall torque")

