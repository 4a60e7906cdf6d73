"""Stability and feasibility: the support polygon and its margin, the body shift that keeps the centre of mass
inside it, and the checks that refuse a command (a pose or a velocity the legs cannot reach, a lift the other feet
cannot carry) or stop the robot (a foot out of reach this tick, the margin lost).
"""

from __future__ import annotations

import numpy as np

from tether.planners.base import FloatArray, JobError
from tether.planners.gait import commands as c
from tether.planners.gait.gait import Schedule, shift_into, stance_velocity, support_margin, swing_peak_accel, touchdown
from tether.planners.gait.geometry import Geometry, tilt_matrix, to_body_frame
from tether.planners.gait.ik import Solver
from tether.planners.gait.motion import PositionFollower
from tether.planners.gait.state import BodyPose, GaitState

#: A tick whose feet the legs miss by more than this (mm) is a fault: the plan asked for an unreachable pose.
MISS_MM = 1.0
#: A foot on the ground whose joint comes this close to a limit (rad) halts the body until it has stepped.
ROOM_RAD = 0.05
#: Extra distance (mm) the body shifts beyond the stability margin before a lift.
SHIFT_EXTRA_MM = 3.0
#: How much larger than at the stand points a creep's body shift is allowed for when a command is checked.
SHIFT_ALLOWANCE = 1.3


