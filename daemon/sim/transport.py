"""The ``sim`` transport: first-order motor models that produce feedback, so the whole daemon runs without
hardware. It speaks no wire protocol (the protocol-level simulators live beside it, per device)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from tether.daemon.sim.motor import FirstOrderMotors
from tether.daemon.transports.base import AxisBinding, LinkState, Transport
from tether.planners.base import FloatArray


class SimOptions(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    time_constant_s: float = Field(0.01, ge=0.0, le=10.0, description="first-order lag of every motor")
    speed_margin: float = Field(1.5, ge=1.0, description="drive speed limit as a multiple of the axis limit")


class SimTransport(Transport):
    Options = SimOptions

    def __init__(self, name: str, options: BaseModel, axes: Sequence[AxisBinding]) -> None:
        super().__init__(name, options, axes)
        assert isinstance(options, SimOptions)
        home = np.array([a.settings.limits().home for a in axes], dtype=float)
        max_speed = np.array([a.settings.limits().max_speed for a in axes], dtype=float) * options.speed_margin
        self.motors = FirstOrderMotors(home, options.time_constant_s, max_speed)
        self.powered = False

    @property
    def kind(self) -> str:
        return "sim"

    async def open(self) -> None:
        self.state = LinkState.OPENING
        self.powered, self.state, self.reason = True, LinkState.ACTIVE, None

    async def close(self) -> None:
        self.powered = False
        self.state = LinkState.CLOSED

    def write(self, position: FloatArray, velocity: FloatArray, dt_s: float) -> None:
        if self.state is not LinkState.ACTIVE:
            return
        if self.powered:
            self.motors.advance(position, dt_s)

    def feedback(self) -> tuple[FloatArray, FloatArray]:
        return self.motors.position, self.motors.velocity

    def estop(self) -> None:
        self.powered = False
        self.motors.stop()

    def vanish(self, reason: str = "device disconnected") -> None:
        """Fault injection for tests: the simulated device goes away."""
        self._fail(f"{self.name}: {reason}")
