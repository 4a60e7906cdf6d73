"""Reaching: one foot to a point in the body frame while the other three hold, the body first shifted over them,
and back to its stand point when the robot stands again (or pauses).
"""

from __future__ import annotations

import numpy as np

from tether.planners.base import FloatArray, JobError
from tether.planners.gait import commands as c
from tether.planners.gait.geometry import Geometry, to_body_frame
from tether.planners.gait.ik import Solution
from tether.planners.gait.motion import bump, min_jerk
from tether.planners.gait.stability import MISS_MM, Stability
from tether.planners.gait.state import GaitState, Reach
from tether.planners.gait.walking import SETTLE_MM

#: Shortest reach move (s).
MIN_REACH_S = 0.3


class Reaching:
    def __init__(self, geometry: Geometry, stability: Stability) -> None:
        self.geometry = geometry
        self.stability = stability

    def start(self, s: GaitState, params: c.ReachParams) -> c.ReachReply:
        """Take a reach command (the caller has checked that the robot is under live control)."""
        legs = self.geometry.legs
        if params.leg not in legs:
            raise JobError(f"no leg {params.leg!r} (legs: {', '.join(legs)})", data={"field": "leg"})
        leg = legs.index(params.leg)
        current = s.reach
        if current is not None and current.leg != leg:
            raise JobError(f"{legs[current.leg]} is reaching: `pose stand` puts it back first",
                           data={"leg": legs[current.leg]})
        if np.any(s.walk.command) or not s.walk.velocity.at_rest or s.walk.swinging.any():
            raise JobError("the robot is walking: `walk stop` first", data={"leg": params.leg})
        target = np.array([params.x_mm, params.y_mm, params.z_mm])
        solution = self._solution(s, leg, target)
        origin, rot = s.frame()
        shift = current.shift if current is not None else self.stability.lift_shift(s, leg)
        goal = target @ rot.T + np.array([shift[0], shift[1], origin[2]])
        if goal[2] < -SETTLE_MM:
            raise JobError(f"{params.leg}: the point is {-goal[2]:.0f} mm below the ground",
                           data={"leg": params.leg, "reason": "below the ground"})
        others = to_body_frame(s.feet, np.array([shift[0], shift[1], origin[2]]), rot)
        others[leg] = target
        self.stability.check_reachable(others, ["its foot after the body shift"])
        if current is not None and current.stage in ("move", "hold"):
            current.stage, current.start, current.t_s, current.goal = "move", s.feet[leg].copy(), 0.0, goal
            current.duration_s = self._duration(goal - current.start)
        else:
            s.reach = Reach(leg, "shift", goal, shift)
            self.stability.aim_shift(s.sway, shift, 2 * MIN_REACH_S)
        return c.ReachReply(leg=params.leg, angles_rad=solution.angles[leg].tolist(),
                            error_mm=float(solution.error_mm[leg]))

    def _solution(self, s: GaitState, leg: int, target: FloatArray) -> Solution:
        g = self.geometry
        targets = s.to_body(s.feet)
        targets[leg] = target
        solution = g.ik.solve(targets, s.angles)
        if solution.error_mm[leg] > MISS_MM:
            raise JobError(f"{g.legs[leg]}: cannot reach ({target[0]:.1f}, {target[1]:.1f}, {target[2]:.1f}) mm: "
                           f"{solution.error_mm[leg]:.1f} mm short, {g.why(solution.angles[leg], leg)}",
                           data={"leg": g.legs[leg], "reason": "unreachable"})
        return solution

    def advance(self, s: GaitState, dt_s: float, *, holding: bool) -> None:
        """One tick of the reach: wait for the body shift, then move the foot on a min-jerk path (lifted when it
        starts and ends on the ground); a pause puts it back."""
        r = s.reach
        if r is None:
            return
        if holding and r.stage != "return":
            self.put_back(s)
            if s.reach is None:  # dropped before the foot lifted: it stays where it is
                return
        if r.stage == "shift":
            if not s.sway.arrived:
                return
            r.stage, r.start, r.t_s = "move", s.feet[r.leg].copy(), 0.0
            r.duration_s = self._duration(r.goal - r.start)
        if r.stage in ("move", "return"):
            assert r.start is not None
            r.t_s += dt_s
            u = min(r.t_s / r.duration_s, 1.0)
            grounded = r.start[2] <= SETTLE_MM and r.goal[2] <= SETTLE_MM
            point = r.start + (r.goal - r.start) * float(min_jerk(u))
            step_height_mm = self.geometry.schedules[s.walk.gait].params.step_height_mm
            point[2] += step_height_mm * float(bump(u)) if grounded else 0.0
            s.feet[r.leg] = point
            if u >= 1.0:
                if r.stage == "return":
                    s.feet[r.leg, 2] = 0.0
                    s.reach = None
                    s.sway.target = np.zeros(2)
                else:
                    r.stage = "hold"

    def put_back(self, s: GaitState) -> None:
        """Send a reaching foot back to its stand point (a reach still waiting for its shift is dropped)."""
        r = s.reach
        if r is None or r.stage == "return":
            return
        if r.stage == "shift":  # never lifted
            s.reach = None
            s.sway.target = np.zeros(2)
            return
        r.stage, r.start, r.t_s = "return", s.feet[r.leg].copy(), 0.0
        r.goal = self.geometry.neutral(s.pose.name)[r.leg]
        r.duration_s = self._duration(r.goal - r.start)

    def _duration(self, delta: FloatArray) -> float:
        return max(MIN_REACH_S, 1.875 * float(np.linalg.norm(delta)) / self.geometry.options.body_speed_mm_s)
