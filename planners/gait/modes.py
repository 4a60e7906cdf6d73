"""Mode changes: the body's pose (stand, sit, rest), gait scripts' steps, and the rules for when a new velocity or
a new gait is taken up (from a settled stand, never in the middle of a stride pattern).
"""

from __future__ import annotations

import numpy as np

from tether.planners.base import FloatArray, JobError
from tether.planners.gait import commands as c
from tether.planners.gait.reaching import Reaching
from tether.planners.gait.stability import Stability
from tether.planners.gait.state import BodyPose, GaitState
from tether.planners.gait.walking import Walking


class Modes:
    def __init__(self, stability: Stability, walking: Walking, reaching: Reaching) -> None:
        self.stability = stability
        self.walking = walking
        self.reaching = reaching

    def pose(self, s: GaitState, params: c.PoseParams) -> c.PoseReply:
        """Take a live pose command (the caller has checked that the robot is under live control)."""
        if np.any(s.walk.command) and params.name != "stand":
            raise JobError(f"the robot is walking: `walk stop` before {params.name}")
        pose = self.stability.check_pose(params)
        self.set_pose(s, pose)
        return c.PoseReply(name=pose.name, height_mm=pose.height_mm, roll_rad=pose.roll_rad,
                           pitch_rad=pose.pitch_rad)

    def set_pose(self, s: GaitState, pose: BodyPose) -> None:
        s.pose = pose
        s.body.target = np.array([pose.height_mm, pose.roll_rad, pose.pitch_rad])
        self.reaching.put_back(s)

    def apply(self, s: GaitState, step: c.ScriptStep) -> None:
        """Make a gait script's step the command in force."""
        if step.pose is not None:
            self.set_pose(s, self.stability.check_pose(step.pose))
            s.walk.command = np.zeros(3)
        else:
            command = step.walk or step.move
            assert command is not None
            if command.gait is not None and command.gait != s.walk.gait:
                s.walk.next_gait = command.gait
            s.walk.command = np.array(command.velocity())

    def take_up_gait(self, s: GaitState) -> None:
        """Another gait's schedule would read a swing in progress (or the creep's body shift) as its own: a new
        gait starts from a settled stand, and the walk (and a script's clock) waits for it."""
        if s.walk.next_gait is not None and self.settled(s):
            s.walk.gait, s.walk.next_gait = s.walk.next_gait, None

    def gate(self, s: GaitState, wanted: FloatArray) -> FloatArray:
        """The velocity the body ramps to this tick, given the command ``wanted``."""
        w = s.walk
        target = np.zeros(3) if w.next_gait is not None else wanted
        if np.any(target) and not np.array_equal(target, w.applied) and not (
                w.velocity.at_rest and self.standing(s)):
            # A new walking velocity starts from a stand: the body risen, the feet settled on their stand points,
            # where the command was checked. Going straight from one stride pattern to another could carry a
            # foot out of reach.
            target = np.zeros(3)
        if self.walking.schedule(s).kind == "creep" and w.swinging.any():
            # A new velocity (a stop's zero too) waits for the swinging foot to land: the body must stay over the
            # support triangle it shifted onto for this swing, which was planned for the velocity in force.
            target = w.applied
        w.applied = target
        if s.cramped:
            target = np.zeros(3)  # a foot on the ground nears a joint limit: let it step before walking on
        return target

    def standing(self, s: GaitState) -> bool:
        """Every foot on its stand point, the body at its pose, nothing swinging."""
        return (not s.walk.swinging.any() and s.reach is None and not self.walking.needs_step(s).any()
                and s.body.arrived)

    def settled(self, s: GaitState) -> bool:
        return s.walk.velocity.at_rest and self.standing(s) and s.sway.arrived
