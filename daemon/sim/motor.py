"""A first-order motor or servo: the measured position follows the setpoint with a time constant and a speed
limit. Vectorized over all axes of a transport. Pure math, no I/O."""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np

from tether.planners.base import FloatArray


class ServoModel(Protocol):
    """What a protocol simulator moves: a position and velocity per channel (device units) that head for the
    setpoints. ``FirstOrderMotors`` follows them; ``physics_servos.PhysicsServos`` is a physics model's joints."""

    position: FloatArray
    velocity: FloatArray

    def advance(self, setpoint: FloatArray, dt_s: float) -> None: ...


class FirstOrderMotors:
    def __init__(self, position: FloatArray, time_constant_s: float, max_speed: FloatArray) -> None:
        self.position = position.astype(float).copy()
        self.velocity = np.zeros_like(self.position)
        self.time_constant_s = time_constant_s
        self.max_speed = max_speed

    def advance(self, setpoint: FloatArray, dt_s: float) -> None:
        # Exact discretisation of x' = (u - x) / T over one step, then the drive's speed limit.
        gain = 1.0 - math.exp(-dt_s / self.time_constant_s) if self.time_constant_s > 0 else 1.0
        step = np.clip((setpoint - self.position) * gain, -self.max_speed * dt_s, self.max_speed * dt_s)
        self.position = self.position + step
        self.velocity = step / dt_s

    def stop(self) -> None:
        self.velocity = np.zeros_like(self.velocity)
