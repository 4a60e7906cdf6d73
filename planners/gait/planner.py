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
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Any, Literal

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
from tether.planners.gait.config import GaitOptions, build_chains, check_axes, seed_angles
from tether.planners.gait.fabrik import forward_kinematics
from tether.planners.gait.gait import (
    Schedule,
    schedule,
    shift_into,
    stance_velocity,
    support_margin,
    swing_peak_accel,
    swing_point,
    touchdown,
)
from tether.planners.gait.ik import Solution, Solver
from tether.planners.gait.motion import PositionFollower, RateFollower, bump, min_jerk
from tether.planners.programs import read_program

#: A foot this far from its stand point (mm), or this high above the ground, steps to it when the robot settles.
SETTLE_MM = 1.0
#: A tick whose feet the legs miss by more than this (mm) is a fault: the plan asked for an unreachable pose.
MISS_MM = 1.0
#: A foot on the ground whose joint comes this close to a limit (rad) halts the body until it has stepped.
ROOM_RAD = 0.05
#: A creep lift waits until the body is this close (mm) to its shift (the aim follows the moving feet).
SHIFTED_MM = 0.5
#: Extra distance (mm) the body shifts beyond the stability margin before a lift.
SHIFT_EXTRA_MM = 3.0
#: How much larger than at the stand points a creep's body shift is allowed for when a command is checked.
SHIFT_ALLOWANCE = 1.3
#: Shortest reach move (s).
MIN_REACH_S = 0.3


@dataclass(frozen=True)
class GaitJob(Job):
    name: str
    duration_s: float
    steps: tuple[c.ScriptStep, ...]
    starts: tuple[float, ...]  # script time at which each step begins
    live: bool

    def summary(self) -> dict[str, Any]:
        return {"steps": len(self.steps), "live": self.live}


@dataclass
class Reach:
    leg: int
    stage: Literal["shift", "move", "hold", "return"]
    goal: FloatArray  # ground frame
    shift: FloatArray  # body shift that keeps the other three feet stable
    start: FloatArray | None = None
    t_s: float = 0.0
    duration_s: float = 0.0


@dataclass(frozen=True)
class BodyPose:
    name: str
    height_mm: float
    roll_rad: float
    pitch_rad: float


def tilt_matrix(roll: float, pitch: float) -> FloatArray:
    """Body orientation in the ground frame: roll about x, then pitch about y."""
    cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
    return np.array([[cp, sr * sp, cr * sp], [0.0, cr, -sr], [-sp, sr * cp, cr * cp]])


