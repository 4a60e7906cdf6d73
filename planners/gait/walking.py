"""Walking: the body velocity ramping toward its command, the gait clock, feet on the ground moving with the world
beneath the body, swinging feet on their arcs to touch-down points fixed at lift-off, and the creep's body shift
over the next support triangle before a lift.
"""

from __future__ import annotations

import math

import numpy as np

from tether.planners.base import FloatArray, JobError
from tether.planners.gait import commands as c
from tether.planners.gait.gait import Schedule, shift_into, stance_velocity, swing_point, touchdown
from tether.planners.gait.geometry import Geometry
from tether.planners.gait.stability import SHIFT_EXTRA_MM, Stability
from tether.planners.gait.state import GaitState

#: A foot this far from its stand point (mm), or this high above the ground, steps to it when the robot settles.
SETTLE_MM = 1.0
#: A creep lift waits until the body is this close (mm) to its shift (the aim follows the moving feet).
SHIFTED_MM = 0.5


def advance_odometry(odometry: FloatArray, v: FloatArray, dt_s: float) -> None:
    """Move the ground frame in the world by the body velocity ``v`` for ``dt_s`` (in place). Midpoint heading, so
    a turn's arc is followed to second order."""
    heading = odometry[2] + 0.5 * v[2] * dt_s
    cos, sin = math.cos(heading), math.sin(heading)
    odometry += dt_s * np.array([cos * v[0] - sin * v[1], sin * v[0] + cos * v[1], v[2]])


