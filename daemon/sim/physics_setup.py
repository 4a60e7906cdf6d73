"""From a settings file to the physics simulation's parts: the gait planner's legs, the physics settings of the
servo transport that asks for them, and that transport's servo map (the same rad <-> device-unit map its real
protocol uses)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from pydantic import ValidationError

from tether.daemon.settings import Settings, SettingsError
from tether.daemon.sim.physics_options import PhysicsOptions
from tether.daemon.sim.physics_servos import RealTimePhysics, model_order
from tether.daemon.sim.spider_model import SpiderModel, build
from tether.daemon.sim.spider_world import SpiderWorld
from tether.daemon.transports.base import AxisBinding, bound_axes
from tether.daemon.transports.servo.mapping import ServoMap
from tether.daemon.transports.servo.options import ServoSerialOptions
from tether.daemon.transports.servo_serial import servo_map
from tether.planners.gait.config import GaitOptions


@dataclass(frozen=True)
class PhysicsSetup:
    gait: GaitOptions
    physics: PhysicsOptions
    transport: str
    servo_map: ServoMap  # in the transport's axis order
    spider: SpiderModel

    def model_order(self) -> list[int]:
        return model_order(self.spider.axes, self.servo_map)


def physics_gait(settings: Settings, transport: str, physics: PhysicsOptions, where: str) -> GaitOptions:
    """The gait planner's options, checked against what the physics model needs; SettingsError naming the field."""
    if settings.planner.kind != "gait":
        raise SettingsError(where, [("planner.kind", f"the physics simulator models a gait planner's robot, not "
                                     f"{settings.planner.kind!r}")])
    try:
        gait = GaitOptions.model_validate(settings.planner.options)
    except ValidationError as exc:
        raise SettingsError(where, [("planner.options", str(exc))]) from None
    joints = {joint.name for leg in gait.legs for joint in gait.joints_of(leg)}
    missing = sorted(joints - set(physics.bones))
    if missing:
        raise SettingsError(where, [(f"transports.{transport}.options.physics.bones.{name}",
                                     f"joint {name!r} needs its bone's radius_mm and mass_kg") for name in missing])
    return gait


def physics_setup(settings: Settings, transport: str | None = None, where: str = "settings") -> PhysicsSetup:
    """``transport``'s physics (default: the first ``servo_serial`` transport with a ``physics`` table), and its
    model."""
    for name, section in settings.transports.items():
        if section.kind != "servo_serial" or "physics" not in section.options or transport not in (None, name):
            continue
        options = ServoSerialOptions.model_validate(section.options).root
        assert options.physics is not None
        gait = physics_gait(settings, name, options.physics, where)
        axes = [b for _, b in bound_axes(settings.axes, name)]
        unbound = [a for a in gait.axis_names() if a not in {b.name for b in axes}]
        if unbound:
            raise SettingsError(where, [(f"transports.{name}.options.physics", f"the model's joints must all be "
                                         f"axes of this transport; {', '.join(unbound)} are not")])
        return PhysicsSetup(gait, options.physics, name, servo_map(options, axes), build(gait, options.physics))
    raise SettingsError(where, [("transports", "no servo_serial transport has a physics table")])


def real_time_physics(settings: Settings, transport: str, axes: Sequence[AxisBinding], where: str,
                      record: bool = False) -> RealTimePhysics:
    """``transport``'s physics model, the robot at rest at its axes' home angles, ready to step in real time."""
    setup = physics_setup(settings, transport, where)
    world = SpiderWorld(setup.spider)
    home = np.array([a.settings.limits().home for a in axes])
    world.place(home[setup.model_order()])
    return RealTimePhysics(world, record=record)
