"""The ``lidar`` planner: the thesis's scanning head (section 4.1) turning a beam through a scene.

The head turns at a set angular speed (the thesis: 3 degrees a frame, 75 °/s at 25 frames a second) and a beam of
a set range (700 cm) is cast every ``beam_step_deg`` of head angle. The beams lie on a fixed grid of angles, so
the scan is the same at any loop rate and any speed: each tick casts, as one vectorized fan, every beam the head
swept during that tick (one at the thesis's rate, several when the head sweeps more than a step per tick). Each
beam gives the thesis's collision parameters: the point, the distance, the object's name and the time; a beam
that hits nothing is a miss (``hit`` false, object -1, its end point and length as the beam's).

A scan session is a job: ``load`` a session file (``revolutions = 3``), ``start`` spins the head up, scans and
slows it to rest at the end angle. Pause and stop slow the head to rest within its acceleration limit; reverse
turns it back toward the session's start angle (still scanning). Range and speed change live (``lidar.set``)
from the next tick; the head ramps to a new speed within its acceleration limit. The head angle is the setpoint of
the ``head_axis`` (a continuous axis), for a real rotating head. Topics: ``scan`` (the latest revolution, like a
LaserScan: a miss has no range, null in JSON, never range_max); the ``lidar.scan`` method returns the beams of
the session for plotting.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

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
from tether.planners.programs import read_program
from tether.planners.ramp import approach_phases, duration, rest_to_rest_s, speed_phases, state_at
from tether.planners.scan import BeamLog, beams_crossed
from tether.planners.scene import directions_in_plane
from tether.planners.scene_settings import SceneObject, Vector, build_scene

THESIS_FPS = 25.0
TAU = 2.0 * math.pi
#: Beams ``lidar.scan`` can return in one reply within a client's default 1 MiB frame.
MAX_HISTORY = 7200


class LidarOptions(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    head_axis: str = "head"
    origin_mm: Vector = Field((0.0, 0.0, 0.0), description="where the beams start")
    range_mm: float = Field(700.0 * 10.0, gt=0.0, le=1e6, description="beam range (the thesis: 700 cm)")
    speed_deg_s: float = Field(3.0 * THESIS_FPS, gt=0.0, description="head speed (the thesis: 3° a frame)")
    accel_deg_s2: float = Field(360.0, gt=0.0, description="head spin-up and slow-down")
    beam_step_deg: float = Field(3.0, ge=0.05, le=90.0, description="head angle between beams; divides 360")
    history_beams: int = Field(4800, ge=1, le=MAX_HISTORY, description="beams kept for `lidar.scan` and plots")
    scene: list[SceneObject] = Field(default_factory=list)

    @model_validator(mode="after")
    def _whole_turn(self) -> LidarOptions:
        bins = 360.0 / self.beam_step_deg
        if abs(bins - round(bins)) > 1e-9:
            raise ValueError(f"beam_step_deg ({self.beam_step_deg:g}) must divide 360")
        return self


class ScanProgram(BaseModel):
    """A scan session file."""

    model_config = ConfigDict(extra="forbid")

    name: str | None = None
    revolutions: float = Field(1.0, gt=0.0, le=1e6)


class LidarUpdate(BaseModel):
    """``lidar.set``: any of these; the rest stay."""

    model_config = ConfigDict(extra="forbid")

    range_mm: float | None = Field(None, gt=0.0, le=1e6)
    speed_deg_s: float | None = Field(None, gt=0.0)


class LidarSettingsResult(BaseModel):
    range_mm: float
    speed_deg_s: float


class ScanParams(BaseModel):
    model_config = ConfigDict(extra="forbid")

    last: int | None = Field(None, ge=1, description="only the newest beams (default: all kept)")


class ScanResult(BaseModel):
    origin_mm: list[float]
    range_mm: float
    object_names: list[str]
    beams: dict[str, list[Any]] = Field(description="per beam: angle_rad, range_mm, hit, point_mm, object, t_s")


@dataclass(frozen=True)
class ScanJob(Job):
    name: str
    revolutions: float
    duration_s: float

    def summary(self) -> dict[str, Any]:
        return {"revolutions": self.revolutions}


class LidarPlanner(Planner):
    Options = LidarOptions

    def __init__(self, options: BaseModel, axes: AxisSpec) -> None:
        super().__init__(options, axes)
        assert isinstance(options, LidarOptions)
        self._head = axes.index(options.head_axis)
        if axes.kinds and axes.kinds[self._head] != "continuous":
            raise ValueError(f"lidar: head_axis {options.head_axis!r} must be a continuous axis (it turns for ever)")
        self._scene = build_scene(options.scene)
        self._origin = np.array(options.origin_mm)
        self._step = math.radians(options.beam_step_deg)
        self._bins = round(360.0 / options.beam_step_deg)
        self._accel = math.radians(options.accel_deg_s2)
        self.range_mm = options.range_mm
        self.speed = math.radians(options.speed_deg_s)
        try:
            self._check_speed(self.speed)
        except JobError as exc:
            raise ValueError(f"lidar: {exc}") from None
        self._check_accel()
        self._job: ScanJob | None = None
        self._out = axes.home.copy()
        self.angle = float(axes.home[self._head])
        self.rate = 0.0
        self._start = self._end = self.angle
        self.t_s = 0.0
        self.log = BeamLog(options.history_beams, self._bins)

    def _check_speed(self, speed: float) -> None:
        top = float(self.axes.max_speed[self._head])
        if speed > top:
            raise JobError(f"speed_deg_s = {math.degrees(speed):g} is above the head axis' "
                           f"{math.degrees(top):g} °/s", data={"field": "speed_deg_s"})

    def _check_accel(self) -> None:
        top = float(self.axes.max_accel[self._head])
        if self._accel > top:
            raise ValueError(f"lidar: accel_deg_s2 ({math.degrees(self._accel):g}) is above the head axis' "
                             f"{math.degrees(top):g} °/s²")

    # ----- jobs --------------------------------------------------------------------------------------------

    def prepare(self, source: JobSource) -> ScanJob:
        program = read_program(source, ScanProgram)
        duration_s = rest_to_rest_s(program.revolutions * TAU, self.speed, self._accel)
        return ScanJob(program.name or source.name, program.revolutions, duration_s)

    def begin(self, job: Job, position: FloatArray) -> None:
        assert isinstance(job, ScanJob)
        self._job, self._out = job, position.copy()
        self.angle, self.rate, self.t_s = float(position[self._head]), 0.0, 0.0
        self._start = self.angle
        self._end = self.angle + job.revolutions * TAU
        self.log.clear()

    def rejoin(self, position: FloatArray) -> None:
        # From where the head stopped, toward the same end angle: what was scanned stays scanned.
        self.angle, self.rate = float(position[self._head]), 0.0
        self._out = position.copy()

    def unload(self) -> None:
        self._job = None  # the scan stays, for plots

    @property
    def job(self) -> ScanJob | None:
        return self._job

    # ----- the tick ----------------------------------------------------------------------------------------

    def step(self, dt_s: float, motion: Motion, feedback: Feedback) -> StepResult:
        if self._job is None:
            raise JobError("no scan session loaded")
        goal = {Motion.FORWARD: self._end, Motion.REVERSE: self._start}.get(motion)
        if goal is None:  # hold: slow to rest where it is
            phases = speed_phases(self.rate, 0.0, self._accel)
        else:
            phases = approach_phases(self.angle, self.rate, goal, self.speed, self._accel)
        before = self.angle
        if duration(phases) <= dt_s:  # arrives (or comes to rest) within this tick
            rest = state_at(self.angle, self.rate, phases, dt_s)[0] if goal is None else goal
            self.angle, self.rate = rest, 0.0
            finished = True
        else:
            self.angle, self.rate = state_at(self.angle, self.rate, phases, dt_s)
            finished = False
        self._cast(before, self.angle, dt_s)
        self.t_s += dt_s
        out = self._out.copy()
        out[self._head] = self.angle
        velocity = np.zeros_like(out)
        velocity[self._head] = self.rate
        return StepResult(position=out, velocity=velocity, finished=finished)

    def _cast(self, before: float, after: float, dt_s: float) -> None:
        k, angles, fraction = beams_crossed(self._start, self._step, before, after)
        if not len(k):
            return
        origins = np.broadcast_to(self._origin, (len(k), 3))
        hits = self._scene.cast(origins, directions_in_plane(angles), self.range_mm)
        self.log.add(k, angles, hits, self.t_s + fraction * dt_s)

    def progress(self) -> tuple[float, float, float]:
        if self._job is None:
            return 0.0, 0.0, 0.0
        total = self._end - self._start
        share = (self.angle - self._start) / total if total else 1.0
        return share * self._job.duration_s, self._job.duration_s, self.rate / self.speed

    # ----- status, topics and methods ----------------------------------------------------------------------

    def snapshot(self) -> dict[str, Any]:
        return {"head_deg": round(math.degrees(self.angle % TAU), 3), "speed_deg_s": round(math.degrees(self.rate), 3),
                "range_mm": self.range_mm, "beams": self.log.count,
                "revolutions": round((self.angle - self._start) / TAU, 4)}

    def topics(self) -> dict[str, Callable[[], dict[str, Any]]]:
        return {"scan": self._scan_sample}

    def _scan_sample(self) -> dict[str, Any]:
        speed = abs(self.rate) or self.speed
        first = self._start % TAU  # bin 0 points where the session started
        return {
            "t_s": self.t_s, "angle_min": first, "angle_max": first + (self._bins - 1) * self._step,
            "angle_increment": self._step, "time_increment": self._step / speed, "scan_time": TAU / speed,
            "range_min": 0.0, "range_max": self.range_mm, "head_angle": self.angle % TAU,
            "object_names": self._scene.names, **self.log.revolution(),
        }

    def methods(self) -> dict[str, PlannerMethod]:
        async def set_lidar(params: BaseModel) -> BaseModel:
            assert isinstance(params, LidarUpdate)
            if params.speed_deg_s is not None:
                speed = math.radians(params.speed_deg_s)
                self._check_speed(speed)
                self.speed = speed
            if params.range_mm is not None:
                self.range_mm = params.range_mm
            return LidarSettingsResult(range_mm=self.range_mm, speed_deg_s=math.degrees(self.speed))

        async def scan(params: BaseModel) -> BaseModel:
            assert isinstance(params, ScanParams)
            return ScanResult(origin_mm=self._origin.tolist(), range_mm=self.range_mm,
                              object_names=self._scene.names, beams=self.log.beams(params.last, rounded=True))

        return {
            "lidar.set": PlannerMethod(LidarUpdate, LidarSettingsResult, "control",
                                       "change the beam range and head speed now", set_lidar),
            "lidar.scan": PlannerMethod(ScanParams, ScanResult, "read",
                                        "the beams of the current (or last) scan session", scan),
        }

