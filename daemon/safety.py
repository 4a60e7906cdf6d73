"""The limits layer: every setpoint passes here before any transport sees it.

Per axis: a setpoint outside the position range, or not a number, is refused (a fault naming the axis and the
value). Velocity and acceleration are slew-limited; a planner that asks for more than the axis can do is clamped,
and when the clamped output falls behind the request by more than the axis' tracking tolerance, that is a fault
too, because on a cable machine one lagging axis is a slack or overloaded cable.

An axis that turns without end (``continuous``) has no travel limits: a requested angle is taken modulo 2π and
reached the short way round, and the output counts whole turns so that it stays continuous. A ``velocity`` axis
(a rotor) needs nothing special: its limits come in the setpoint's own terms (see settings.VelocityAxis).

A fault stops motion in a controlled way: ``brake`` decelerates every axis at the same time scale, so the machine
stops along the tangent of its path within every axis' acceleration limit, then holds.
"""

from __future__ import annotations

import numpy as np

from tether.planners.base import AxisSpec, FloatArray

#: Relative slack on the velocity and acceleration checks, for float rounding only.
ROUNDING = 1e-9


class LimitFault(Exception):
    def __init__(self, axis: str, value: float, reason: str) -> None:
        super().__init__(f"{axis}: {reason} (value {value:.6g})")
        self.axis = axis
        self.value = value
        self.reason = reason


class Limiter:
    """Holds the last output position and velocity of every axis."""

    def __init__(self, axes: AxisSpec, tracking_tolerance: FloatArray) -> None:
        self.axes = axes
        self.tolerance = tracking_tolerance
        self.position = axes.home.copy()
        self.velocity = np.zeros_like(axes.home)
        self.wraps = axes.wraps

    def reset(self, position: FloatArray) -> None:
        """Start from a known position at rest (start-up, or after a transport reports where the axes are)."""
        self.position = np.clip(position, self.axes.min_pos, self.axes.max_pos)
        self.velocity = np.zeros_like(position)

    def follow(self, indices: np.ndarray, position: FloatArray) -> None:
        """Axes ``indices`` moved without the limits layer commanding them (calibration's torque mode): their output
        is where they are, at rest. Not clipped: an axis found past a limit is held there, not pulled back."""
        self.position[indices] = position
        self.velocity[indices] = 0.0

    def _refuse(self, index: int, value: float, reason: str) -> LimitFault:
        return LimitFault(self.axes.names[index], value, reason)

    def apply(self, requested: FloatArray, dt_s: float, requested_velocity: FloatArray | None = None) -> FloatArray:
        """The setpoints to send this tick. Raises LimitFault (and changes nothing) on a refused setpoint.

        ``requested_velocity`` is the planner's velocity at the end of the tick. The next tick's acceleration
        bound starts from it where the output followed the request, so that after a long tick (the loop skipped
        deadlines while the machine accelerated) the bound starts from where the axis is heading, not from the
        tick's average speed; it is believed only as far as the acceleration limit allows."""
        bad = ~np.isfinite(requested)
        if bad.any():
            i = int(np.argmax(bad))
            raise self._refuse(i, float(requested[i]), "setpoint is not a number")
        low = requested < self.axes.min_pos
        high = requested > self.axes.max_pos
        if low.any() or high.any():
            i = int(np.argmax(low | high))
            bound = self.axes.min_pos[i] if low[i] else self.axes.max_pos[i]
            side = "below the minimum" if low[i] else "above the maximum"
            raise self._refuse(i, float(requested[i]), f"setpoint {side} {bound:g} {self.axes.units[i]}")
        dv = self.axes.max_accel * dt_s * (1 + ROUNDING)
        vmax = self.axes.max_speed * (1 + ROUNDING)
        wanted = self._offset(requested, self.position) / dt_s
        velocity = np.clip(np.clip(wanted, self.velocity - dv, self.velocity + dv), -vmax, vmax)
        position = np.clip(self.position + velocity * dt_s, self.axes.min_pos, self.axes.max_pos)
        behind = np.abs(self._offset(position, requested))
        lag = behind > self.tolerance
        if lag.any():
            i = int(np.argmax(lag))
            raise self._refuse(
                i, float(requested[i]),
                f"planner asked for more than the axis' speed or acceleration limit; output would lag "
                f"{behind[i]:.3g} {self.axes.units[i]} behind (tolerance {self.tolerance[i]:g})")
        average = (position - self.position) / dt_s
        self.velocity = average
        if requested_velocity is not None:
            followed = behind <= 1e-9 * (1.0 + np.abs(requested))
            end = np.clip(np.clip(requested_velocity, average - dv / 2, average + dv / 2), -vmax, vmax)
            self.velocity = np.where(followed & np.isfinite(end), end, average)
        self.position = position
        return position

    def _offset(self, target: FloatArray, origin: FloatArray) -> FloatArray:
        """target - origin; on an axis that turns without end, the short way round, in [-π, π)."""
        offset = target - origin
        if self.wraps.any():
            offset = np.where(self.wraps, (offset + np.pi) % (2 * np.pi) - np.pi, offset)
        return offset

    def brake(self, dt_s: float) -> FloatArray:
        """One tick of a synchronized controlled stop; returns the held position once at rest."""
        speed = np.abs(self.velocity)
        if not speed.any():
            return self.position
        time_to_stop = float(np.max(speed / self.axes.max_accel))
        # Within one tick of rest (a tiny speed, even a denormal one): stop now.
        velocity = self.velocity * (1.0 - dt_s / time_to_stop) if time_to_stop > dt_s else np.zeros_like(speed)
        # As in apply, the stored velocity is the realized one: (new position - old position) / dt.
        position = np.clip(self.position + velocity * dt_s, self.axes.min_pos, self.axes.max_pos)
        self.velocity = (position - self.position) / dt_s
        self.position = position
        return position

    def freeze(self) -> FloatArray:
        """E-stop: the output stops changing at once (the transports cut the drives)."""
        self.velocity = np.zeros_like(self.velocity)
        return self.position

    @property
    def at_rest(self) -> bool:
        return not np.any(self.velocity)