class GaitPlanner(Planner):
    Options = GaitOptions
    sway: PositionFollower
    body: PositionFollower
    gait: c.GaitKind

    @classmethod
    def check_axes(cls, options: BaseModel, axes: AxisSpec) -> list[tuple[str, str]]:
        assert isinstance(options, GaitOptions)
        return check_axes(options, axes)

    def __init__(self, options: BaseModel, axes: AxisSpec) -> None:
        super().__init__(options, axes)
        assert isinstance(options, GaitOptions)
        self.o = options
        self.legs = list(options.legs)
        self.chains = build_chains(options)
        self.seed = seed_angles(options)
        self.ik = Solver(self.chains, iterations=options.iterations, tolerance_mm=options.tolerance_mm)
        self.columns = np.array([[axes.index(f"{leg}.{j.name}") for j in options.joints_of(leg)]
                                 for leg in self.legs])
        mounts = self.chains.root
        self.ccw = np.argsort(np.arctan2(mounts[:, 1], mounts[:, 0]))  # support polygons run anticlockwise
        self.schedules = {"creep": schedule("creep", options.creep, mounts),
                          "trot": schedule("trot", options.trot, mounts)}
        self._job: GaitJob | None = None
        # Where the ground frame is in the world (x, y in mm, heading in rad), integrated from the body velocity,
        # so a viewer can draw the robot crossing the floor. It carries over from job to job, as the robot does.
        self.odometry = np.zeros(3)
        self._reset(axes.home.copy(), BodyPose("rest", 0.0, 0.0, 0.0), fresh=True)

    # ----- state -----------------------------------------------------------------------------------------------

    def _reset(self, position: FloatArray, pose: BodyPose, *, fresh: bool) -> None:
        """Start from joint ``position``: every foot where it is, counted on the ground, the body at rest."""
        o = self.o
        self.output = position.copy()
        self.angles = position[self.columns].copy()
        feet = forward_kinematics(self.chains, self.angles)[:, -1]
        if fresh:  # the lowest foot is on the ground; the robot counts as resting until a pose says otherwise
            pose = BodyPose("rest", max(float(-feet[:, 2].min()), 1.0), 0.0, 0.0)
            sway, body = np.zeros(2), np.array([pose.height_mm, 0.0, 0.0])
        else:  # the body is where it stopped
            sway, body = self.sway.value.copy(), self.body.value.copy()
        self.pose = pose
        self.body = PositionFollower(body,
                                     np.array([o.body_speed_mm_s, o.tilt_speed_rad_s, o.tilt_speed_rad_s]),
                                     np.array([o.body_accel_mm_s2, 5 * o.tilt_speed_rad_s, 5 * o.tilt_speed_rad_s]))
        self.sway = PositionFollower(sway, np.full(2, o.body_speed_mm_s), np.full(2, o.body_accel_mm_s2))
        self.velocity = RateFollower(np.array([o.accel_mm_s2, o.accel_mm_s2, o.yaw_accel_rad_s2]), [[0, 1], [2]])
        self.feet = self._to_ground(feet)
        self.feet[:, 2] = np.maximum(self.feet[:, 2], 0.0)
        self.command = np.zeros(3)
        self.applied = np.zeros(3)
        self.ramp_to = np.zeros(3)
        self.gait = o.gait
        self.next_gait: c.GaitKind | None = None  # a new gait, taken up once the robot stands settled
        self.phase = 0.0
        self.swinging = np.zeros(len(self.legs), dtype=bool)
        self.ghost = np.zeros((len(self.legs), 2))
        self.land = np.zeros((len(self.legs), 2))
        self.lift_z = np.zeros(len(self.legs))
        self.shift_for = -1
        self.reach_state: Reach | None = None
        self.motion: Motion | None = None
        self.margin_mm: float | None = None
        self.cramped: list[str] = []
        self.last_solution: Solution | None = None

    def _neutral(self, pose: str | None = None) -> FloatArray:
        """Stand points (L, 3) of the feet in the ground frame for a pose's footprint."""
        out = self.o.poses.get(pose or self.pose.name, self.o.poses["stand"]).foot_out_mm
        yaw = np.array([self.o.legs[leg].mount_yaw_rad for leg in self.legs])
        root = self.chains.root
        return np.column_stack([root[:, 0] + out * np.cos(yaw), root[:, 1] + out * np.sin(yaw), np.zeros(len(yaw))])

    def _body(self) -> tuple[FloatArray, FloatArray]:
        """The body frame's origin and orientation in the ground frame, as they are this tick."""
        h, roll, pitch = self.body.value
        return np.array([self.sway.value[0], self.sway.value[1], h]), tilt_matrix(roll, pitch)

    def _to_ground(self, body_points: FloatArray) -> FloatArray:
        origin, rot = self._body()
        return np.asarray(body_points @ rot.T + origin)

    def _to_body(self, ground_points: FloatArray, origin: FloatArray | None = None,
                 rot: FloatArray | None = None) -> FloatArray:
        if origin is None or rot is None:
            origin, rot = self._body()
        return np.asarray((ground_points - origin) @ rot)

    # ----- jobs ------------------------------------------------------------------------------------------------

    def prepare(self, source: JobSource) -> GaitJob:
        script = read_program(source, c.Script)
        pose = BodyPose("rest", 0.0, 0.0, 0.0)  # as a job begins: walking needs a stand step first
        gait = self.o.gait
        starts, t = [], 0.0
        for i, step in enumerate(script.steps):
            try:
                if step.pose is not None:
                    pose = self._check_pose(step.pose)
                elif step.walk is not None or step.move is not None:
                    command = step.walk or step.move
                    assert command is not None
                    gait = command.gait or gait
                    self._check_velocity(np.array(command.velocity()), gait, pose)
            except JobError as exc:
                raise JobError(f"step {i + 1}: {exc}", data={"step": i + 1, **exc.data}) from None
            starts.append(t)
            t += step.for_s
        return GaitJob(script.name or source.name, t, tuple(script.steps), tuple(starts), script.live)

    def begin(self, job: Job, position: FloatArray) -> None:
        assert isinstance(job, GaitJob)
        self._job = job
        self.tau_s = 0.0
        self.step_index = -1
        self.live_s = 0.0
        self._reset(position, BodyPose("rest", 0.0, 0.0, 0.0), fresh=True)

    def rejoin(self, position: FloatArray) -> None:
        # The body keeps its pose; feet are taken from where the servos stopped and settle when the job runs again.
        # The script goes on from its current step; a live command is dropped (it was given before the fault).
        if self._job is None:
            return
        self._reset(position, self.pose, fresh=False)
        self.body.target = np.array([self.pose.height_mm, self.pose.roll_rad, self.pose.pitch_rad])
        self.step_index = -1

    def unload(self) -> None:
        self._job = None

    @property
    def job(self) -> GaitJob | None:
        return self._job

    def progress(self) -> tuple[float, float, float]:
        if self._job is None:
            return 0.0, 0.0, 0.0
        moving = 1.0 if self.motion is Motion.FORWARD else -1.0 if self.motion is Motion.REVERSE else 0.0
        if self._live_now:
            return self._job.duration_s + self.live_s, self._job.duration_s + self.live_s, moving
        return self.tau_s, self._job.duration_s, moving

    @property
    def _live_now(self) -> bool:
        return self._job is not None and self._job.live and self.tau_s >= self._job.duration_s

    # ----- the tick --------------------------------------------------------------------------------------------

    def step(self, dt_s: float, motion: Motion, feedback: Feedback) -> StepResult:
        if self._job is None:
            raise JobError("no job loaded")
        self.motion = motion
        # Another gait's schedule would read a swing in progress (or the creep's body shift) as its own: a new gait
        # starts from a settled stand, and the walk (and a script's clock) waits for it.
        if self.next_gait is not None and self._settled():
            self.gait, self.next_gait = self.next_gait, None
        target = self._script_or_live(dt_s, motion) if self.next_gait is None else np.zeros(3)
        if self.next_gait is not None:
            target = np.zeros(3)
        if np.any(target) and not np.array_equal(target, self.applied) and not (
                self.velocity.at_rest and self._standing()):
            # A new walking velocity starts from a stand: the body risen, the feet settled on their stand points,
            # where the command was checked. Going straight from one stride pattern to another could carry a
            # foot out of reach.
            target = np.zeros(3)
        if self._schedule.kind == "creep" and self.swinging.any():
            # A new velocity (a stop's zero too) waits for the swinging foot to land: the body must stay over the
            # support triangle it shifted onto for this swing, which was planned for the velocity in force.
            target = self.applied
        self.applied = target
        if self.cramped:
            target = np.zeros(3)  # a foot on the ground nears a joint limit: let it step before walking on
        if not np.array_equal(target, self.ramp_to):
            self._plan_ramp(target)
        v = self.velocity.step(target, dt_s)
        self._advance_odometry(v, dt_s)
        self.body.step(dt_s)
        self._gait(dt_s, v, target)
        self._reach(dt_s, holding=motion is Motion.HOLD)
        self.sway.step(dt_s)
        angles = self._solve()
        self._watch_room(angles)
        self._check_stability()
        previous = self.output[self.columns]
        self.output[self.columns] = angles
        velocity = np.zeros_like(self.output)
        velocity[self.columns] = (angles - previous) / dt_s
        return StepResult(position=self.output.copy(), velocity=velocity,
                          finished=self._finished(motion, target))

    def _advance_odometry(self, v: FloatArray, dt_s: float) -> None:
        # The ground frame moves with the body velocity (feet on the ground move with -v - w x p in it); midpoint
        # heading, so a turn's arc is followed to second order.
        heading = self.odometry[2] + 0.5 * v[2] * dt_s
        cos, sin = math.cos(heading), math.sin(heading)
        self.odometry += dt_s * np.array([cos * v[0] - sin * v[1], sin * v[0] + cos * v[1], v[2]])

    def _script_or_live(self, dt_s: float, motion: Motion) -> FloatArray:
        """This tick's velocity command, advancing the script clock."""
        job = self._job
        assert job is not None
        if motion is Motion.HOLD:
            return np.zeros(3)
        sign = -1.0 if motion is Motion.REVERSE else 1.0
        if self._live_now:
            self.live_s += dt_s
            return sign * self.command
        self.tau_s = min(max(self.tau_s + sign * dt_s, 0.0), job.duration_s)
        index = bisect.bisect_right(job.starts, self.tau_s) - 1
        at_end = self.tau_s >= job.duration_s if sign > 0 else self.tau_s <= 0.0
        if at_end and not self._live_now:
            return np.zeros(3)
        if index != self.step_index and 0 <= index < len(job.steps):
            self.step_index = index
            self._apply(job.steps[index])
        return sign * self.command

    def _apply(self, step: c.ScriptStep) -> None:
        if step.pose is not None:
            self._set_pose(self._check_pose(step.pose))
            self.command = np.zeros(3)
        else:
            command = step.walk or step.move
            assert command is not None
            if command.gait is not None and command.gait != self.gait:
                self.next_gait = command.gait
            self.command = np.array(command.velocity())

    def _plan_ramp(self, target: FloatArray) -> None:
        """Change speed over a whole gait cycle at least (within the acceleration limits): each foot steps once
        on the way, so none is carried further from its stand point than a stride at the new speed allows."""
        self.ramp_to = target.copy()
        o, cycle = self.o, self._schedule.params.cycle_s
        change = target - self.velocity.value
        planar = max(float(np.hypot(change[0], change[1])) / cycle, 1e-9)
        yaw = max(abs(float(change[2])) / cycle, 1e-12)
        self.velocity.accel = np.array([min(o.accel_mm_s2, planar), min(o.accel_mm_s2, planar),
                                        min(o.yaw_accel_rad_s2, yaw)])

    def _finished(self, motion: Motion, target: FloatArray) -> bool:
        if not self._settled() or np.any(target):
            return False
        if motion is Motion.HOLD:
            return True
        job = self._job
        assert job is not None
        if motion is Motion.FORWARD:
            return not job.live and self.tau_s >= job.duration_s
        return not self._live_now and self.tau_s <= 0.0

    def _needs_step(self) -> np.ndarray:
        off = np.linalg.norm(self.feet[:, :2] - self._neutral()[:, :2], axis=1) > SETTLE_MM
        return np.asarray((off | (self.feet[:, 2] > SETTLE_MM)) & ~self.swinging)

    def _standing(self) -> bool:
        """Every foot on its stand point, the body at its pose, nothing swinging."""
        return (not self.swinging.any() and self.reach_state is None and not self._needs_step().any()
                and self.body.arrived)

    def _settled(self) -> bool:
        return self.velocity.at_rest and self._standing() and self.sway.arrived

    @property
    def _schedule(self) -> Schedule:
        return self.schedules[self.gait]

    def _gait(self, dt_s: float, v: FloatArray, target: FloatArray) -> None:
        sched = self._schedule
        walking = bool(np.any(v) or np.any(target))
        reaching = self.reach_state is not None
        stance = ~self.swinging
        if reaching:
            assert self.reach_state is not None
            stance[self.reach_state.leg] = self.reach_state.stage == "shift"
        self.feet[stance, :2] += stance_velocity(self.feet[stance], v) * dt_s
        self.ghost[self.swinging] += stance_velocity(self.ghost[self.swinging], v) * dt_s
        # Standing still, the feet settle once the body has reached its height and tilt (one thing at a time keeps
        # every joint within its limits).
        needs = self._needs_step() & (walking or self.body.arrived)
        if reaching or not (walking or needs.any() or self.swinging.any()):
            if not reaching:
                self.sway.target = np.zeros(2)
                self.shift_for = -1
            return
        lifting = needs | walking
        if sched.kind == "creep":
            self._plan_shift(sched, v, target, lifting)
        new_phase = (self.phase + dt_s / sched.params.cycle_s) % 1.0
        before, after = sched.window(self.phase), sched.window(new_phase)
        lift = (after >= 0.0) & (before < 0.0) & lifting
        if sched.kind == "creep" and lift.any() and np.max(np.abs(self.sway.target - self.sway.value)) > SHIFTED_MM:
            return  # the body is still shifting over the support triangle: the lift waits (so does the clock)
        self.phase = new_phase
        # Swing progress without wrapping: a swing that ended inside this tick lands, and its foot has been on
        # the ground for the rest of the tick.
        into = ((new_phase - sched.start) % 1.0) / sched.length
        landing = self.swinging & (into >= 1.0)
        self._swing_feet(v, np.minimum(into, 1.0), self.swinging)
        if landing.any():
            late_s = (into[landing] - 1.0) * sched.length * sched.params.cycle_s
            self.feet[landing, :2] += stance_velocity(self.feet[landing], v) * late_s[:, None]
            self.feet[landing, 2] = 0.0
            self.swinging &= ~landing
        if lift.any():
            self.swinging |= lift
            self.ghost[lift] = self.feet[lift, :2]
            self.lift_z[lift] = self.feet[lift, 2]
            # The landing point is fixed at lift-off, for the velocity the body will have by then: one that moved
            # with the velocity ramp would drag the foot at the end of its swing.
            swing_s = sched.length * sched.params.cycle_s
            expected = self.velocity.value + self.velocity.limited(target - self.velocity.value, swing_s)
            self.land[lift] = touchdown(self._neutral()[lift], expected, sched.stance_s)
            self._swing_feet(v, after, lift)

    def _swing_feet(self, v: FloatArray, u: FloatArray, legs: np.ndarray) -> None:
        if not legs.any():
            return
        sched = self._schedule
        land = self.land[legs]
        ghost = self.ghost[legs]
        left_s = (1.0 - u[legs]) * sched.length * sched.params.cycle_s
        predicted = ghost + stance_velocity(ghost, v) * left_s[:, None]
        self.feet[legs] = swing_point(ghost, land - predicted, self.lift_z[legs], sched.params.step_height_mm,
                                      u[legs])

    def _plan_shift(self, sched: Schedule, v: FloatArray, target: FloatArray, lifting: np.ndarray) -> None:
        """Creep: aim the body over the support triangle of the next leg to swing, before it lifts. Until the lift
        the aim follows the feet and the velocity the body is ramping to; during the swing it holds."""
        swinging = np.flatnonzero(self.swinging)
        if swinging.size or not lifting.any():
            return
        leg = sched.next_swing(self.phase)
        if not lifting[leg]:
            return
        cycle = sched.params.cycle_s
        until_s = ((sched.start[leg] - self.phase) % 1.0) * cycle
        v = v + self.velocity.limited(target - v, until_s)
        support = np.array([i for i in self.ccw if i != leg])
        mid_s = until_s + sched.length * cycle / 2
        predicted = self.feet[support, :2] + stance_velocity(self.feet[support], v) * mid_s
        travel = float(np.max(np.linalg.norm(stance_velocity(self.feet[support], v), axis=1)))
        need = self.o.stability_margin_mm + SHIFT_EXTRA_MM + travel * sched.length * cycle / 2
        shift = shift_into(predicted, np.array(self.o.com_mm), need)
        if shift is None:
            raise JobError(f"{self.legs[leg]}: cannot lift it: the other feet's support triangle leaves less than "
                           f"{need:.0f} mm around the centre of mass", data={"leg": self.legs[leg]})
        if leg == self.shift_for:  # the same shift, retargeted: keep the speed it was planned with
            self.sway.target = shift
        else:
            self.shift_for = leg
            self._aim_sway(shift, max(until_s, 0.5 * sched.shift * cycle))

    def _aim_sway(self, shift: FloatArray, within_s: float) -> None:
        """Move the body shift to ``shift``, fast enough to arrive within ``within_s``."""
        distance = float(np.max(np.abs(shift - self.sway.value)))
        o = self.o
        self.sway.speed = np.full(2, max(o.body_speed_mm_s, 2.2 * distance / within_s))
        self.sway.accel = np.full(2, max(o.body_accel_mm_s2, 4.4 * distance / within_s**2))
        self.sway.target = shift

    def _reach(self, dt_s: float, *, holding: bool) -> None:
        r = self.reach_state
        if r is None:
            return
        if holding and r.stage != "return":
            self._return_reach()
        if r.stage == "shift":
            if not self.sway.arrived:
                return
            r.stage, r.start, r.t_s = "move", self.feet[r.leg].copy(), 0.0
            r.duration_s = self._reach_time(r.goal - r.start)
        if r.stage in ("move", "return"):
            assert r.start is not None
            r.t_s += dt_s
            u = min(r.t_s / r.duration_s, 1.0)
            grounded = r.start[2] <= SETTLE_MM and r.goal[2] <= SETTLE_MM
            point = r.start + (r.goal - r.start) * float(min_jerk(u))
            point[2] += self._schedule.params.step_height_mm * float(bump(u)) if grounded else 0.0
            self.feet[r.leg] = point
            if u >= 1.0:
                if r.stage == "return":
                    self.feet[r.leg, 2] = 0.0
                    self.reach_state = None
                    self.sway.target = np.zeros(2)
                else:
                    r.stage = "hold"

    def _reach_time(self, delta: FloatArray) -> float:
        return max(MIN_REACH_S, 1.875 * float(np.linalg.norm(delta)) / self.o.body_speed_mm_s)

    def _return_reach(self) -> None:
        r = self.reach_state
        if r is None or r.stage == "return":
            return
        if r.stage == "shift":  # never lifted
            self.reach_state = None
            self.sway.target = np.zeros(2)
            return
        r.stage, r.start, r.t_s = "return", self.feet[r.leg].copy(), 0.0
        r.goal = self._neutral()[r.leg]
        r.duration_s = self._reach_time(r.goal - r.start)

    def _solve(self) -> FloatArray:
        targets = self._to_body(self.feet)
        solution = self.ik.solve(targets, self.angles)
        self.last_solution = solution
        worst = int(np.argmax(solution.error_mm))
        if solution.error_mm[worst] > MISS_MM:
            raise JobError(f"{self.legs[worst]}: foot target out of reach by {solution.error_mm[worst]:.1f} mm "
                           f"({self._why(solution.angles[worst], worst)})", data={"leg": self.legs[worst]})
        self.angles = solution.angles
        return solution.angles

    def _watch_room(self, angles: FloatArray) -> None:
        """Note the feet on the ground whose joints come near a limit (a change of command can carry a stance
        foot past where either command alone would take it); the body slows to a halt until they have stepped."""
        room = np.minimum(angles - self.chains.lower, self.chains.upper - angles).min(axis=1)
        down = np.zeros(len(self.legs), dtype=bool)
        down[self._support()] = True
        tight = down & (room < ROOM_RAD)
        self.cramped = [self.legs[i] for i in np.flatnonzero(tight)] or [
            leg for leg in self.cramped if down[self.legs.index(leg)] and room[self.legs.index(leg)] < 2 * ROOM_RAD]

    def _support(self) -> np.ndarray:
        """Legs bearing weight, anticlockwise."""
        down = ~self.swinging
        r = self.reach_state
        if r is not None and r.stage != "shift":
            down[r.leg] = False
        return np.array([i for i in self.ccw if down[i]], dtype=int)

    def _check_stability(self) -> None:
        support = self._support()
        if len(support) < 3:  # trot on two feet: dynamically balanced, not statically
            self.margin_mm = None
            return
        com = self.sway.value + np.array(self.o.com_mm)
        self.margin_mm = support_margin(self.feet[support, :2], com)
        if self.margin_mm < self.o.stability_margin_mm - 1e-6:
            names = [self.legs[i] for i in support]
            raise JobError(f"static stability lost: the centre of mass is {self.margin_mm:.1f} mm inside the support "
                           f"polygon of {', '.join(names)} (the margin is {self.o.stability_margin_mm:g} mm)",
                           data={"legs": names})

    # ----- checks shared by commands and scripts ---------------------------------------------------------------

    def _why(self, angles: FloatArray, leg: int) -> str:
        """Why a leg misses its target: the joint stopped at its limit, or the target beyond the leg's length."""
        joints = self.o.joints_of(self.legs[leg])
        for j, joint in enumerate(joints):
            for bound, name in ((joint.min_rad, "min"), (joint.max_rad, "max")):
                if abs(angles[j] - bound) < 1e-9:
                    return f"{self.legs[leg]}.{joint.name} at its {name} {bound:g} rad"
        return "beyond the leg's reach"

    def _check_reachable(self, body_targets: FloatArray, what: list[str]) -> None:
        """Refuse when any of ``body_targets`` (K*L, 3: K batches of all legs) is out of reach."""
        batches = len(body_targets) // len(self.legs)
        solver = self.ik if batches == 1 else Solver(self.chains.take(np.tile(np.arange(len(self.legs)), batches)),
                                                     iterations=self.o.iterations, tolerance_mm=self.o.tolerance_mm)
        solution = solver.solve(body_targets, np.tile(self.seed, (batches, 1)))
        bad = np.flatnonzero(solution.error_mm > MISS_MM)
        if bad.size:
            k = int(bad[0])
            leg = k % len(self.legs)
            point = ", ".join(f"{x:.1f}" for x in body_targets[k])
            raise JobError(f"{self.legs[leg]}: cannot reach {what[k // len(self.legs)]} ({point}) mm: "
                           f"{solution.error_mm[k]:.1f} mm short, {self._why(solution.angles[k], leg)}",
                           data={"leg": self.legs[leg], "reason": "unreachable"})

    def _check_pose(self, p: c.PoseParams) -> BodyPose:
        o = self.o
        if p.name not in o.poses:
            raise JobError(f"no pose {p.name!r} in the settings (poses: {', '.join(o.poses)})")
        for name, value in (("roll_rad", p.roll_rad), ("pitch_rad", p.pitch_rad)):
            if abs(value) > o.max_tilt_rad:
                raise JobError(f"{name} {value:g} is beyond max_tilt_rad {o.max_tilt_rad:g}", data={"field": name})
        pose = BodyPose(p.name, p.height_mm or o.poses[p.name].height_mm, p.roll_rad, p.pitch_rad)
        origin = np.array([0.0, 0.0, pose.height_mm])
        self._check_reachable(self._to_body(self._neutral(p.name), origin, tilt_matrix(p.roll_rad, p.pitch_rad)),
                              [f"its {p.name} point"])
        return pose

    def _check_velocity(self, v: FloatArray, gait: str, pose: BodyPose) -> float:
        """Refuse a body velocity the gait cannot walk in ``pose``; returns the longest stance travel (mm)."""
        if not np.any(v):
            return 0.0
        if pose.name != "stand":
            raise JobError(f"walking needs the stand pose (the robot is in {pose.name}): `pose stand` first")
        sched = self.schedules[gait]
        neutral = self._neutral("stand")
        travel = np.linalg.norm(stance_velocity(neutral, v), axis=1) * sched.stance_s
        worst = int(np.argmax(travel))
        if travel[worst] > sched.params.step_length_mm:
            raise JobError(f"{self.legs[worst]}: this velocity needs a {travel[worst]:.0f} mm stride, more than "
                           f"{gait}.step_length_mm {sched.params.step_length_mm:g}; go slower",
                           data={"leg": self.legs[worst], "reason": "stride"})
        swing_s = sched.length * sched.params.cycle_s
        accel = swing_peak_accel(float(travel[worst]), sched.params.step_height_mm, swing_s)
        if accel > self.o.swing_accel_mm_s2:
            raise JobError(f"{self.legs[worst]}: a {travel[worst]:.0f} mm step in {swing_s:.2f} s accelerates the "
                           f"foot at {accel:.0f} mm/s^2, more than swing_accel_mm_s2 {self.o.swing_accel_mm_s2:g}; "
                           "go slower",
                           data={"leg": self.legs[worst], "reason": "acceleration"})
        land = np.column_stack([touchdown(neutral, v, sched.stance_s), np.zeros(len(self.legs))])
        lift = 2 * neutral - land
        apex = neutral + np.array([0.0, 0.0, sched.params.step_height_mm])
        rot = tilt_matrix(pose.roll_rad, pose.pitch_rad)
        shifts = self._gait_shifts(sched, neutral, v)
        # Feet on the ground while the body shifts for any swing; the top of a step with the body shifted for that
        # leg's own swing.
        points, what = [], []
        for shift in shifts.values():
            origin = np.array([shift[0], shift[1], pose.height_mm])
            points.append(self._to_body(np.concatenate([land, lift]), origin, rot))
            what += ["its touch-down point", "its lift-off point"]
        own = np.array([shifts.get(leg, np.zeros(2)) for leg in range(len(self.legs))])
        points.append((apex - np.column_stack([own, np.full(len(own), pose.height_mm)])) @ rot)
        what.append("the top of its step")
        self._check_reachable(np.concatenate(points), what)
        return float(travel[worst])

    def _gait_shifts(self, sched: Schedule, neutral: FloatArray, v: FloatArray) -> dict[int, FloatArray]:
        """The body shift a gait makes for each leg's swing around the stand points (creep; none for trot)."""
        if sched.kind != "creep":
            return {-1: np.zeros(2)}
        swing_s = sched.length * sched.params.cycle_s
        travel = float(np.max(np.linalg.norm(stance_velocity(neutral, v), axis=1)))
        need = self.o.stability_margin_mm + SHIFT_EXTRA_MM + travel * swing_s / 2
        shifts = {}
        for leg in sched.order:
            support = np.array([i for i in self.ccw if i != leg])
            shift = shift_into(neutral[support, :2], np.array(self.o.com_mm), need)
            if shift is None:
                raise JobError(f"{self.legs[leg]}: cannot lift it: the other feet's support triangle leaves less than "
                               f"{need:.0f} mm around the centre of mass", data={"leg": self.legs[leg],
                                                                                  "reason": "unstable"})
            # Walking spreads the support feet along their strides, which asks for more shift than the stand points.
            shifts[leg] = SHIFT_ALLOWANCE * shift
        return shifts

    # ----- commands --------------------------------------------------------------------------------------------

    def _require_live(self) -> None:
        if self._job is None or not self._job.live:
            raise JobError("the robot is not under live control: load a gait script with live = true (for "
                           "example `tetherctl load examples/spider-live.toml`) and start it")
        if self.motion is None:
            raise JobError("the live job is loaded but not running: `tetherctl start` first")
        if self.motion is Motion.HOLD:
            raise JobError("the robot is paused or stopping: resume first")
        if not self._live_now:
            raise JobError("the gait script is still running its steps; live control follows them")

    def _set_velocity(self, v: FloatArray, gait: c.GaitKind | None) -> c.VelocityReply:
        self._require_live()
        if self.reach_state is not None and np.any(v):
            raise JobError(f"{self.legs[self.reach_state.leg]} is reaching: `pose stand` puts the foot back first",
                           data={"leg": self.legs[self.reach_state.leg]})
        kind: c.GaitKind = gait or self.gait
        stride = self._check_velocity(v, kind, self.pose)
        # Another gait is taken up from a settled stand (``step``): the robot stops walking this one first.
        self.next_gait = kind if kind != self.gait else None
        self.command = v
        sched = self.schedules[kind]
        return c.VelocityReply(vx_mm_s=v[0], vy_mm_s=v[1], yaw_rad_s=v[2], gait=kind, cycle_s=sched.params.cycle_s,
                               stride_mm=stride)

    def _set_pose(self, pose: BodyPose) -> None:
        self.pose = pose
        self.body.target = np.array([pose.height_mm, pose.roll_rad, pose.pitch_rad])
        self._return_reach()

    async def _walk(self, params: BaseModel) -> BaseModel:
        assert isinstance(params, c.WalkParams)
        return self._set_velocity(np.array(params.velocity()), params.gait)

    async def _move(self, params: BaseModel) -> BaseModel:
        assert isinstance(params, c.MoveParams)
        return self._set_velocity(np.array(params.velocity()), params.gait)

    async def _pose(self, params: BaseModel) -> BaseModel:
        assert isinstance(params, c.PoseParams)
        self._require_live()
        if np.any(self.command) and params.name != "stand":
            raise JobError(f"the robot is walking: `walk stop` before {params.name}")
        pose = self._check_pose(params)
        self._set_pose(pose)
        return c.PoseReply(name=pose.name, height_mm=pose.height_mm, roll_rad=pose.roll_rad,
                           pitch_rad=pose.pitch_rad)

    async def _reach_method(self, params: BaseModel) -> BaseModel:
        assert isinstance(params, c.ReachParams)
        self._require_live()
        if params.leg not in self.legs:
            raise JobError(f"no leg {params.leg!r} (legs: {', '.join(self.legs)})", data={"field": "leg"})
        leg = self.legs.index(params.leg)
        current = self.reach_state
        if current is not None and current.leg != leg:
            raise JobError(f"{self.legs[current.leg]} is reaching: `pose stand` puts it back first",
                           data={"leg": self.legs[current.leg]})
        if np.any(self.command) or not self.velocity.at_rest or self.swinging.any():
            raise JobError("the robot is walking: `walk stop` first", data={"leg": params.leg})
        target = np.array([params.x_mm, params.y_mm, params.z_mm])
        solution = self._reach_solution(leg, target)
        origin, rot = self._body()
        shift = current.shift if current is not None else self._reach_shift(leg)
        goal = target @ rot.T + np.array([shift[0], shift[1], origin[2]])
        if goal[2] < -SETTLE_MM:
            raise JobError(f"{params.leg}: the point is {-goal[2]:.0f} mm below the ground",
                           data={"leg": params.leg, "reason": "below the ground"})
        others = self._to_body(self.feet, np.array([shift[0], shift[1], origin[2]]), rot)
        others[leg] = target
        self._check_reachable(others, ["its foot after the body shift"])
        if current is not None and current.stage in ("move", "hold"):
            current.stage, current.start, current.t_s, current.goal = "move", self.feet[leg].copy(), 0.0, goal
            current.duration_s = self._reach_time(goal - current.start)
        else:
            self.reach_state = Reach(leg, "shift", goal, shift)
            self._aim_sway(shift, 2 * MIN_REACH_S)
        return c.ReachReply(leg=params.leg, angles_rad=solution.angles[leg].tolist(),
                            error_mm=float(solution.error_mm[leg]))

    def _reach_solution(self, leg: int, target: FloatArray) -> Solution:
        targets = self._to_body(self.feet)
        targets[leg] = target
        solution = self.ik.solve(targets, self.angles)
        if solution.error_mm[leg] > MISS_MM:
            raise JobError(f"{self.legs[leg]}: cannot reach ({target[0]:.1f}, {target[1]:.1f}, {target[2]:.1f}) mm: "
                           f"{solution.error_mm[leg]:.1f} mm short, {self._why(solution.angles[leg], leg)}",
                           data={"leg": self.legs[leg], "reason": "unreachable"})
        return solution

    def _reach_shift(self, leg: int) -> FloatArray:
        support = np.array([i for i in self.ccw if i != leg])
        need = self.o.stability_margin_mm + SHIFT_EXTRA_MM
        shift = shift_into(self.feet[support, :2], np.array(self.o.com_mm), need)
        if shift is None:
            raise JobError(f"{self.legs[leg]}: cannot lift it: the other feet leave less than {need:.0f} mm around "
                           f"the centre of mass", data={"leg": self.legs[leg], "reason": "unstable"})
        return shift

    def methods(self) -> dict[str, PlannerMethod]:
        def method(params: type[BaseModel], result: type[BaseModel], summary: str,
                   handler: Callable[[BaseModel], Awaitable[BaseModel]]) -> PlannerMethod:
            return PlannerMethod(params, result, "control", summary, handler)

        return {
            "walk": method(c.WalkParams, c.VelocityReply, "walk in a direction (forward, backward, left, right, "
                           "turn-left, turn-right) or stop walking", self._walk),
            "move": method(c.MoveParams, c.VelocityReply, "walk with a body velocity (vx, vy, yaw rate)", self._move),
            "reach": method(c.ReachParams, c.ReachReply, "move one foot to a point in the body frame; the others hold",
                            self._reach_method),
            "pose": method(c.PoseParams, c.PoseReply, "stand, sit or rest, with body height and tilt", self._pose),
        }

    # ----- status ----------------------------------------------------------------------------------------------

    def snapshot(self) -> dict[str, Any]:
        if self._job is None:
            return {}
        solution = self.last_solution
        return {
            "live": self._live_now, "gait": self.gait, "pose": self.pose.name,
            "height_mm": float(self.body.value[0]), "command": self.command.tolist(),
            "velocity": self.velocity.value.tolist(), "phase": self.phase,
            "swinging": [self.legs[i] for i in np.flatnonzero(self.swinging)],
            "reaching": self.legs[self.reach_state.leg] if self.reach_state else None,
            "stability_margin_mm": self.margin_mm, "cramped": self.cramped,
            "ik_error_mm": float(solution.error_mm.max()) if solution else None,
        }

    def topics(self) -> dict[str, Callable[[], dict[str, Any]]]:
        return {"feet": self._feet_sample}

    def _feet_sample(self) -> dict[str, Any]:
        return {"legs": self.legs, "ground_mm": self.feet.tolist(), "body_mm": self._to_body(self.feet).tolist(),
                "swinging": self.swinging.tolist(), "sway_mm": self.sway.value.tolist(),
                "body_pose": dict(zip(("height_mm", "roll_rad", "pitch_rad"), self.body.value.tolist(), strict=True)),
                "odometry": dict(zip(("x_mm", "y_mm", "yaw_rad"), self.odometry.tolist(), strict=True))}

