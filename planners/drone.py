"""The ``drone`` planner: the thesis's flight (planners/flight.py) as pose setpoints and rotor speeds.

A flight is a job: ``load`` a flight file (any flight parameter, overriding the settings, and ``action = "fly"`` or
``"land"``), ``start`` flies it. Outputs: x, y, z (mm) and yaw (rad) for a flight controller, one speed per rotor
(rad/s, velocity axes), and a ``pose`` topic. Parameters change live through the ``drone.set`` method; ``drone.land``
turns a flight into a landing.

Pause and stop both hold: the drone slows to rest in place and hovers (the rotors keep hover speed). A stop then
ends the job with the drone hovering; it does not land, because landing takes the drone somewhere (down) and a
stop must come to rest the shortest controlled way, as on every machine; ``tetherctl drone land`` brings it down.
Reverse is not a drone motion: the drone holds and the machine pauses.

The x, y and z ranges (and a bounded yaw's) are the flight's fence. A flight is checked over its whole path
(planners/flightcheck.py) from where the drone is, when it is loaded and at every ``drone.set`` and ``drone.land``,
and refused, naming the stage, the axis and by how much, when it would leave them. A hold that stops the drone
off that path (anywhere but at rest) means the rest of the flight is checked again from where it came to rest,
in the ticks' slack, before it goes on; a flight that would leave then waits, hovering, for a ``drone.set``, a
``drone.land`` or a stop.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Generator
from dataclasses import dataclass, replace
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, create_model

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
from tether.planners.flight import (
    FlightParams,
    FlightState,
    Stage,
    ended,
    fly,
    landing,
    rotor_speeds,
    take_off,
)
from tether.planners.flightcheck import ROUNDING, Bounds, Excursion, PathCheck, check, walk
from tether.planners.programs import read_data, validated
from tether.protocol.messages import NoParams

log = logging.getLogger(__name__)

_D = FlightParams()
#: Share of a rotor's acceleration limit the planner uses when it changes rotor speeds.
ROTOR_MARGIN = 0.9


class FlightFields(BaseModel):
    """The flight's parameters as users write them (settings, flight files, ``drone.set``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    height_mm: float = Field(_D.height_mm, description="cruise height (the thesis: 180 cm)")
    climb_mm_s: float = Field(_D.climb_mm_s, gt=0.0, description="climb and descent rate (0.4 cm a frame)")
    climb_accel_mm_s2: float = Field(_D.climb_accel_mm_s2, gt=0.0)
    turn_deg: float = Field(math.degrees(_D.turn_rad), ge=-3600.0, le=3600.0,
                            description="turn after the climb, relative to the heading at take-off (20°)")
    yaw_rate_deg_s: float = Field(math.degrees(_D.yaw_rate_rad_s), gt=0.0)
    yaw_accel_deg_s2: float = Field(math.degrees(_D.yaw_accel_rad_s2), gt=0.0)
    accel_mm_s2: float = Field(_D.accel_mm_s2, gt=0.0, description="forward acceleration and braking")
    speed_mm_s: float = Field(_D.speed_mm_s, ge=0.0, description="cruise speed (the thesis: 10 units a frame)")
    cruise_s: float = Field(_D.cruise_s, ge=0.0, le=86400.0, description="time at cruise speed before braking")
    finish: Literal["land", "hover"] = Field("land", description="after braking: land, or hover where it stopped")
    ground_mm: float = Field(_D.ground_mm, description="height of the ground the drone lands on")
    hover_rotor_rad_s: float = Field(_D.hover_rotor_rad_s, gt=0.0, description="rotor speed that holds a hover")
    rotor_accel_rad_s2: float = Field(_D.rotor_accel_rad_s2, gt=0.0, description="rotor spin-up and spin-down")

    def params(self) -> FlightParams:
        return FlightParams(
            height_mm=self.height_mm, climb_mm_s=self.climb_mm_s, climb_accel_mm_s2=self.climb_accel_mm_s2,
            turn_rad=math.radians(self.turn_deg), yaw_rate_rad_s=math.radians(self.yaw_rate_deg_s),
            yaw_accel_rad_s2=math.radians(self.yaw_accel_deg_s2), accel_mm_s2=self.accel_mm_s2,
            speed_mm_s=self.speed_mm_s, cruise_s=self.cruise_s, land=self.finish == "land",
            ground_mm=self.ground_mm, hover_rotor_rad_s=self.hover_rotor_rad_s,
            rotor_accel_rad_s2=self.rotor_accel_rad_s2)


