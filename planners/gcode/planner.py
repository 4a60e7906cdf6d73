"""The G-code cable planner (``planner.kind = "gcode"``): streams a program onto N cables and an extruder.

``prepare`` (worker thread) hashes the file and runs the whole preflight, refusing a program with errors, points
outside the build volume or a cable's range, or (by default) points the cables cannot hold. ``begin`` opens the file
again and ``pump`` (between ticks) reads and plans ahead of the cursor; ``step`` follows the plan, maps the effector
to cable lengths, adds the live trims, maps the path's E onto the extruder (``extruder.py``, with the live extrude
factor) and returns the setpoints. A resume from the journal first travels back onto the path (``approach.py``).
Memory: the planning window is bounded; the executed path is kept for reverse (about 100 bytes a segment).
"""

from __future__ import annotations

import hashlib
import io
import itertools
import logging
import math
import os
import stat
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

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
from tether.planners.gcode.approach import approach_points, approach_store
from tether.planners.gcode.extruder import ExtruderMap
from tether.planners.gcode.flex import FlexCompensation
from tether.planners.gcode.interpreter import Limits, Loop, Modal
from tether.planners.gcode.lexer import GcodeError
from tether.planners.gcode.options import GcodeOptions, check_axes
from tether.planners.gcode.preflight import CableRange, Report, preflight
from tether.planners.gcode.ramp import OffsetRamp
from tether.planners.gcode.runner import PathStore, Runner
from tether.planners.gcode.stream import ProgramReader, ResumePoint, start_point
from tether.planners.gcode.tension import TensionCheck, TensionResult

log = logging.getLogger(__name__)

#: How far ahead of the cursor ``pump`` keeps the path read, in planning windows.
READ_AHEAD_WINDOWS = 4
#: Sample rate of the cable statistics when a job is loaded (tetherctl plan uses the loop rate).
PREPARE_SAMPLE_HZ = 50.0
#: Segments read at a time between ticks (a few hundred microseconds of parsing).
RUNTIME_BATCH_SEGMENTS = 64
#: Share of each axis' limits used to bring the axes back onto the path after a fault or before a resume.
APPROACH_SHARE = 0.1
#: Share of the effector's limits for the way back onto the path after a restart (up, over, down).
TRAVEL_SHARE = 0.25
#: Share of the extruder's limits for the retract while reversing and the prime after it.
RETRACT_SHARE = 0.25
#: A difference (mm) between where the axes are and the path's setpoints small enough to take in one tick (the
#: rounding of home_mm, forward kinematics): no join for it.
JOIN_EPS_MM = 1e-3
#: Spacing (mm) of the points at which the way back onto the path is checked against the cables' limits.
APPROACH_CHECK_MM = 10.0


@dataclass(frozen=True)
class GcodeJob(Job):
    name: str
    path: str | None
    text: bytes | None  # an inline program
    sha256: str
    size_bytes: int
    duration_s: float
    report: dict[str, Any] = field(repr=False)
    resume: dict[str, Any] | None = None  # the journal record this job continues from
    identity: tuple[int, int, int, int] | None = None  # the file the preflight read (file_identity)

    def summary(self) -> dict[str, Any]:
        r = self.report
        return {"file": self.path, "sha256": self.sha256, "moves": r["moves"], "lines": r["lines"],
                "path_length_mm": r["path_length_mm"], "unsupported": r["unsupported"],
                "warnings": r["violation_counts"]}

    def open(self) -> BinaryIO:
        """The program's bytes: the file the preflight read, or JobError when the path now names another file
        or the file was changed (another user renaming a refused program over a checked one, an edit)."""
        if self.text is not None:
            return io.BytesIO(self.text)
        assert self.path is not None
        stream = open_program(self.path)
        if file_identity(stream) != self.identity:
            stream.close()
            raise JobError(f"{self.path} changed since its preflight (another file now has its name, or it was "
                           "written to): load it again")
        return stream


