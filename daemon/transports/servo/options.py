"""Settings of the ``servo_serial`` transport, one model per protocol (``protocol`` picks it). Channels are
keyed by axis name; an axis not listed takes the defaults (a standard servo centred at its neutral)."""

from __future__ import annotations

import math
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, RootModel, model_validator

from tether.daemon.sim.physics_options import PhysicsOptions
from tether.daemon.transports.servo.mapping import Channel


class Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class PulseChannel(Model):
    """A hobby servo on a pulse channel: 1500 us at 0 rad, 2000 us over pi rad by default."""

    neutral_us: float = Field(1500.0, description="pulse at 0 rad")
    us_per_rad: float = Field(2000.0 / math.pi, gt=0.0, description="pulse change per rad of the joint")
    direction: Literal[1, -1] = Field(1, description="-1 when a larger pulse turns the joint the negative way")
    min_us: float = Field(500.0, ge=0.0, description="shortest pulse the servo accepts")
    max_us: float = Field(2500.0, description="longest pulse the servo accepts")

    @model_validator(mode="after")
    def _range(self) -> PulseChannel:
        if not self.min_us <= self.neutral_us <= self.max_us:
            raise ValueError(f"neutral_us ({self.neutral_us}) must lie within [{self.min_us}, {self.max_us}]")
        return self

    def channel(self, axis: str, address: int) -> Channel:
        return Channel(axis, address, self.neutral_us, self.us_per_rad, self.direction, self.min_us, self.max_us)


class TickChannel(Model):
    """A Dynamixel X-series servo: 4096 position ticks a turn, 2048 at 0 rad."""

    neutral_tick: float = Field(2048.0, description="Goal Position at 0 rad")
    ticks_per_rad: float = Field(4096.0 / (2.0 * math.pi), gt=0.0, description="position ticks per rad")
    direction: Literal[1, -1] = 1
    min_tick: float = Field(0.0, description="lowest Goal Position the servo accepts (position mode)")
    max_tick: float = Field(4095.0, description="highest Goal Position the servo accepts (position mode)")

    @model_validator(mode="after")
    def _range(self) -> TickChannel:
        if not self.min_tick <= self.neutral_tick <= self.max_tick:
            raise ValueError(f"neutral_tick ({self.neutral_tick}) must lie within [{self.min_tick}, "
                             f"{self.max_tick}]")
        return self

    def channel(self, axis: str, address: int) -> Channel:
        return Channel(axis, address, self.neutral_tick, self.ticks_per_rad, self.direction, self.min_tick,
                       self.max_tick)


class _Serial(Model):
    port: str = Field(description="serial device, e.g. /dev/ttyUSB0 or a /dev/serial/by-id link")
    timeout_s: float = Field(0.1, gt=0.0, le=5.0, description="longest wait for a reply before it is a fault")
    open_timeout_s: float = Field(2.0, gt=0.0, le=60.0, description="how long open waits for the first reply")
    poll_hz: float = Field(20.0, gt=0.0, le=1000.0, description="how often the controller is queried")
    release_on_close: bool = Field(True, description="cut the servos (no pulses / torque off) when the daemon "
                                   "closes the link; false leaves them holding")
    physics: PhysicsOptions | None = Field(None, description="simulated (tetherd --sim) servos move a physics model "
                                           "of the gait planner's robot instead of following their setpoints; "
                                           "ignored by real devices")


class _Hobby(_Serial):
    channels: dict[str, PulseChannel] = Field(default_factory=dict, description="per axis name")
    servo_speed_rad_s: float = Field(5.2, gt=0.0, description="the servos' rated speed (about 0.2 s per 60 "
                                     "degrees): the expected-motion model that feedback reports")
    servo_time_constant_s: float = Field(0.02, ge=0.0, description="lag of the expected-motion model")
    readback_tolerance_us: float = Field(20.0, ge=0.0, description="how far a pulse read back may lie outside "
                                         "the pulses recently commanded")

    def channel_for(self, axis: str) -> PulseChannel:
        return self.channels.get(axis, PulseChannel())


class Ssc32Options(_Hobby):
    protocol: Literal["ssc32"]
    baud: int = Field(115200, description="9600, 38400 or 115200 (set on the board)")


class MaestroOptions(_Hobby):
    protocol: Literal["maestro"]
    baud: int = Field(115200, gt=0, description="the Maestro detects the rate from the 0xAA sent at open")
    crc: bool = Field(False, description="append the CRC-7 byte (enable CRC in the Maestro's serial settings)")
    readback_tolerance_us: float = Field(2.0, ge=0.0, description="the Maestro reports the pulse it sends; with "
                                         "no speed limit set on the board that is the target itself")


class DynamixelOptions(_Serial):
    protocol: Literal["dynamixel"]
    baud: int = Field(1_000_000, gt=0, description="the servos' Baud Rate (factory default 57600)")
    channels: dict[str, TickChannel] = Field(default_factory=dict, description="per axis name")
    poll_hz: float = Field(100.0, gt=0.0, le=1000.0, description="Sync Read of present position and velocity")
    return_delay_us: float = Field(500.0, ge=0.0, le=508.0, description="the servos' Return Delay Time (factory "
                                   "500 us): each status packet waits this long")
    velocity_unit_rad_s: float = Field(0.229 * 2.0 * math.pi / 60.0, gt=0.0,
                                       description="Present Velocity unit (0.229 rpm on X-series)")
    following_error_rad: float = Field(0.3, gt=0.0, description="measured position this far from the setpoint "
                                       "on consecutive reads is a fault")
    following_error_reads: int = Field(3, ge=1, description="consecutive reads over following_error_rad")

    def channel_for(self, axis: str) -> TickChannel:
        return self.channels.get(axis, TickChannel())


ProtocolOptions = Annotated[Ssc32Options | MaestroOptions | DynamixelOptions, Field(discriminator="protocol")]


class ServoSerialOptions(RootModel[ProtocolOptions]):
    """``[transports.NAME.options]``: ``protocol = "ssc32" | "maestro" | "dynamixel"`` and that protocol's
    fields."""