class DroneOptions(FlightFields):
    x_axis: str = "x"
    y_axis: str = "y"
    z_axis: str = "z"
    yaw_axis: str = "yaw"
    rotor_axes: list[str] = Field(default_factory=lambda: ["rotor1", "rotor2", "rotor3", "rotor4"], max_length=16)
    yaw_mix: float = Field(0.05, ge=0.0, le=0.5, description="share of rotor speed that the largest yaw "
                           "acceleration adds to one pair of rotors and takes from the other")

    def flight(self) -> FlightFields:
        return FlightFields.model_validate(self.model_dump(include=set(FlightFields.model_fields)))


#: ``drone.set``: any flight parameter (each optional); the rest stay as they are. Checked by merging into
#: FlightFields, so the bounds live in one place.
_OPTIONAL: dict[str, Any] = {name: (info.annotation | None, Field(None, description=info.description))  # type: ignore[operator]
                             for name, info in FlightFields.model_fields.items()}
FlightUpdate = create_model("FlightUpdate", __config__=ConfigDict(extra="forbid"), **_OPTIONAL)


class FlightResult(BaseModel):
    flight: FlightFields
    stage: int
    stage_name: str


@dataclass(frozen=True)
class FlightJob(Job):
    name: str
    action: Literal["fly", "land"]
    fields: FlightFields
    duration_s: float
    start: FlightState  # where the flight was checked from

    def summary(self) -> dict[str, Any]:
        return {"action": self.action, **self.fields.model_dump(mode="json")}


