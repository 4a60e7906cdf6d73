"""Path following with a live rate: the one mechanism behind speed factor, pause, stop and reverse.

A trajectory is planned once in path time tau (seconds at speed factor 1). Every tick the follower advances tau by
rate * dt, where the rate ramps toward what the state asks (+speed forward, 0 to hold, -speed in reverse). The ramp
is limited so that every axis keeps its acceleration limit: joint acceleration is q''(tau) r^2 + q'(tau) r', so
each axis bounds r' to an interval and the follower stays inside their intersection. Because the path itself
never changes, pausing, slowing down and reversing all stay exactly on the planned path.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from tether.planners.base import AxisSpec, FloatArray, Motion, StepResult

#: Fraction of each axis' acceleration limit the rate ramp may use: headroom for sampling at tick boundaries.
ACCEL_MARGIN = 0.95
#: Below this rate (1/s of path time per s) a hold counts as at rest.
REST_RATE = 1e-9


class Trajectory(Protocol):
    @property
    def duration_s(self) -> float: ...

    def sample(self, tau_s: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Position, d/dtau and d2/dtau2 of every axis at path time ``tau_s`` (clamped to [0, duration])."""
        ...

    def peaks(self) -> tuple[FloatArray, FloatArray]:
        """The largest |d/dtau| and |d2/dtau2| of every axis over the whole trajectory."""
        ...


def max_rate(trajectory: Trajectory, axes: AxisSpec) -> float:
    """The largest constant rate at which the whole trajectory keeps every velocity and acceleration limit
    (leaving the follower's acceleration margin free for ramping the rate)."""
    peak_velocity, peak_accel = trajectory.peaks()
    with np.errstate(divide="ignore"):
        return float(min(np.min(axes.max_speed / peak_velocity),
                         np.sqrt(np.min(axes.max_accel * ACCEL_MARGIN / peak_accel))))


@dataclass
class PathFollower:
    trajectory: Trajectory
    axes: AxisSpec
    rate_cap: float
    tau_s: float = 0.0
    rate: float = 0.0
    speed_factor: float = 1.0

    def set_speed(self, factor: float) -> float:
        """Ask for a new speed factor; it is capped so the planned path stays within the limits."""
        if not np.isfinite(factor) or factor <= 0.0:
            raise ValueError(f"speed factor must be a positive number, got {factor}")
        self.speed_factor = min(factor, self.rate_cap)
        return self.speed_factor

    def _rate_bounds(self, dq: FloatArray, ddq: FloatArray, dt_s: float) -> tuple[float, float]:
        """The interval of rate derivative r' that keeps every axis within its acceleration limit.

        The bound holds for the path tangent at the start of the tick and for the one predicted at its end, so
        a tick that starts near rest (tangent close to zero) cannot take the whole budget in one jump.
        """
        accel = self.axes.max_accel * ACCEL_MARGIN
        curvature = ddq * (self.rate * self.rate)
        tangents = np.stack((dq, dq + ddq * (self.rate * dt_s)))
        with np.errstate(divide="ignore", invalid="ignore"):
            first, second = (-accel - curvature) / tangents, (accel - curvature) / tangents
        moving = np.abs(tangents) > 1e-12  # an axis at rest on the path puts no bound on r'
        low = np.where(moving, np.minimum(first, second), -np.inf)
        high = np.where(moving, np.maximum(first, second), np.inf)
        return float(low.max()), float(high.min())

    def step(self, dt_s: float, motion: Motion) -> StepResult:
        target = {Motion.FORWARD: self.speed_factor, Motion.HOLD: 0.0, Motion.REVERSE: -self.speed_factor}[motion]
        _, dq, ddq = self.trajectory.sample(self.tau_s)
        low, high = self._rate_bounds(dq, ddq, dt_s)
        wanted = (target - self.rate) / dt_s
        # An empty interval means the path already asks for the whole acceleration budget: split the difference.
        change = (low + high) / 2 if low > high else min(max(wanted, low), high)
        new_rate = self.rate + change * dt_s
        if (target - self.rate) * (target - new_rate) < 0:  # do not overshoot the requested rate
            new_rate = target
        with np.errstate(divide="ignore"):
            speed_cap = float(np.min(self.axes.max_speed / np.abs(dq)))
        new_rate = float(np.clip(new_rate, -speed_cap, speed_cap))
        self.tau_s += (self.rate + new_rate) / 2 * dt_s
        self.rate = new_rate
        finished = False
        # At either end of the path the machine is at rest: that finishes the motion that was heading there, and
        # a hold.
        if self.tau_s >= self.trajectory.duration_s:
            self.tau_s, self.rate = self.trajectory.duration_s, 0.0
            finished = motion is not Motion.REVERSE
        elif self.tau_s <= 0.0:
            self.tau_s, self.rate = 0.0, 0.0
            finished = motion is not Motion.FORWARD
        elif motion is Motion.HOLD and abs(self.rate) < REST_RATE:
            self.rate, finished = 0.0, True
        q, dq, _ = self.trajectory.sample(self.tau_s)
        return StepResult(position=q, velocity=dq * self.rate, finished=finished)