def open_program(path: str) -> BinaryIO:
    """Open a program for reading, never through a symbolic link (its last component), never blocking on a FIFO."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError as exc:
        raise JobError(f"{path}: cannot read: {exc.strerror}") from None
    stream = os.fdopen(fd, "rb")
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        stream.close()
        raise JobError(f"{path}: not a regular file")
    return stream


def file_identity(stream: BinaryIO) -> tuple[int, int, int, int]:
    """What tells one file's contents from another's without reading them: device, inode, size, change time."""
    info = os.fstat(stream.fileno())
    return info.st_dev, info.st_ino, info.st_size, info.st_ctime_ns


def file_digest(stream: BinaryIO) -> tuple[str, int]:
    digest, size = hashlib.sha256(), 0
    while chunk := stream.read(1 << 20):
        digest.update(chunk)
        size += len(chunk)
    return digest.hexdigest(), size


class TrimParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    cable: str = Field(description="cable axis name")
    mm: float = Field(description="trim in mm (positive: longer cable)", allow_inf_nan=False)
    relative: bool = Field(True, description="add to the present trim instead of replacing it")


class TrimResult(BaseModel):
    trims_mm: dict[str, float]


def modal_to_dict(modal: Modal) -> dict[str, Any]:
    return asdict(modal)


def modal_from_dict(data: dict[str, Any]) -> Modal:
    limits = data.get("limits")
    fields = {k: v for k, v in data.items() if k != "limits"}
    fields["offset"] = tuple(fields["offset"])
    lim = None
    if limits is not None:
        speed, accel = limits["max_speed_mm_s"], limits["max_accel_mm_s2"]
        lim = Limits((speed[0], speed[1], speed[2], speed[3]), (accel[0], accel[1], accel[2], accel[3]),
                     limits["print_accel_mm_s2"], limits["travel_accel_mm_s2"], limits["retract_accel_mm_s2"])
    fields["loops"] = tuple(Loop(**loop) for loop in fields.get("loops", ()))
    return Modal(**fields, limits=lim)


class GcodePlanner(Planner):
    Options = GcodeOptions

    @classmethod
    def warm(cls) -> None:
        import scipy.optimize  # noqa: F401 (the tension check's exact test, which tension.py imports late)

    def __init__(self, options: BaseModel, axes: AxisSpec) -> None:
        super().__init__(options, axes)
        assert isinstance(options, GcodeOptions)
        self._opts = options
        self._cables = np.array([axes.index(c) for c in options.cables])
        self._extruder = axes.index(options.extruder_axis) if options.extruder_axis else None
        self._geometry = options.geometry()
        self._job: GcodeJob | None = None
        self._stream: BinaryIO | None = None
        self._reader: ProgramReader | None = None
        self._batches: Any = None
        self._store = PathStore(np.array(start_point(options).position))
        self._runner = Runner(self._store, options.lookahead_segments)
        self._trims = OffsetRamp(len(options.cables))
        self._approach = OffsetRamp(len(axes.names))
        self._extruding = ExtruderMap(options.reverse_retract_mm)
        self._travel: Runner | None = None  # the way back onto the path, while a resume is on it
        self._speed = 1.0
        self._slicer_percent: float | None = None
        self._done_before_mm = 0.0  # path driven before the point this run started from (a resume)
        self._top_z_mm: float | None = None  # the highest point extruded at so far (the part's top)
        self._tension = TensionCheck(self._geometry, options.tension()) if options.tension_check != "off" else None
        stiffness = options.stiffness  # the lengths paid out short by each cable's stretch (flex.py)
        self._flex = (FlexCompensation(TensionCheck(self._geometry, options.tension()), stiffness, options.pretension_n)
                      if options.flex_compensation and stiffness is not None else None)
        self._point = np.array([*options.home_mm, 0.0])  # x, y, z, e of the last step, for the `print` topic
        self._held: tuple[tuple[float, float, float], TensionResult] | None = None  # the last sample's tensions

    @classmethod
    def check_axes(cls, options: BaseModel, axes: AxisSpec) -> list[tuple[str, str]]:
        assert isinstance(options, GcodeOptions)
        return check_axes(options, axes)

    # ----- preparing -------------------------------------------------------------------------------------------

    def _ranges(self) -> dict[str, CableRange]:
        return {c: CableRange(float(self.axes.min_pos[i]), float(self.axes.max_pos[i]))
                for c, i in zip(self._opts.cables, self._cables, strict=True)}

    def plan_report(self, program: str | Path | BinaryIO, rate_hz: float, start: ResumePoint | None = None) -> Report:
        return preflight(program, self._opts, self._ranges(), rate_hz, start=start,
                         tension=self._opts.tension_check != "off")

    def prepare(self, source: JobSource) -> GcodeJob:
        text = source.text.encode() if source.text is not None else None
        if text is None and source.path is None:
            raise JobError("nothing to load: give a G-code file")
        stream: BinaryIO = io.BytesIO(text) if text is not None else open_program(str(source.path))
        identity = file_identity(stream) if text is None else None
        with stream:
            sha256, size = file_digest(stream)
            stream.seek(0)
            # The sample rate only sets how finely the cable statistics are sampled; the checks are exact.
            report = self.plan_report(stream, PREPARE_SAMPLE_HZ)
        refused = [v for v in report.violations
                   if v["kind"] != "tension" or self._opts.tension_check == "refuse"]
        if not refused and report.segments == 0:
            raise JobError(f"{source.name}: the program moves nothing (no G0/G1/G2/G3/G28 move, no dwell)")
        if refused:
            first = refused[0]
            counts = ", ".join(f"{n} {kind}" for kind, n in report.violation_counts.items())
            raise JobError(f"{source.name}: line {first['line']}: {first['message']} ({counts} in all; "
                           "`tetherctl plan` lists them)", line=first["line"],
                           data={"violations": refused[:20], "counts": dict(report.violation_counts)})
        for v in report.violations:
            log.warning("%s: line %d: %s", source.name, v["line"], v["message"])
        return GcodeJob(source.name, source.path, text, sha256, size, report.duration_s, report.as_dict(),
                        identity=identity)

    # ----- running ---------------------------------------------------------------------------------------------

    def _effector(self, position: FloatArray) -> FloatArray:
        """x, y, z of the effector from the axes' setpoints (forward kinematics from home, the trims taken off)."""
        free = position[self._cables] - self._trims.value
        xyz: FloatArray = self._geometry.position_of(free, np.array(self._opts.home_mm))
        if self._flex is not None:  # the cables are paid out short by their stretch: put it back, then solve again
            xyz = self._geometry.position_of(self._flex.stretched(xyz[None, :], free[None, :])[0], xyz)
        return xyz

    def _axis_e(self, position: FloatArray) -> float:
        return float(position[self._extruder]) if self._extruder is not None else 0.0

    def _open(self, job: GcodeJob, start: ResumePoint) -> None:
        """Make ``job`` current from ``start``. Live overrides (speed and extrude factors, trims) belong to one job:
        each job starts without them. A job whose file cannot be opened (or changed since its preflight) leaves the
        current one as it was."""
        stream = job.open()
        self._close()
        self._job = job
        self._stream = stream
        self._reader = ProgramReader(self._stream, self._opts, start, RUNTIME_BATCH_SEGMENTS, keep_modals=True)
        self._batches = iter(self._reader)
        self._reset_overrides()
        self._store = PathStore(np.array(start.position))
        self._runner = Runner(self._store, self._opts.lookahead_segments)
        self._extruding = ExtruderMap(self._opts.reverse_retract_mm)
        self._travel = None
        self._slicer_percent = None
        self._done_before_mm = 0.0
        self._top_z_mm = None

    def _reset_overrides(self) -> None:
        self._speed = 1.0
        self._runner.speed_factor = 1.0
        self._trims = OffsetRamp(len(self._opts.cables))

    def begin(self, job: Job, position: FloatArray) -> None:
        assert isinstance(job, GcodeJob)
        # Nothing is read here, at the tick boundary in the core (the first lines can take milliseconds: arcs,
        # comments): pump reads after each tick, and until the first segment is in, the job holds at its start.
        self._open(job, start_point(self._opts, np.array([*self._effector(position), self._axis_e(position)])))
        # The cables may still hold the last job's trims: the joint-space join takes them off before moving on.
        self._place_extruder(position, None)
        self._join(position)

    def restore(self, job: Job, position: FloatArray, record: dict[str, Any]) -> None:
        assert isinstance(job, GcodeJob)
        if record.get("sha256") != job.sha256:
            raise JobError(f"{job.path} has changed since it was interrupted (content hash differs); "
                           "load it as a new job instead")
        at = record["resume"]
        x, y, z, e = (float(v) for v in at["position"])
        self._check_resume_point(job, int(at["offset"]), int(at["line"]), (x, y, z, e))
        start = ResumePoint(int(at["offset"]), int(at["line"]), modal_from_dict(at["modal"]), float(at["feed_mm_s"]),
                            (x, y, z, e))
        self._open(job, start)
        self._speed = float(record.get("speed_factor", 1.0))
        self._runner.speed_factor = self._speed
        # At rest: the factor the job had is in force at once.
        self._extruding.set_factor(self._checked_extrude(float(record.get("extrude_factor", 1.0))))
        self._trims.target = self._trims.value = np.array([record.get("trims_mm", {}).get(c, 0.0)
                                                           for c in self._opts.cables])
        # Only the part of the interrupted line already driven, here between two ticks in the core (a full
        # read-ahead took 50 ms): pump reads on after the next tick.
        self._read(0.0, through_mm=float(at["done_mm"]))
        self._skip(float(at["done_mm"]))
        self._done_before_mm = max(float(record.get("path_done_mm", 0.0)) - float(at["done_mm"]), 0.0)
        top = record.get("top_z_mm")
        self._top_z_mm = float(top) if top is not None else None
        extruder = record.get("extruder") or {}
        retracted = -float(extruder.get("retracted_mm", 0.0))
        self._extruding.retract.value = self._extruding.retract.target = np.array([retracted])
        front = (float(extruder["front_mm"]), float(extruder["front_e_mm"])) if "front_mm" in extruder else None
        self._place_extruder(position, front)
        self._start_travel(position)

    def _check_resume_point(self, job: GcodeJob, offset: int, line: int, point: tuple[float, ...]) -> None:
        """A journal record is checked like a program: where it resumes is in the file and in the build volume."""
        if not 0 <= offset <= job.size_bytes or line < 1:
            raise JobError(f"the journal resumes {job.name} at byte {offset}, line {line}: not in its "
                           f"{job.size_bytes} bytes")
        volume = self._opts.build_volume
        xyz = np.array(point[:3])
        if not (np.all(np.isfinite(point)) and np.all(xyz >= np.array(volume.min_mm) - 1e-6)
                and np.all(xyz <= np.array(volume.max_mm) + 1e-6)):
            shown = ", ".join(f"{v:g}" for v in point[:3])
            raise JobError(f"the journal resumes {job.name} at ({shown}) mm, outside the build volume")

    def _place_extruder(self, position: FloatArray, front: tuple[float, float] | None) -> None:
        """E is taken where the extruder axis is (as G92 would): it is never driven to the path's number."""
        self._extruding.place(self._axis_e(position), self._done_mm(), float(self._runner.point()[3]), front)

    def _start_travel(self, position: FloatArray) -> None:
        """Head back onto the path from ``position``: up, over and down (``approach.py``), checked first."""
        here, target = self._effector(position), self._runner.point()
        volume = self._opts.build_volume
        top = self._top_z_mm if self._top_z_mm is not None else -math.inf
        points = approach_points(here, target, top, self._opts.resume_clearance_mm, volume.max_mm[2])
        self._check_approach(points)
        self._travel = None
        if len(points) >= 2:
            store = approach_store(points, self._opts.max_speed_mm_s * TRAVEL_SHARE,
                                   self._opts.max_accel_mm_s2 * TRAVEL_SHARE)
            self._travel = Runner(store, len(points))
        self._join(position, here)

    def _check_approach(self, points: FloatArray) -> None:
        """Refuse a way back onto the path on which a cable would leave its range or the cables could not hold
        the effector (checked every ``APPROACH_CHECK_MM``)."""
        samples = [points[:1]]
        for a, b in itertools.pairwise(points):
            count = max(1, math.ceil(float(np.linalg.norm(b - a)) / APPROACH_CHECK_MM))
            samples.append(a + np.outer(np.arange(1, count + 1) / count, b - a))
        along = np.vstack(samples)
        lengths = self._geometry.lengths(along) + self._trims.value
        low, high = self.axes.min_pos[self._cables], self.axes.max_pos[self._cables]
        bad = [int(i) for i in np.flatnonzero(np.any((lengths < low) | (lengths > high), axis=1))]
        why = "a cable would leave its range"
        if not bad and self._tension is not None:
            bad, why = [int(i) for i in self._tension.infeasible(along)], "the cables cannot hold the effector"
        if bad:
            where = ", ".join(f"{float(v):.1f}" for v in along[bad[0]])
            corners = " -> ".join("(" + ", ".join(f"{float(v):.1f}" for v in p) + ")" for p in points)
            raise JobError(f"the way back onto the path ({corners} mm: up, over, down) passes ({where}) mm, where "
                           f"{why}; move the effector closer and resume again")

    def _skip(self, done_mm: float) -> None:
        """Move the cursor ``done_mm`` along the path from its start without driving it (the part of the
        interrupted line that was already executed)."""
        cursor, store = self._runner.cursor, self._store
        while done_mm > 0.0 and cursor.index < store.count:
            length = float(store.row(cursor.index).length[0])
            if done_mm < length:
                cursor.s_mm = done_mm
                return
            done_mm -= length
            cursor.index += 1
            if cursor.index >= store.count:
                cursor.index, cursor.s_mm = store.count - 1, length
                return

    def _join(self, position: FloatArray, xyz: FloatArray | None = None) -> None:
        """The axes are at ``position``, off the path: bring them in joint space onto the setpoints of the nozzle
        at ``xyz`` (default: the cursor), the extruder where it is, before moving on."""
        point = self._runner.point()
        nominal = self._setpoint(point[:3] if xyz is None else xyz, self._axis_e(position))
        offset = position - nominal
        self._approach.value = np.where(np.abs(offset) > JOIN_EPS_MM, offset, 0.0)
        self._approach.target = np.zeros_like(position)
        self._approach.speed = np.zeros_like(position)
        for runner in (self._runner, self._travel):
            if runner is not None:  # it goes on from rest
                runner.cursor.speed_mm_s = 0.0
                runner.invalidate()

    def rejoin(self, position: FloatArray) -> None:
        if self._job is None:
            return
        self._place_extruder(position, (self._extruding.front_mm, self._extruding.front_e_mm))
        # Back to where the setpoints were, on the path or on the way back onto it, which then goes on.
        self._join(position, None if self._travel is None else self._travel.point()[:3])

    def _read(self, deadline: float, through_mm: float = -1.0) -> None:
        """Read and build segments until the store is far enough ahead of the cursor, or ``deadline``; whatever
        the deadline, until it holds more than ``through_mm`` of path."""
        if self._batches is None or self._store.complete:
            return
        store = self._store
        wanted = self._runner.cursor.index + READ_AHEAD_WINDOWS * self._opts.lookahead_segments
        try:
            while store.length_mm <= through_mm or (store.count < wanted and time.perf_counter() < deadline):
                segments, marks = next(self._batches)
                store.append(segments, marks)
        except StopIteration:
            self._store.complete = True
        except GcodeError as exc:
            # Preflight passed the same file, so this is a file changed under us: run what was read, no more.
            log.error("%s: %s; the job ends before this line", self._job.name if self._job else "?", exc)
            self._store.complete = True

    def pump(self, budget_s: float) -> None:
        """After a tick, in its slack: plan the next window when it is due, then read ahead."""
        start = time.perf_counter()
        if self._job is not None:
            self._runner.plan_ahead()
        self._read(start + budget_s)

    def _close(self) -> None:
        if self._stream is not None:
            self._stream.close()
        self._stream, self._reader, self._batches = None, None, None

    def unload(self) -> None:
        self._close()
        self._job = None
        self._store = PathStore(np.array(start_point(self._opts).position))
        self._runner = Runner(self._store, self._opts.lookahead_segments)
        self._travel = None

    @property
    def job(self) -> GcodeJob | None:
        return self._job

    def _setpoint(self, xyz: FloatArray, axis_e_mm: float) -> FloatArray:
        """Every axis' setpoint for the nozzle at ``xyz``: cable lengths plus trims, the extruder at
        ``axis_e_mm``, the other axes at home."""
        out = self.axes.home.copy()
        lengths = self._geometry.lengths(xyz[None, :3])
        if self._flex is not None:
            lengths = self._flex.commanded(xyz[None, :3], lengths)
        out[self._cables] = lengths[0] + self._trims.value
        if self._extruder is not None:
            out[self._extruder] = axis_e_mm
        return out

    def step(self, dt_s: float, motion: Motion, feedback: Feedback) -> StepResult:
        if self._job is None:
            raise JobError("no job loaded")
        joining = not self._approach.settled
        if joining:
            share = APPROACH_SHARE
            self._approach.step(dt_s, self.axes.max_speed * share, self.axes.max_accel * share)
        travel = self._travel
        # Reverse retracts once and going forward primes again; both wait while travelling onto the path.
        retract = None if travel is not None or motion is Motion.HOLD else motion is Motion.REVERSE
        if self._extruder is not None:
            e_speed, e_accel = self.axes.max_speed[self._extruder], self.axes.max_accel[self._extruder]
            self._extruding.step_retract(dt_s, retract, e_speed * RETRACT_SHARE, e_accel * RETRACT_SHARE)
        if travel is not None:
            direction = -1 if motion is Motion.REVERSE else 1
            point, velocity, at_rest = travel.step(dt_s, direction, motion is Motion.HOLD or joining)
            c = travel.cursor
            back = at_rest and c.index == 0 and c.s_mm <= 1e-9
            if direction > 0 and at_rest and not joining and motion is Motion.FORWARD:
                self._travel = None  # on the path: it starts from here at the next tick
            e, e_rate = self._extruding.axis(self._done_mm(), float(self._runner.point()[3]), 0.0)
            xyz = point[:3]
            self._point = np.array([*xyz, self._runner.point()[3]])
            finished = {Motion.HOLD: at_rest and not joining, Motion.REVERSE: back}.get(motion, False)
            return self._result(dt_s, xyz, velocity[:3], e, e_rate, finished, None)
        priming = motion is Motion.FORWARD and not self._extruding.primed
        stop = motion is Motion.HOLD or joining or priming
        direction = -1 if motion is Motion.REVERSE else 1
        if stop:
            direction = self._runner.cursor.direction
        point, velocity, at_rest = self._runner.step(dt_s, direction, stop)
        self._point = point
        distance = self._done_mm()
        e, e_rate = self._extruding.axis(distance, float(point[3]), float(velocity[3]),
                                         dt_s * self._opts.extrude_factor_rate_per_s)
        if velocity[3] > 0.0 and self._extruding.printing(distance):
            self._top_z_mm = max(self._top_z_mm if self._top_z_mm is not None else -math.inf, float(point[2]))
        estop = None
        for mark in self._runner.passed_marks:
            if mark.kind == "estop" and motion is Motion.FORWARD:
                estop = f"M112 at line {mark.line}"
            elif mark.kind == "progress":
                self._slicer_percent = mark.value
        self._runner.passed_marks.clear()
        cursor = self._runner.cursor
        if joining or motion is Motion.HOLD:
            finished = not joining and at_rest and self._extruding.retract.settled
        elif motion is Motion.FORWARD:
            # At rest is not the end: priming after a reverse, or turning round from one, stops in the last
            # segment too; the job ends only at the path's end.
            last = self._store.count - 1
            finished = (at_rest and not priming and self._store.complete and cursor.index >= last >= 0
                        and cursor.direction > 0 and cursor.s_mm >= float(self._store.row(last).length[0]) - 1e-9)
        else:
            finished = at_rest and cursor.index == 0 and cursor.s_mm <= 1e-9
        return self._result(dt_s, point[:3], velocity[:3], e, e_rate, finished, estop)

    def _result(self, dt_s: float, xyz: FloatArray, velocity: FloatArray, e_mm: float, e_rate: float,
                finished: bool, estop: str | None) -> StepResult:
        """The setpoints of the nozzle at ``xyz`` moving at ``velocity`` and the extruder at ``e_mm``, with the
        trims (ramped here) and the joint-space join added."""
        opts = self._opts
        before = self._trims.value.copy()
        self._trims.step(dt_s, opts.trim_speed_mm_s, opts.trim_accel_mm_s2)
        position = self._setpoint(xyz, e_mm) + self._approach.value
        rates = np.zeros(len(self.axes.names))
        lengths = position[self._cables] - self._trims.value - self._approach.value[self._cables]
        rates[self._cables] = self._geometry.rates(xyz[None, :], velocity[None, :], lengths[None, :])[0]
        rates[self._cables] += (self._trims.value - before) / dt_s
        if self._extruder is not None:
            rates[self._extruder] = e_rate
        return StepResult(position, rates, finished=finished, estop=estop)

    def progress(self) -> tuple[float, float, float]:
        if self._job is None:
            return 0.0, 0.0, 0.0
        done = self.progress_share()
        c = self._runner.cursor
        # The rate: how fast the path goes by, as a multiple of the program's own pace (the speed factor).
        rate = c.direction * self._speed if c.speed_mm_s > 0.0 else 0.0
        return done * self._job.duration_s, self._job.duration_s, rate

    def _done_mm(self) -> float:
        """Path length driven from the start of the store (plus the resumed part), for progress."""
        return self._done_before_mm + self._store.length_before(self._runner.cursor.index) + self._runner.cursor.s_mm

    def set_speed(self, factor: float) -> float:
        if not math.isfinite(factor) or factor <= 0.0:
            raise JobError(f"speed factor must be a positive number, got {factor:g}")
        self._speed = min(factor, self._opts.max_speed_factor)
        self._runner.speed_factor = self._speed
        return self._speed

    @property
    def speed_factor(self) -> float:
        return self._speed

    def extrude_bounds(self) -> tuple[float, float, str]:
        """The live extrude factors allowed: (least, largest, what sets the largest). The extruder axis must follow
        the path's fastest E (the axis_max_*.e limits) times the factor, and the ramp to it."""
        opts = self._opts
        high, why = opts.max_extrude_factor, "planner.options.max_extrude_factor"
        if self._extruder is not None:
            i = self._extruder
            name = self.axes.names[i]
            e_speed, e_accel = opts.axis_max_speed_mm_s.e, opts.axis_max_accel_mm_s2.e
            axis_speed, axis_accel = float(self.axes.max_speed[i]), float(self.axes.max_accel[i])
            by_speed = axis_speed / e_speed
            # Ramping, the factor's rate times the E speed adds to the axis' acceleration.
            by_accel = (axis_accel - opts.extrude_factor_rate_per_s * e_speed) / e_accel
            if by_speed < high:
                high, why = by_speed, (f"axis {name} moves {axis_speed:g} mm/s, the path's E up to {e_speed:g} mm/s "
                                       "(axis_max_speed_mm_s.e)")
            if by_accel < high:
                high, why = by_accel, (f"axis {name} accelerates {axis_accel:g} mm/s², the path's E up to "
                                       f"{e_accel:g} mm/s² (axis_max_accel_mm_s2.e) plus the factor's ramp")
        return opts.min_extrude_factor, high, why

    def _checked_extrude(self, factor: float) -> float:
        """``factor``, or JobError naming the bound it breaks. 1 (the program's own extrusion) is always allowed."""
        if self._extruder is None:
            raise JobError("there is no extruder axis (planner.options.extruder_axis), so no extrude factor")
        low, high, why = self.extrude_bounds()
        if not math.isfinite(factor):
            raise JobError(f"extrude factor must be a number, got {factor:g}")
        if factor != 1.0 and factor < low:
            raise JobError(f"extrude factor {factor:g} is below the least, {low:g} "
                           "(planner.options.min_extrude_factor)")
        if factor != 1.0 and factor > high:
            raise JobError(f"extrude factor {factor:g} is above the largest, {high:.4g} ({why})")
        return factor

    def set_extrude(self, factor: float) -> float:
        """The extrude factor from now on: it scales the extrusion still to come (ramped while the filament
        moves), never what was laid already."""
        self._extruding.set_factor(self._checked_extrude(factor))
        return self._extruding.factor_target

    @property
    def extrude_factor(self) -> float:
        return self._extruding.factor_target

    def trim(self, cable: str, mm: float, relative: bool = True) -> dict[str, float]:
        if cable not in self._opts.cables:
            raise JobError(f"no cable named {cable!r} (cables: {', '.join(self._opts.cables)})")
        i = self._opts.cables.index(cable)
        target = (self._trims.target[i] + mm) if relative else mm
        if abs(target) > self._opts.max_trim_mm:
            raise JobError(f"trim {target:+g} mm on {cable} is beyond the limit of ±{self._opts.max_trim_mm:g} mm")
        self._trims.target = self._trims.target.copy()
        self._trims.target[i] = target
        return self.trims()

    def trims(self) -> dict[str, float]:
        return {c: float(t) for c, t in zip(self._opts.cables, self._trims.target, strict=True)}

    def methods(self) -> dict[str, PlannerMethod]:
        async def trim(params: BaseModel) -> BaseModel:
            assert isinstance(params, TrimParams)
            return TrimResult(trims_mm=self.trim(params.cable, params.mm, params.relative))

        return {"trim": PlannerMethod(TrimParams, TrimResult, "control",
                                      "trim a cable's length live, ramped within its limits", trim)}

    def snapshot(self) -> dict[str, Any]:
        if self._job is None:
            return {"trims_mm": self.trims(), "extrude_factor": self.extrude_factor}
        record = {"file": self._job.path, "sha256": self._job.sha256, "speed_factor": self._speed,
                  "extrude_factor": self.extrude_factor,
                  "trims_mm": self.trims(), "slicer_percent": self._slicer_percent, "path_done_mm": self._done_mm(),
                  "top_z_mm": self._top_z_mm, "extruder": self._extruding.record()}
        resume = self._resume_record()
        if resume is not None:
            record["resume"] = resume
            record["line"] = resume["line"]
            record["last_done_line"] = resume["last_done_line"]
        return record

    def topics(self) -> dict[str, Callable[[], dict[str, Any]]]:
        return {"print": self._print_sample}

    def _print_sample(self) -> dict[str, Any]:
        """The effector where the last step put it, the static tensions that hold it there (when the tension
        check is on: one small NNLS, between ticks) and the job's progress."""
        x, y, z, e = (float(v) for v in self._point)
        sample: dict[str, Any] = {"cables": list(self._opts.cables), "effector_mm": [x, y, z], "e_mm": e,
                                  "progress": self.progress_share(), "tension_min_n": self._opts.tension_min_n,
                                  "tension_max_n": self._opts.tension_max_n}
        if self._tension is not None:
            held = self._held_tensions((x, y, z))
            sample["tensions_n"] = [round(float(t), 3) for t in held.tensions_n]
            sample["tension_feasible"] = held.feasible
        return sample

    def _held_tensions(self, point: tuple[float, float, float]) -> TensionResult:
        """The tensions at ``point``, solved again only when the effector has moved (a machine at rest is sampled
        every tick of its idle rate). Never the exact test: this runs in the real-time core, and the exact test
        imports scipy (a second or two of stalled loop under load, the relay's watchdog fired); where the quick
        solve finds no set in bounds (away from a checked path: calibration's poses) the sample says so."""
        assert self._tension is not None
        if self._held is None or self._held[0] != point:
            self._held = (point, self._tension.lightest(np.array(point), exact=False))
        return self._held[1]

    def progress_share(self) -> float:
        if self._job is None:
            return 0.0
        return min(self._done_mm() / max(float(self._job.report["path_length_mm"]), 1e-9), 1.0)

    def _resume_record(self) -> dict[str, Any] | None:
        """Where to continue from: the line in progress, the modal state before it, the physical position at its
        start and how far along it the cursor is. Everything before that line is fully executed."""
        store, c = self._store, self._runner.cursor
        if store.count == 0 or self._reader is None:
            return None
        row = store.row(c.index)
        line, command = int(row.line[0]), int(row.command[0])
        first = c.index
        # Back to the first segment of this command (an arc's chords share it; an M808 loop repeats the line).
        while first > 0 and int(store.row(first - 1).line[0]) == line and int(store.row(first - 1).command[0]) \
                == command:
            first -= 1
        head = store.row(first)
        done = float(np.sum(store.window(first, c.index).length)) + c.s_mm
        before = store.row(first - 1) if first > 0 else None
        previous = int(before.line[0]) if before is not None else line - 1
        previous_offset = int(before.offset[0]) if before is not None else None
        modal = self._reader.builder.modals.get(int(row.modal[0]))
        if modal is None:
            return None
        percent = modal.feed_percent / 100.0
        return {"line": line, "offset": int(row.offset[0]), "last_done_line": previous,
                "last_done_offset": previous_offset,
                "modal": modal_to_dict(modal), "feed_mm_s": float(head.feed[0]) / percent
                if head.feed[0] > 0 else self._opts.default_feed_mm_s,
                "position": [float(v) for v in head.start[0]], "done_mm": done,
                "point_mm": [float(v) for v in self._runner.point()]}