class DronePlanner(Planner):
    Options = DroneOptions

    def __init__(self, options: BaseModel, axes: AxisSpec) -> None:
        super().__init__(options, axes)
        assert isinstance(options, DroneOptions)
        self._pose = np.array([axes.index(n) for n in (options.x_axis, options.y_axis, options.z_axis,
                                                        options.yaw_axis)])
        self._rotors = np.array([axes.index(n) for n in options.rotor_axes], dtype=int)
        if axes.kinds and any(axes.kinds[i] != "velocity" for i in self._rotors):
            raise ValueError("drone: rotor_axes must be velocity axes (kind = \"velocity\")")
        self._job: FlightJob | None = None
        self._fields = options.flight()
        try:
            self._check(self._fields)
        except JobError as exc:
            raise ValueError(f"drone: {exc}") from None
        self._state: FlightState | None = None
        self._out = axes.home.copy()
        self._end_s = 0.0  # flight time at the end of the flight
        self._bounds = Bounds(low=tuple(axes.min_pos[self._pose]), high=tuple(axes.max_pos[self._pose]))
        # Whether the rest of the flight from the present state is known to stay inside the ranges; a hold that
        # left the path clears it, and a check from where the hold came to rest (run in pump) sets it again.
        self._checked = True
        self._holding = False  # the last tick held (paused, stopping, reversing, or waiting for a check)
        self._recheck: Generator[None, None, PathCheck] | None = None  # that check, under way
        self._blocked: str | None = None  # why the flight cannot go on from where it is

    # ----- parameters --------------------------------------------------------------------------------------

    def _check(self, f: FlightFields) -> None:
        """Refuse parameters that would ask more of an axis than its limits allow (the limits layer would fault)."""
        ax = self.axes
        x, y, z, yaw = self._pose
        horizontal_speed = float(min(ax.max_speed[x], ax.max_speed[y]))
        horizontal_accel = float(min(ax.max_accel[x], ax.max_accel[y]))
        turning = f.speed_mm_s * math.radians(f.yaw_rate_deg_s)  # centripetal, while turning at speed
        checks: list[tuple[str, float, float, float, str]] = [
            ("height_mm", f.height_mm, float(ax.min_pos[z]), float(ax.max_pos[z]), ax.names[z]),
            ("ground_mm", f.ground_mm, float(ax.min_pos[z]), f.height_mm, ax.names[z]),
            ("climb_mm_s", f.climb_mm_s, 0.0, float(ax.max_speed[z]), ax.names[z]),
            ("climb_accel_mm_s2", f.climb_accel_mm_s2, 0.0, float(ax.max_accel[z]), ax.names[z]),
            ("speed_mm_s", f.speed_mm_s, 0.0, horizontal_speed, f"{ax.names[x]}/{ax.names[y]}"),
            ("accel_mm_s2", f.accel_mm_s2 + turning, 0.0, horizontal_accel, f"{ax.names[x]}/{ax.names[y]}"),
            ("yaw_rate_deg_s", f.yaw_rate_deg_s, 0.0, math.degrees(ax.max_speed[yaw]), ax.names[yaw]),
            ("yaw_accel_deg_s2", f.yaw_accel_deg_s2, 0.0, math.degrees(ax.max_accel[yaw]), ax.names[yaw]),
        ]
        if np.isfinite(ax.min_pos[yaw]) or np.isfinite(ax.max_pos[yaw]):  # a bounded heading: turn from home
            checks.append(("turn_deg", math.degrees(ax.home[yaw]) + f.turn_deg, math.degrees(ax.min_pos[yaw]),
                           math.degrees(ax.max_pos[yaw]), ax.names[yaw]))
        if len(self._rotors):
            top = float(np.min(ax.max_pos[self._rotors]))
            peak = f.hover_rotor_rad_s * math.sqrt(1.0 + horizontal_accel / 9806.65) * (1.0 + self._mix)
            checks += [("hover_rotor_rad_s", peak, 0.0, top, "rotor"),
                       ("rotor_accel_rad_s2", f.rotor_accel_rad_s2, 0.0,
                        float(np.min(ax.max_speed[self._rotors])) * ROTOR_MARGIN, "rotor")]
        for field, value, low, high, axis in checks:
            if not low <= value <= high:
                what = "accel_mm_s2 plus the turn's centripetal acceleration" if field == "accel_mm_s2" else field
                raise JobError(f"{what} = {value:g} is outside what axis {axis} allows [{low:g}, {high:g}]",
                               data={"field": field})

    @property
    def _mix(self) -> float:
        assert isinstance(self.options, DroneOptions)
        return self.options.yaw_mix

    def _merged(self, base: FlightFields, changes: dict[str, Any], where: str) -> FlightFields:
        fields = validated(FlightFields, {**base.model_dump(), **changes}, where)
        self._check(fields)
        return fields

    # ----- the path against the axes' ranges ---------------------------------------------------------------

    def _checked_path(self, start: FlightState, fields: FlightFields, where: str) -> PathCheck:
        """The rest of the flight from ``start``; raises JobError when it would leave the ranges."""
        result = check(start, fields.params(), self._bounds)
        if result.excursion is not None:
            raise JobError(f"{where}: {self._describe(result.excursion)}",
                           data={"stage": result.excursion.stage.name.lower(),
                                 "axis": self.axes.names[self._pose[result.excursion.axis]],
                                 "beyond": result.excursion.beyond})
        return result

    def _describe(self, e: Excursion) -> str:
        i = self._pose[e.axis]
        axis, unit = self.axes.names[i], self.axes.units[i]
        stage = f"stage {int(e.stage)} {e.stage.name.lower()}"
        side = "maximum" if e.value > e.bound else "minimum"
        if e.by_hold:
            return (f"a hold in {stage} could leave axis {axis}'s range: braking straight on while it turns, it "
                    f"could reach {e.value:g} {unit}, {e.beyond:g} {unit} beyond the {side} {e.bound:g} {unit}")
        return (f"the flight leaves axis {axis}'s range in {stage}: it reaches {e.value:g} {unit}, "
                f"{e.beyond:g} {unit} beyond the {side} {e.bound:g} {unit}")

    def _go_on(self, state: FlightState, fields: FlightFields, where: str) -> None:
        """Fly on from ``state`` with ``fields`` (checked first: JobError, and nothing changes, if it would leave)."""
        result = self._checked_path(state, fields, where)
        self._state, self._fields = state, fields
        self._end_s = state.t_s + result.duration_s
        off_path = self._holding and not state.at_rest  # a hold brakes off that path: check again once at rest
        self._checked, self._recheck, self._blocked = not off_path, None, None

    # ----- jobs --------------------------------------------------------------------------------------------

    def prepare(self, source: JobSource) -> FlightJob:
        data = read_data(source)
        name = data.pop("name", None)
        action = data.pop("action", "fly")
        if action not in ("fly", "land"):
            raise JobError(f"{source.name}: action must be \"fly\" or \"land\", not {action!r}",
                           data={"field": "action"})
        fields = self._merged(self._fields, data, source.name)
        if action == "land":  # a landing lands, whatever finish the flight before it had
            fields = fields.model_copy(update={"finish": "land"})
        # From where the planner left the drone: the machine is at rest while it loads, so begin finds it there.
        start = self._take_off(self._out, action)
        result = self._checked_path(start, fields, source.name)
        return FlightJob(str(name or source.name), action, fields, result.duration_s, start)

    def _take_off(self, position: FloatArray, action: str) -> FlightState:
        x, y, z, yaw = (float(position[i]) for i in self._pose)
        rotor = float(np.mean(position[self._rotors])) if len(self._rotors) else 0.0
        state = take_off(x, y, z, yaw, rotor)
        return landing(state) if action == "land" else state

    def begin(self, job: Job, position: FloatArray) -> None:
        assert isinstance(job, FlightJob)
        start = self._take_off(position, job.action)
        duration_s = job.duration_s
        if start != job.start:  # the axes moved since prepare looked (a transport reported where they really are)
            duration_s = self._checked_path(start, job.fields, job.name).duration_s
        self._job, self._fields, self._state = job, job.fields, start
        self._out = position.copy()
        self._end_s = duration_s
        self._checked, self._holding, self._recheck, self._blocked = True, False, None, None

    def rejoin(self, position: FloatArray) -> None:
        if self._state is None or self._job is None:
            return
        x, y, z, yaw = (float(position[i]) for i in self._pose)
        rotor = float(np.mean(position[self._rotors])) if len(self._rotors) else 0.0
        # Where the axes stopped, at rest; the stage and the time cruised are kept. The rest of the flight is
        # checked again from there before it goes on.
        self._state = replace(self._state, x=x, y=y, z=z, yaw=yaw, vz=0.0, wz=0.0, speed=0.0, rotor=rotor)
        self._out = position.copy()
        self._checked, self._recheck, self._blocked = False, None, None

    def unload(self) -> None:
        if self._state is not None:  # a stop ends the flight where it came to rest: say so, not the stage it was in
            self._state = ended(self._state, self._fields.params())
        self._job, self._recheck, self._blocked = None, None, None

    @property
    def job(self) -> FlightJob | None:
        return self._job

    # ----- the tick ----------------------------------------------------------------------------------------

    def step(self, dt_s: float, motion: Motion, feedback: Feedback) -> StepResult:
        if self._state is None or self._job is None:
            raise JobError("no flight loaded")
        before = self._state
        forward = motion is Motion.FORWARD and self._checked  # unchecked: hold until pump has checked the rest
        if not forward and not before.at_rest:
            self._checked, self._recheck = False, None  # a hold brakes off the path the check followed
        self._holding = not forward
        after = self._state = fly(before, self._fields.params(), dt_s, forward=forward)
        out = self._out.copy()
        out[self._pose] = self._rounded((after.x, after.y, after.z, after.yaw))
        velocity = np.zeros_like(out)
        velocity[self._pose] = (*after.velocity, after.wz)
        if len(self._rotors):
            rotors = self._rotor_outputs(before, after, dt_s)
            velocity[self._rotors] = (rotors - out[self._rotors]) / dt_s
            out[self._rotors] = rotors
        settled = not len(self._rotors) or bool(np.all(self._out[self._rotors] == out[self._rotors]))
        self._out = out
        finished = forward and after.finished and settled if motion is Motion.FORWARD else after.at_rest
        return StepResult(position=out, velocity=velocity, finished=finished)

    def _rounded(self, pose: tuple[float, float, float, float]) -> FloatArray:
        """The pose, brought inside the ranges where float rounding left it a hair outside; a pose further out
        (which a checked flight never reaches) is sent as it is, for the limits layer to refuse."""
        wanted = np.array(pose)
        low, high = self.axes.min_pos[self._pose], self.axes.max_pos[self._pose]
        inside = np.clip(wanted, low, high)
        rounding = ROUNDING * np.maximum(1.0, np.abs(np.where(wanted > high, high, low)))
        out: FloatArray = np.where(np.abs(inside - wanted) <= rounding, inside, wanted)
        return out

    def pump(self, budget_s: float) -> None:
        """Check the rest of the flight from where a hold left the drone at rest, a little in each tick's slack."""
        state = self._state
        if self._checked or self._blocked is not None or state is None or self._job is None or not state.at_rest:
            return
        if self._recheck is None:  # reset by anything that changes the state or the parameters
            self._recheck = walk(state, self._fields.params(), self._bounds)
        deadline = time.perf_counter() + budget_s
        try:
            while time.perf_counter() < deadline:
                next(self._recheck)
        except StopIteration as done:
            result: PathCheck = done.value
            self._recheck = None
            if result.excursion is None:
                self._checked, self._end_s = True, state.t_s + result.duration_s
            else:
                self._blocked = (f"{self._describe(result.excursion)}: it hovers; `tetherctl drone set` or "
                                 "`drone land` flies on, `stop` ends the flight")
                log.warning("drone: the flight cannot go on from where it was held: %s", self._blocked)

    def _rotor_outputs(self, before: FlightState, after: FlightState, dt_s: float) -> FloatArray:
        b, a = before.velocity, after.velocity
        accel = (a[0] - b[0]) / dt_s, (a[1] - b[1]) / dt_s, (a[2] - b[2]) / dt_s
        yaw_share = self._mix * (after.wz - before.wz) / dt_s / math.radians(self._fields.yaw_accel_deg_s2)
        wanted = np.array(rotor_speeds(after.rotor, accel, yaw_share, len(self._rotors)))
        # Within the rotors' own acceleration limit, so the limits layer never has to hold them back.
        step = self.axes.max_speed[self._rotors] * ROTOR_MARGIN * dt_s
        previous = self._out[self._rotors]
        rotors: FloatArray = np.clip(np.clip(wanted, previous - step, previous + step),
                                     self.axes.min_pos[self._rotors], self.axes.max_pos[self._rotors])
        return rotors

    def progress(self) -> tuple[float, float, float]:
        if self._state is None or self._job is None:
            return 0.0, 0.0, 0.0
        return self._state.t_s, max(self._end_s, self._state.t_s), 0.0 if self._state.at_rest else 1.0

    # ----- status, topics and methods ----------------------------------------------------------------------

    def snapshot(self) -> dict[str, Any]:
        if self._state is None:
            return {}
        s = self._state
        return {"stage": int(s.stage), "stage_name": s.stage.name.lower(), "altitude_mm": round(s.z, 3),
                "speed_mm_s": round(s.speed, 3), "heading_deg": round(math.degrees(s.yaw), 3),
                **({"blocked": self._blocked} if self._blocked is not None else {})}

    def topics(self) -> dict[str, Callable[[], dict[str, Any]]]:
        return {"pose": self._pose_sample}

    def _pose_sample(self) -> dict[str, Any]:
        if self._state is None:
            return {"flight": None}
        s = self._state
        return {"t": s.t_s, "stage": int(s.stage), "stage_name": s.stage.name.lower(),
                "position_mm": [s.x, s.y, s.z], "yaw_rad": s.yaw, "velocity_mm_s": list(s.velocity),
                "yaw_rate_rad_s": s.wz, "rotors_rad_s": self._out[self._rotors].tolist()}

    def _result(self) -> FlightResult:
        stage = self._state.stage if self._state is not None else Stage.CLIMB
        return FlightResult(flight=self._fields, stage=int(stage), stage_name=stage.name.lower())

    def methods(self) -> dict[str, PlannerMethod]:
        async def set_flight(params: BaseModel) -> BaseModel:
            assert isinstance(params, FlightUpdate)
            fields = self._merged(self._fields, params.model_dump(exclude_none=True), "drone.set")
            if self._state is not None and self._job is not None:
                # Checked and applied between two ticks, so the flight goes on from the very state checked.
                self._go_on(self._state, fields, "drone.set")
            self._fields = fields
            return self._result()

        async def land(params: BaseModel) -> BaseModel:
            if self._state is None or self._job is None:
                raise JobError("no flight loaded: with the drone idle, `tetherctl drone land` loads a landing")
            self._go_on(landing(self._state), self._fields.model_copy(update={"finish": "land"}), "drone.land")
            return self._result()

        return {
            "drone.set": PlannerMethod(FlightUpdate, FlightResult, "control",
                                       "change flight parameters now (the flight goes on with them)", set_flight),
            "drone.land": PlannerMethod(NoParams, FlightResult, "control",
                                        "brake, descend and land the flight under way", land),
        }