class Walking:
    def __init__(self, geometry: Geometry, stability: Stability) -> None:
        self.geometry = geometry
        self.options = geometry.options
        self.stability = stability

    def schedule(self, s: GaitState) -> Schedule:
        return self.geometry.schedules[s.walk.gait]

    def command(self, s: GaitState, v: FloatArray, gait: c.GaitKind | None) -> c.VelocityReply:
        """Take a live walk command (the caller has checked that the robot is under live control)."""
        legs = self.geometry.legs
        if s.reach is not None and np.any(v):
            raise JobError(f"{legs[s.reach.leg]} is reaching: `pose stand` puts the foot back first",
                           data={"leg": legs[s.reach.leg]})
        kind: c.GaitKind = gait or s.walk.gait
        stride = self.stability.check_velocity(v, kind, s.pose)
        # Another gait is taken up from a settled stand (``modes``): the robot stops walking this one first.
        s.walk.next_gait = kind if kind != s.walk.gait else None
        s.walk.command = v
        sched = self.geometry.schedules[kind]
        return c.VelocityReply(vx_mm_s=v[0], vy_mm_s=v[1], yaw_rad_s=v[2], gait=kind, cycle_s=sched.params.cycle_s,
                               stride_mm=stride)

    def needs_step(self, s: GaitState) -> np.ndarray:
        """The feet on the ground away from their stand points (or above the ground)."""
        neutral = self.geometry.neutral(s.pose.name)
        off = np.linalg.norm(s.feet[:, :2] - neutral[:, :2], axis=1) > SETTLE_MM
        return np.asarray((off | (s.feet[:, 2] > SETTLE_MM)) & ~s.walk.swinging)

    def drive(self, s: GaitState, target: FloatArray, dt_s: float) -> FloatArray:
        """Ramp the body velocity toward ``target`` for one tick and move the ground frame with it."""
        if not np.array_equal(target, s.walk.ramp_to):
            self._plan_ramp(s, target)
        v = s.walk.velocity.step(target, dt_s)
        advance_odometry(s.odometry, v, dt_s)
        return v

    def _plan_ramp(self, s: GaitState, target: FloatArray) -> None:
        """Change speed over a whole gait cycle at least (within the acceleration limits): each foot steps once
        on the way, so none is carried further from its stand point than a stride at the new speed allows."""
        s.walk.ramp_to = target.copy()
        o, cycle = self.options, self.schedule(s).params.cycle_s
        velocity = s.walk.velocity
        change = target - velocity.value
        planar = max(float(np.hypot(change[0], change[1])) / cycle, 1e-9)
        yaw = max(abs(float(change[2])) / cycle, 1e-12)
        velocity.accel = np.array([min(o.accel_mm_s2, planar), min(o.accel_mm_s2, planar),
                                   min(o.yaw_accel_rad_s2, yaw)])

    def advance(self, s: GaitState, dt_s: float, v: FloatArray, target: FloatArray) -> None:
        """One tick of the gait at body velocity ``v`` (ramping to ``target``): stance feet move with the ground,
        the clock runs, feet lift, swing and land; standing still, feet off their stand points step onto them."""
        sched = self.schedule(s)
        w = s.walk
        walking = bool(np.any(v) or np.any(target))
        reaching = s.reach is not None
        stance = ~w.swinging
        if s.reach is not None:
            stance[s.reach.leg] = s.reach.stage == "shift"
        s.feet[stance, :2] += stance_velocity(s.feet[stance], v) * dt_s
        w.ghost[w.swinging] += stance_velocity(w.ghost[w.swinging], v) * dt_s
        # Standing still, the feet settle once the body has reached its height and tilt (one thing at a time keeps
        # every joint within its limits).
        needs = self.needs_step(s) & (walking or s.body.arrived)
        if reaching or not (walking or needs.any() or w.swinging.any()):
            if not reaching:
                s.sway.target = np.zeros(2)
                w.shift_for = -1
            return
        lifting = needs | walking
        if sched.kind == "creep":
            self._plan_shift(s, sched, v, target, lifting)
        new_phase = (w.phase + dt_s / sched.params.cycle_s) % 1.0
        before, after = sched.window(w.phase), sched.window(new_phase)
        lift = (after >= 0.0) & (before < 0.0) & lifting
        if sched.kind == "creep" and lift.any() and np.max(np.abs(s.sway.target - s.sway.value)) > SHIFTED_MM:
            return  # the body is still shifting over the support triangle: the lift waits (so does the clock)
        w.phase = new_phase
        # Swing progress without wrapping: a swing that ended inside this tick lands, and its foot has been on
        # the ground for the rest of the tick.
        into = ((new_phase - sched.start) % 1.0) / sched.length
        landing = w.swinging & (into >= 1.0)
        self._swing_feet(s, sched, v, np.minimum(into, 1.0), w.swinging)
        if landing.any():
            late_s = (into[landing] - 1.0) * sched.length * sched.params.cycle_s
            s.feet[landing, :2] += stance_velocity(s.feet[landing], v) * late_s[:, None]
            s.feet[landing, 2] = 0.0
            w.swinging &= ~landing
        if lift.any():
            w.swinging |= lift
            w.ghost[lift] = s.feet[lift, :2]
            w.lift_z[lift] = s.feet[lift, 2]
            # The landing point is fixed at lift-off, for the velocity the body will have by then: one that moved
            # with the velocity ramp would drag the foot at the end of its swing.
            swing_s = sched.length * sched.params.cycle_s
            expected = w.velocity.value + w.velocity.limited(target - w.velocity.value, swing_s)
            w.land[lift] = touchdown(self.geometry.neutral(s.pose.name)[lift], expected, sched.stance_s)
            self._swing_feet(s, sched, v, after, lift)

    def _swing_feet(self, s: GaitState, sched: Schedule, v: FloatArray, u: FloatArray, legs: np.ndarray) -> None:
        if not legs.any():
            return
        w = s.walk
        land = w.land[legs]
        ghost = w.ghost[legs]
        left_s = (1.0 - u[legs]) * sched.length * sched.params.cycle_s
        predicted = ghost + stance_velocity(ghost, v) * left_s[:, None]
        s.feet[legs] = swing_point(ghost, land - predicted, w.lift_z[legs], sched.params.step_height_mm, u[legs])

    def _plan_shift(self, s: GaitState, sched: Schedule, v: FloatArray, target: FloatArray,
                    lifting: np.ndarray) -> None:
        """Creep: aim the body over the support triangle of the next leg to swing, before it lifts. Until the lift
        the aim follows the feet and the velocity the body is ramping to; during the swing it holds."""
        w = s.walk
        if np.flatnonzero(w.swinging).size or not lifting.any():
            return
        leg = sched.next_swing(w.phase)
        if not lifting[leg]:
            return
        cycle = sched.params.cycle_s
        until_s = ((sched.start[leg] - w.phase) % 1.0) * cycle
        v = v + w.velocity.limited(target - v, until_s)
        support = self.geometry.others(leg)
        mid_s = until_s + sched.length * cycle / 2
        predicted = s.feet[support, :2] + stance_velocity(s.feet[support], v) * mid_s
        travel = float(np.max(np.linalg.norm(stance_velocity(s.feet[support], v), axis=1)))
        need = self.options.stability_margin_mm + SHIFT_EXTRA_MM + travel * sched.length * cycle / 2
        shift = shift_into(predicted, np.array(self.options.com_mm), need)
        if shift is None:
            raise JobError(f"{self.geometry.legs[leg]}: cannot lift it: the other feet's support triangle leaves "
                           f"less than {need:.0f} mm around the centre of mass", data={"leg": self.geometry.legs[leg]})
        if leg == w.shift_for:  # the same shift, retargeted: keep the speed it was planned with
            s.sway.target = shift
        else:
            w.shift_for = leg
            self.stability.aim_shift(s.sway, shift, max(until_s, 0.5 * sched.shift * cycle))
