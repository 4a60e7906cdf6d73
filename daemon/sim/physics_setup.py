"""From a settings file to the physics simulation's parts: the gait planner's legs, the physics settings of the
servo transport that asks for them, and that transport's servo map (the same rad <-> device-unit map its real
protocol uses)."""

from __future__ import annotations

from dataclasses import dataclass

from pydantic import ValidationError

from tether.daemon.settings import Settings, SettingsError
from tether.daemon.sim.physics_options import PhysicsOptions
from tether.daemon.sim.spider_model import SpiderModel, build
from tether.daemon.transports.base import bound_axes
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
        """For each of the model's axes, its index in the servo map."""
        names = [c.axis for c in self.servo_map.channels]
        return [names.index(a) for a in self.spider.axes]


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


def physics_setup(settings: Settings, where: str = "settings") -> PhysicsSetup:
    """The first ``servo_serial`` transport with a ``physics`` table, and its model."""
    for name, section in settings.transports.items():
        if section.kind != "servo_serial" or "physics" not in section.options:
            continue
        options = ServoSerialOptions.model_validate(section.options).root
        assert options.physics is not None
        gait = physics_gait(settings, name, options.physics, where)
        axes = [b for _, b in bound_axes(settings.axes, name)]
        return PhysicsSetup(gait, options.physics, name, servo_map(options, axes), build(gait, options.physics))
    raise SettingsError(where, [("transports", "no servo_serial transport has a physics table")])
