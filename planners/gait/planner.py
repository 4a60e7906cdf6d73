"""The gait planner: a legged robot walking under live control or from a gait script.

Every tick: the body velocity ramps toward its command within the acceleration limits; the gait clock decides
which feet swing; feet on the ground move with the world beneath the body, swinging feet follow smooth arcs to
their touch-down points; the body shifts over the next support triangle before a creep lift; the feet are turned
into servo angles by the leg solver (`ik`: the closed form where the legs allow it, constrained FABRIK otherwise), all
legs in one call; static stability is checked.

Jobs and live control: ``load`` takes a gait script (see ``commands``); ``live = true`` in it, or a script that is
only ``live = true``, puts the robot under live control once its steps are done, and ``walk``, ``move``, ``reach``
and ``pose`` drive it while the job runs. ``pause`` and ``stop`` bring the body to rest and settle every foot back
to its stand point; ``stop`` then ends the job. ``reverse`` walks back: the script runs backwards, and a live
command is negated.

This module composes the parts, each with one job over the plain state in ``state``: ``walking`` (the gait),
``reaching`` (one foot to a point), ``stability`` (support, body shift, the checks that refuse or stop) and
``modes`` (poses, and when a new velocity or gait is taken up); ``script`` runs a job's steps.
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable
from typing import Any, TypeVar

import numpy as np
from pydantic import BaseModel

from tether.planners.base import (
    AxisSpec,
    Feedback,
    FloatArray,
    Job,
    JobError,
    JobSource,
    Motion,
    Planner,
    PlannerMethod,
    StepResult,
)
from tether.planners.gait import commands as c
from tether.planners.gait.config import GaitOptions, check_axes
from tether.planners.gait.fabrik import forward_kinematics
from tether.planners.gait.geometry import Geometry
from tether.planners.gait.ik import Solver
from tether.planners.gait.modes import Modes
from tether.planners.gait.motion import PositionFollower, RateFollower
from tether.planners.gait.reaching import Reaching
from tether.planners.gait.script import Clock, GaitJob
from tether.planners.gait.stability import Stability
from tether.planners.gait.state import BodyPose, GaitState, Reach, Stride
from tether.planners.gait.walking import Walking
from tether.planners.programs import read_program

RESTING = BodyPose("rest", 0.0, 0.0, 0.0)  # as a job begins: walking needs a stand step first

P = TypeVar("P", bound=BaseModel)
R = TypeVar("R", bound=BaseModel)


def control(params: type[P], result: type[R], summary: str, handler: Callable[[P], Awaitable[R]]) -> PlannerMethod:
    """A control method whose handler takes the very model its calls are validated against (the daemon validates
    them before the call, so this only hands the handler its own type)."""
    async def call(given: BaseModel) -> BaseModel:
        return await handler(params.model_validate(given))

    return PlannerMethod(params, result, "control", summary, call)


class GaitPlanner(Planner):
    Options = GaitOptions

    @classmethod
    def check_axes(cls, options: BaseModel, axes: AxisSpec) -> list[tuple[str, str]]:
        assert isinstance(options, GaitOptions)
        return check_axes(options, axes)

    def __init__(self, options: BaseModel, axes: AxisSpec) -> None:
        super().__init__(options, axes)
        assert isinstance(options, GaitOptions)
        self.o = options
        self.geometry = Geometry(options, axes)
        self.legs = self.geometry.legs
        self.chains = self.geometry.chains
        self.stability = Stability(self.geometry)
        self.walking = Walking(self.geometry, self.stability)
        self.reaching = Reaching(self.geometry, self.stability)
        self.modes = Modes(self.stability, self.walking, self.reaching)
        self._job: GaitJob | None = None
        self.clock = Clock()
        self.state = self._start(axes.home.copy(), None, np.zeros(3))

    def _start(self, position: FloatArray, previous: GaitState | None, odometry: FloatArray) -> GaitState:
        """The state from joint ``position``: every foot where it is, counted on the ground, the body at rest;
        with no ``previous`` state the lowest foot is on the ground and the robot counts as resting, else the body
        keeps the pose and the place where it stopped."""
        o, g = self.o, self.geometry
        angles = position[g.columns].copy()
        feet = forward_kinematics(g.chains, angles)[:, -1]
        if previous is None:
            pose = BodyPose("rest", max(float(-feet[:, 2].min()), 1.0), 0.0, 0.0)
            sway, body = np.zeros(2), np.array([pose.height_mm, 0.0, 0.0])
        else:
            pose, sway, body = previous.pose, previous.sway.value.copy(), previous.body.value.copy()
        legs = len(g.legs)
        s = GaitState(
            output=position.copy(), angles=angles, feet=feet, pose=pose,
            body=PositionFollower(body, np.array([o.body_speed_mm_s, o.tilt_speed_rad_s, o.tilt_speed_rad_s]),
                                  np.array([o.body_accel_mm_s2, 5 * o.tilt_speed_rad_s, 5 * o.tilt_speed_rad_s])),
            sway=PositionFollower(sway, np.full(2, o.body_speed_mm_s), np.full(2, o.body_accel_mm_s2)),
            walk=Stride(velocity=RateFollower(np.array([o.accel_mm_s2, o.accel_mm_s2, o.yaw_accel_rad_s2]),
                                              [[0, 1], [2]]),
                        gait=o.gait, swinging=np.zeros(legs, dtype=bool), ghost=np.zeros((legs, 2)),
                        land=np.zeros((legs, 2)), lift_z=np.zeros(legs)),
            odometry=odometry)
        s.feet = s.to_ground(feet)
        s.feet[:, 2] = np.maximum(s.feet[:, 2], 0.0)
        return s

    # ----- what tools and tests look at ------------------------------------------------------------------------

    @property
    def ik(self) -> Solver:
        return self.geometry.ik

    @ik.setter
    def ik(self, solver: Solver) -> None:
        self.geometry.ik = solver

    @property
    def output(self) -> FloatArray:
        return self.state.output

    @property
    def feet(self) -> FloatArray:
        return self.state.feet

    @property
    def angles(self) -> FloatArray:
        return self.state.angles

    @property
    def body(self) -> PositionFollower:
        return self.state.body

    @property
    def velocity(self) -> RateFollower:
        return self.state.walk.velocity

    @property
    def gait(self) -> c.GaitKind:
        return self.state.walk.gait

    @property
    def swinging(self) -> np.ndarray:
        return self.state.walk.swinging

    @property
    def reach_state(self) -> Reach | None:
        return self.state.reach

    @property
    def motion(self) -> Motion | None:
        return self.state.motion

    @motion.setter
    def motion(self, motion: Motion | None) -> None:
        self.state.motion = motion

    def _neutral(self, pose: str | None = None) -> FloatArray:
        return self.geometry.neutral(pose or self.state.pose.name)

    def _to_body(self, ground_points: FloatArray) -> FloatArray:
        return self.state.to_body(ground_points)

    def _standing(self) -> bool:
        return self.modes.standing(self.state)

    # ----- jobs ------------------------------------------------------------------------------------------------

    def prepare(self, source: JobSource) -> GaitJob:
        script = read_program(source, c.Script)
        pose = RESTING
        gait = self.o.gait
        starts, t = [], 0.0
        for i, step in enumerate(script.steps):
            try:
                if step.pose is not None:
                    pose = self.stability.check_pose(step.pose)
                elif step.walk is not None or step.move is not None:
                    command = step.walk or step.move
                    assert command is not None
                    gait = command.gait or gait
                    self.stability.check_velocity(np.array(command.velocity()), gait, pose)
            except JobError as exc:
                raise JobError(f"step {i + 1}: {exc}", data={"step": i + 1, **exc.data}) from None
            starts.append(t)
            t += step.for_s
        return GaitJob(script.name or source.name, t, tuple(script.steps), tuple(starts), script.live)

    def begin(self, job: Job, position: FloatArray) -> None:
        assert isinstance(job, GaitJob)
        self._job = job
        self.clock = Clock()
        self.state = self._start(position, None, self.state.odometry)

    def rejoin(self, position: FloatArray) -> None:
        # The body keeps its pose; feet are taken from where the servos stopped and settle when the job runs again.
        # The script goes on from its current step; a live command is dropped (it was given before the fault).
        if self._job is None:
            return
        self.state = self._start(position, self.state, self.state.odometry)
        pose = self.state.pose
        self.state.body.target = np.array([pose.height_mm, pose.roll_rad, pose.pitch_rad])
        self.clock.step_index = -1

    def unload(self) -> None:
        self._job = None

    @property
    def job(self) -> GaitJob | None:
        return self._job

    def progress(self) -> tuple[float, float, float]:
        if self._job is None:
            return 0.0, 0.0, 0.0
        motion = self.state.motion
        moving = 1.0 if motion is Motion.FORWARD else -1.0 if motion is Motion.REVERSE else 0.0
        if self._live_now:
            done_s = self._job.duration_s + self.clock.live_s
            return done_s, done_s, moving
        return self.clock.tau_s, self._job.duration_s, moving

    @property
    def _live_now(self) -> bool:
        return self._job is not None and self.clock.live(self._job)

    # ----- the tick --------------------------------------------------------------------------------------------

    def step(self, dt_s: float, motion: Motion, feedback: Feedback) -> StepResult:
        job = self._job
        if job is None:
            raise JobError("no job loaded")
        s = self.state
        s.motion = motion
        self.modes.take_up_gait(s)
        target = self.modes.gate(s, self._command(job, dt_s, motion) if s.walk.next_gait is None else np.zeros(3))
        v = self.walking.drive(s, target, dt_s)
        s.body.step(dt_s)
        self.walking.advance(s, dt_s, v, target)
        self.reaching.advance(s, dt_s, holding=motion is Motion.HOLD)
        s.sway.step(dt_s)
        angles = self.stability.solve(s)
        self.stability.watch_room(s, angles)
        self.stability.check(s)
        columns = self.geometry.columns
        previous = s.output[columns]
        s.output[columns] = angles
        velocity = np.zeros_like(s.output)
        velocity[columns] = (angles - previous) / dt_s
        return StepResult(position=s.output.copy(), velocity=velocity, finished=self._finished(job, motion, target))

    def _command(self, job: GaitJob, dt_s: float, motion: Motion) -> FloatArray:
        """This tick's velocity command, from the script or live control, advancing the script clock."""
        if motion is Motion.HOLD:
            return np.zeros(3)
        sign = -1.0 if motion is Motion.REVERSE else 1.0
        step, running = self.clock.advance(job, dt_s, sign)
        if step is not None:
            self.modes.apply(self.state, step)
        return sign * self.state.walk.command if running else np.zeros(3)

    def _finished(self, job: GaitJob, motion: Motion, target: FloatArray) -> bool:
        if not self.modes.settled(self.state) or np.any(target):
            return False
        if motion is Motion.HOLD:
            return True
        if motion is Motion.FORWARD:
            return not job.live and self.clock.tau_s >= job.duration_s
        return not self.clock.live(job) and self.clock.tau_s <= 0.0

    # ----- commands --------------------------------------------------------------------------------------------

    def _require_live(self) -> None:
        if self._job is None or not self._job.live:
            raise JobError("the robot is not under live control: load a gait script with live = true (for "
                           "example `tetherctl load examples/spider-live.toml`) and start it")
        if self.state.motion is None:
            raise JobError("the live job is loaded but not running: `tetherctl start` first")
        if self.state.motion is Motion.HOLD:
            raise JobError("the robot is paused or stopping: resume first")
        if not self._live_now:
            raise JobError("the gait script is still running its steps; live control follows them")

    async def _walk(self, params: c.WalkParams) -> c.VelocityReply:
        self._require_live()
        return self.walking.command(self.state, np.array(params.velocity()), params.gait)

    async def _move(self, params: c.MoveParams) -> c.VelocityReply:
        self._require_live()
        return self.walking.command(self.state, np.array(params.velocity()), params.gait)

    async def _pose(self, params: c.PoseParams) -> c.PoseReply:
        self._require_live()
        return self.modes.pose(self.state, params)

    async def _reach_method(self, params: c.ReachParams) -> c.ReachReply:
        self._require_live()
        return self.reaching.start(self.state, params)

    def methods(self) -> dict[str, PlannerMethod]:
        return {
            "walk": control(c.WalkParams, c.VelocityReply, "walk in a direction (forward, backward, left, right, "
                            "turn-left, turn-right) or stop walking", self._walk),
            "move": control(c.MoveParams, c.VelocityReply, "walk with a body velocity (vx, vy, yaw rate)", self._move),
            "reach": control(c.ReachParams, c.ReachReply, "move one foot to a point in the body frame; the others "
                             "hold", self._reach_method),
            "pose": control(c.PoseParams, c.PoseReply, "stand, sit or rest, with body height and tilt", self._pose),
        }

    # ----- status ----------------------------------------------------------------------------------------------

    def snapshot(self) -> dict[str, Any]:
        if self._job is None:
            return {}
        s = self.state
        solution = s.last_solution
        return {
            "live": self._live_now, "gait": s.walk.gait, "pose": s.pose.name,
            "height_mm": float(s.body.value[0]), "command": s.walk.command.tolist(),
            "velocity": s.walk.velocity.value.tolist(), "phase": s.walk.phase,
            "swinging": [self.legs[i] for i in np.flatnonzero(s.walk.swinging)],
            "reaching": self.legs[s.reach.leg] if s.reach else None,
            "stability_margin_mm": s.margin_mm, "cramped": s.cramped,
            "ik_error_mm": float(solution.error_mm.max()) if solution else None,
        }

    def topics(self) -> dict[str, Callable[[], dict[str, Any]]]:
        return {"feet": self._feet_sample}

    def _feet_sample(self) -> dict[str, Any]:
        s = self.state
        return {"legs": self.legs, "ground_mm": s.feet.tolist(), "body_mm": s.to_body(s.feet).tolist(),
                "swinging": s.walk.swinging.tolist(), "sway_mm": s.sway.value.tolist(),
                "body_pose": dict(zip(("height_mm", "roll_rad", "pitch_rad"), s.body.value.tolist(), strict=True)),
                "odometry": dict(zip(("x_mm", "y_mm", "yaw_rad"), s.odometry.tolist(), strict=True))}