class Stability:
    def __init__(self, geometry: Geometry) -> None:
        self.geometry = geometry
        self.options = geometry.options

    # ----- every tick ------------------------------------------------------------------------------------------

    def support(self, s: GaitState) -> np.ndarray:
        """Legs bearing weight, anticlockwise."""
        down = ~s.walk.swinging
        r = s.reach
        if r is not None and r.stage != "shift":
            down[r.leg] = False
        return np.array([i for i in self.geometry.ccw if down[i]], dtype=int)

    def solve(self, s: GaitState) -> FloatArray:
        """This tick's joint angles for the feet; a foot the legs miss stops the robot."""
        g = self.geometry
        solution = g.ik.solve(s.to_body(s.feet), s.angles)
        s.last_solution = solution
        worst = int(np.argmax(solution.error_mm))
        if solution.error_mm[worst] > MISS_MM:
            raise JobError(f"{g.legs[worst]}: foot target out of reach by {solution.error_mm[worst]:.1f} mm "
                           f"({g.why(solution.angles[worst], worst)})", data={"leg": g.legs[worst]})
        s.angles = solution.angles
        return solution.angles

    def watch_room(self, s: GaitState, angles: FloatArray) -> None:
        """Note the feet on the ground whose joints come near a limit (a change of command can carry a stance
        foot past where either command alone would take it); the body slows to a halt until they have stepped."""
        chains, legs = self.geometry.chains, self.geometry.legs
        room = np.minimum(angles - chains.lower, chains.upper - angles).min(axis=1)
        down = np.zeros(len(legs), dtype=bool)
        down[self.support(s)] = True
        tight = down & (room < ROOM_RAD)
        s.cramped = [legs[i] for i in np.flatnonzero(tight)] or [
            leg for leg in s.cramped if down[legs.index(leg)] and room[legs.index(leg)] < 2 * ROOM_RAD]

    def check(self, s: GaitState) -> None:
        """Keep the margin of static stability; losing it stops the robot."""
        support = self.support(s)
        if len(support) < 3:  # trot on two feet: dynamically balanced, not statically
            s.margin_mm = None
            return
        com = s.sway.value + np.array(self.options.com_mm)
        s.margin_mm = support_margin(s.feet[support, :2], com)
        if s.margin_mm < self.options.stability_margin_mm - 1e-6:
            names = [self.geometry.legs[i] for i in support]
            raise JobError(f"static stability lost: the centre of mass is {s.margin_mm:.1f} mm inside the support "
                           f"polygon of {', '.join(names)} (the margin is {self.options.stability_margin_mm:g} mm)",
                           data={"legs": names})

    def aim_shift(self, sway: PositionFollower, shift: FloatArray, within_s: float) -> None:
        """Move the body shift to ``shift``, fast enough to arrive within ``within_s``."""
        distance = float(np.max(np.abs(shift - sway.value)))
        o = self.options
        sway.speed = np.full(2, max(o.body_speed_mm_s, 2.2 * distance / within_s))
        sway.accel = np.full(2, max(o.body_accel_mm_s2, 4.4 * distance / within_s**2))
        sway.target = shift

    def lift_shift(self, s: GaitState, leg: int) -> FloatArray:
        """The body shift that lets ``leg`` lift from where the feet are now (a reach)."""
        need = self.options.stability_margin_mm + SHIFT_EXTRA_MM
        shift = shift_into(s.feet[self.geometry.others(leg), :2], np.array(self.options.com_mm), need)
        if shift is None:
            raise JobError(f"{self.geometry.legs[leg]}: cannot lift it: the other feet leave less than {need:.0f} mm "
                           f"around the centre of mass", data={"leg": self.geometry.legs[leg], "reason": "unstable"})
        return shift

    # ----- checks shared by commands and scripts ---------------------------------------------------------------

    def check_reachable(self, body_targets: FloatArray, what: list[str]) -> None:
        """Refuse when any of ``body_targets`` (K*L, 3: K batches of all legs) is out of reach."""
        g, o = self.geometry, self.options
        legs = len(g.legs)
        batches = len(body_targets) // legs
        solver = g.ik if batches == 1 else Solver(g.chains.take(np.tile(np.arange(legs), batches)),
                                                  iterations=o.iterations, tolerance_mm=o.tolerance_mm)
        solution = solver.solve(body_targets, np.tile(g.seed, (batches, 1)))
        bad = np.flatnonzero(solution.error_mm > MISS_MM)
        if bad.size:
            k = int(bad[0])
            leg = k % legs
            point = ", ".join(f"{x:.1f}" for x in body_targets[k])
            raise JobError(f"{g.legs[leg]}: cannot reach {what[k // legs]} ({point}) mm: "
                           f"{solution.error_mm[k]:.1f} mm short, {g.why(solution.angles[k], leg)}",
                           data={"leg": g.legs[leg], "reason": "unreachable"})

    def check_pose(self, p: c.PoseParams) -> BodyPose:
        """The pose ``p`` asks for, refused when beyond the tilt limit or out of the legs' reach."""
        o = self.options
        if p.name not in o.poses:
            raise JobError(f"no pose {p.name!r} in the settings (poses: {', '.join(o.poses)})")
        for name, value in (("roll_rad", p.roll_rad), ("pitch_rad", p.pitch_rad)):
            if abs(value) > o.max_tilt_rad:
                raise JobError(f"{name} {value:g} is beyond max_tilt_rad {o.max_tilt_rad:g}", data={"field": name})
        pose = BodyPose(p.name, p.height_mm or o.poses[p.name].height_mm, p.roll_rad, p.pitch_rad)
        origin = np.array([0.0, 0.0, pose.height_mm])
        self.check_reachable(to_body_frame(self.geometry.neutral(p.name), origin, tilt_matrix(p.roll_rad, p.pitch_rad)),
                             [f"its {p.name} point"])
        return pose

    def check_velocity(self, v: FloatArray, gait: str, pose: BodyPose) -> float:
        """Refuse a body velocity the gait cannot walk in ``pose``; returns the longest stance travel (mm)."""
        if not np.any(v):
            return 0.0
        if pose.name != "stand":
            raise JobError(f"walking needs the stand pose (the robot is in {pose.name}): `pose stand` first")
        g, o = self.geometry, self.options
        sched = g.schedules[gait]
        neutral = g.neutral("stand")
        travel = np.linalg.norm(stance_velocity(neutral, v), axis=1) * sched.stance_s
        worst = int(np.argmax(travel))
        if travel[worst] > sched.params.step_length_mm:
            raise JobError(f"{g.legs[worst]}: this velocity needs a {travel[worst]:.0f} mm stride, more than "
                           f"{gait}.step_length_mm {sched.params.step_length_mm:g}; go slower",
                           data={"leg": g.legs[worst], "reason": "stride"})
        swing_s = sched.length * sched.params.cycle_s
        accel = swing_peak_accel(float(travel[worst]), sched.params.step_height_mm, swing_s)
        if accel > o.swing_accel_mm_s2:
            raise JobError(f"{g.legs[worst]}: a {travel[worst]:.0f} mm step in {swing_s:.2f} s accelerates the "
                           f"foot at {accel:.0f} mm/s^2, more than swing_accel_mm_s2 {o.swing_accel_mm_s2:g}; "
                           "go slower",
                           data={"leg": g.legs[worst], "reason": "acceleration"})
        land = np.column_stack([touchdown(neutral, v, sched.stance_s), np.zeros(len(g.legs))])
        lift = 2 * neutral - land
        apex = neutral + np.array([0.0, 0.0, sched.params.step_height_mm])
        rot = tilt_matrix(pose.roll_rad, pose.pitch_rad)
        shifts = self._gait_shifts(sched, neutral, v)
        # Feet on the ground while the body shifts for any swing; the top of a step with the body shifted for that
        # leg's own swing.
        points, what = [], []
        for shift in shifts.values():
            origin = np.array([shift[0], shift[1], pose.height_mm])
            points.append(to_body_frame(np.concatenate([land, lift]), origin, rot))
            what += ["its touch-down point", "its lift-off point"]
        own = np.array([shifts.get(leg, np.zeros(2)) for leg in range(len(g.legs))])
        points.append((apex - np.column_stack([own, np.full(len(own), pose.height_mm)])) @ rot)
        what.append("the top of its step")
        self.check_reachable(np.concatenate(points), what)
        return float(travel[worst])

    def _gait_shifts(self, sched: Schedule, neutral: FloatArray, v: FloatArray) -> dict[int, FloatArray]:
        """The body shift a gait makes for each leg's swing around the stand points (creep; none for trot)."""
        if sched.kind != "creep":
            return {-1: np.zeros(2)}
        swing_s = sched.length * sched.params.cycle_s
        travel = float(np.max(np.linalg.norm(stance_velocity(neutral, v), axis=1)))
        need = self.options.stability_margin_mm + SHIFT_EXTRA_MM + travel * swing_s / 2
        shifts = {}
        for leg in sched.order:
            shift = shift_into(neutral[self.geometry.others(leg), :2], np.array(self.options.com_mm), need)
            if shift is None:
                raise JobError(f"{self.geometry.legs[leg]}: cannot lift it: the other feet's support triangle leaves "
                               f"less than {need:.0f} mm around the centre of mass",
                               data={"leg": self.geometry.legs[leg], "reason": "unstable"})
            # Walking spreads the support feet along their strides, which asks for more shift than the stand points.
            shifts[leg] = SHIFT_ALLOWANCE * shift
        return shifts

