"""The typed messages of every method: params and result models, and the notification a subscriber receives.

`METHODS` is the registry that the server dispatches on, `tetherctl schema` prints, and the client validates
against. Planners add their own entries at run time (see tether.planners.base.PlannerMethod).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator, model_validator
from pydantic_core import PydanticCustomError

from tether.protocol.states import Event, State
from tether.protocol.summaries import SUMMARIES


class Message(BaseModel):
    """Params: a key the daemon does not know is an error (a typo must not be ignored), and so is a number that
    is not finite (JSON has none, but 1e400 overflows to one)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


def first_non_finite(value: Any, path: str = "") -> str | None:
    """The dotted path of the first infinite or NaN float in a JSON value (``value`` itself: ""), else None.
    The server refuses such params by that path, whatever the method's model says of the field."""
    if isinstance(value, float):
        return None if math.isfinite(value) else path
    children = value.items() if isinstance(value, dict) else enumerate(value) if isinstance(value, list) else ()
    for key, child in children:
        found = first_non_finite(child, f"{path}.{key}" if path else str(key))
        if found is not None:
            return found
    return None


class Result(BaseModel):
    """Results and notifications: a client ignores fields a newer daemon adds."""

    model_config = ConfigDict(extra="ignore")


class NoParams(Message):
    pass


class Empty(Result):
    pass


# ----- state changes -------------------------------------------------------------------------------------------


class TransitionResult(Result):
    state: State = Field(description="the state after the event")
    previous: State = Field(description="the state before the event")


class EstopResult(TransitionResult):
    cut_at_s: float = Field(description="when the core cut the drives, on the host's CLOCK_MONOTONIC (Python's "
                            "time.monotonic()): a client on the same host measures the e-stop's latency with it")


class EstopParams(Message):
    reason: str = Field("estop requested", max_length=500)


class ResumeParams(Message):
    from_journal: bool = Field(False, description="continue an interrupted job from its journal (plain resume in "
                               "ready does the same for it)")


# ----- jobs ----------------------------------------------------------------------------------------------------


class LoadParams(Message):
    path: str | None = Field(None, description="program file, read by the daemon")
    program: str | None = Field(None, max_length=1 << 20, description="program text sent inline")
    name: str | None = Field(None, max_length=200)

    @model_validator(mode="after")
    def _one_source(self) -> LoadParams:
        if (self.path is None) == (self.program is None):
            raise ValueError("give exactly one of path and program")
        return self


class JobInfo(Result):
    name: str
    duration_s: float = Field(description="estimated duration at speed factor 1")
    summary: dict[str, Any] = Field(default_factory=dict, description="planner-specific facts about the job")


# ----- status --------------------------------------------------------------------------------------------------


class LoopStats(Result):
    rate_hz: float
    period_us: float
    ticks: int
    late_ticks: int = Field(description="ticks that started after their deadline plus the late threshold")
    skipped_ticks: int = Field(description="ticks dropped because the loop fell more than a period behind")
    skipped_off_cpu: int = Field(0, description="of the skipped ticks, those the loop fell behind on while its "
                                 "process was off the CPU (not scheduled, or blocked in a system call), not "
                                 "running its own work: the host's doing, where the rest are the process' own")
    lateness_p50_us: float
    lateness_p99_us: float
    lateness_max_us: float
    work_p50_us: float
    work_p99_us: float
    work_max_us: float
    gc_collections: int = Field(description="collections run between ticks")
    gc_in_tick: int = Field(description="collections that happened inside a tick (should stay 0)")
    event_loop: str
    wake_p99_us: float = Field(0.0, description="p99 of how late the timer wakes the loop after it was armed")
    spin_us: float = Field(0.0, description="how early before each deadline the loop wakes and polls")
    resting: bool = Field(False, description="nothing moves: the loop ticks at loop.idle_rate_hz (period_us) "
                          "without spinning, until the next command")


class JobStatus(Result):
    name: str
    progress: float = Field(ge=0.0, le=1.0)
    elapsed_s: float = Field(description="path time reached, at speed factor 1")
    duration_s: float
    speed_factor: float
    rate: float = Field(description="current path rate: 1 is nominal speed forward, negative is reverse")


class AxisStatus(Result):
    name: str
    unit: str
    setpoint: float
    velocity: float
    feedback: float | None


class TransportStatus(Result):
    name: str
    kind: str
    state: str
    reason: str | None
    max_rate_hz: float | None = Field(None, description="the highest loop rate its link carries (none: no wire)")
    wire_budget: str | None = Field(None, description="the arithmetic behind max_rate_hz")


class SettingsStatus(Result):
    source: str
    loaded_at: float = Field(description="wall-clock time of the last successful load (unix seconds)")
    last_error: str | None = Field(description="why the last reload was refused, if it was")


class StatusResult(Result):
    machine: str
    state: State
    reason: str | None = Field(description="why the machine is in fault or estop")
    allowed: list[Event] = Field(description="events the current state accepts")
    job: JobStatus | None
    loop: LoopStats
    axes: list[AxisStatus]
    transports: list[TransportStatus]
    settings: SettingsStatus
    planner: dict[str, Any]
    uptime_s: float
    interrupted: str | None = Field(None, description="a job interrupted by a crash or power loss, loaded and "
                                                      "waiting for `resume --from-journal` (or why it cannot be)")
    tension_n: float | None = Field(None, description="calibration: the cables are held at this tension (N, torque "
                                                      "mode); none: position control")


# ----- settings ------------------------------------------------------------------------------------------------


#: The speed factors `set speed_factor` accepts; a planner may cap the upper end lower (the reply says). Below the
#: floor a job would crawl for days while it says running (5e-324 once did).
MIN_SPEED_FACTOR = 0.01
MAX_SPEED_FACTOR = 100.0


class SetParams(Message):
    path: str = Field(min_length=1, max_length=200,
                      description="speed_factor, extrude_factor, or a dotted settings field such as logging.level")
    value: Any = Field(description=f"speed_factor: a number from {MIN_SPEED_FACTOR:g} to {MAX_SPEED_FACTOR:g}; "
                                   "extrude_factor: a number within the planner's bounds (min_extrude_factor, "
                                   "max_extrude_factor and the extruder's limits; the error names the one broken)")

    @field_validator("value")
    @classmethod
    def _speed_factor_in_range(cls, value: Any, info: ValidationInfo) -> Any:
        if info.data.get("path") == "extrude_factor":
            if not isinstance(value, int | float) or isinstance(value, bool) or not math.isfinite(value):
                raise PydanticCustomError("extrude_factor", "extrude_factor must be a number, got {got}",
                                          {"got": repr(value)[:40]})
            return float(value)  # its bounds are the planner's
        if info.data.get("path") != "speed_factor":
            return value  # a settings field: the settings model checks it
        number = isinstance(value, int | float) and not isinstance(value, bool)
        if not number or not MIN_SPEED_FACTOR <= value <= MAX_SPEED_FACTOR:
            raise PydanticCustomError("speed_factor", "speed_factor must be a number from {low} to {high}, got "
                                      "{got}", {"low": MIN_SPEED_FACTOR, "high": MAX_SPEED_FACTOR,
                                               "got": repr(value)[:40]})
        return float(value)


class SetResult(Result):
    path: str
    value: Any


class SettingsGetResult(Result):
    source: str
    settings: dict[str, Any]


class ReloadResult(Result):
    source: str
    changed: list[str]
    restart_needed: list[str] = Field(default_factory=list, description="changed fields read only at start-up")


# ----- subscriptions -------------------------------------------------------------------------------------------


class SubscribeParams(Message):
    topics: list[str] = Field(min_length=1)
    rate_hz: float = Field(10.0, gt=0.0, le=1000.0, description="at most this many samples a second per topic")


class SubscribeResult(Result):
    subscription: int
    topics: list[str]


class UnsubscribeParams(Message):
    subscription: int


class Notification(Result):
    """Sent as the params of method ``notify``: one sample of a topic."""

    subscription: int
    topic: str
    sample: dict[str, Any]
    missed: int = Field(description="samples coalesced away since the previous one on this topic")


class PingResult(Result):
    monotonic_s: float = Field(description="the daemon's monotonic clock, for latency checks")


# ----- calibration ---------------------------------------------------------------------------------------------


class CalibrateTensionParams(Message):
    tension_n: float | None = Field(None, gt=0.0, le=1000.0, description="each cable's tension, N (default: the "
                                    "settings' planner.options.calibration.tension_n)")


class CalibrateTensionResult(Result):
    cables: list[str] = Field(description="the axes now held at a tension")
    tension_n: float
    transports: list[str] = Field(description="the transports whose drives are in torque mode")


class CalibrateReleaseResult(Result):
    released: bool = Field(description="false: the cables were not tensioned")
    state: State


class CalibrateSampleParams(Message):
    name: str | None = Field(None, max_length=200, description="the sample's name, as the samples file keeps it")
    settle_s: float | None = Field(None, gt=0.0, le=60.0, description="how long the readings must stay still; they "
                                   "are averaged over it (default: calibration.settle_s)")
    still_mm: float | None = Field(None, gt=0.0, le=10.0, description="how far each cable's average may drift "
                                   "between the window's halves (default: calibration.still_mm)")
    timeout_s: float = Field(60.0, gt=0.0, le=3600.0, description="give up when the pose is not still by then")


class CalibrateSampleResult(Result):
    name: str | None
    cables: list[str]
    readings_mm: list[float] = Field(description="each cable's encoder reading, mm, averaged over the still window")
    spread_mm: list[float] = Field(description="each cable's standard deviation over the window")
    count: int = Field(description="feedback samples averaged")
    waited_s: float = Field(description="how long the pose took to be still")


# ----- schema --------------------------------------------------------------------------------------------------


class SchemaResult(Result):
    methods: dict[str, dict[str, Any]]
    notification: dict[str, Any]


Access = Literal["read", "control"]


@dataclass(frozen=True)
class MethodSpec:
    params: type[BaseModel]
    result: type[BaseModel]
    access: Access
    summary: str


METHODS: dict[str, MethodSpec] = {
    "ping": MethodSpec(NoParams, PingResult, "read", SUMMARIES["ping"]),
    "status": MethodSpec(NoParams, StatusResult, "read", SUMMARIES["status"]),
    "load": MethodSpec(LoadParams, JobInfo, "control", SUMMARIES["load"]),
    "start": MethodSpec(NoParams, TransitionResult, "control", SUMMARIES["start"]),
    "pause": MethodSpec(NoParams, TransitionResult, "control", SUMMARIES["pause"]),
    "resume": MethodSpec(ResumeParams, TransitionResult, "control", SUMMARIES["resume"]),
    "reverse": MethodSpec(NoParams, TransitionResult, "control", SUMMARIES["reverse"]),
    "stop": MethodSpec(NoParams, TransitionResult, "control", SUMMARIES["stop"]),
    "estop": MethodSpec(EstopParams, EstopResult, "control", SUMMARIES["estop"]),
    "clear": MethodSpec(NoParams, TransitionResult, "control", SUMMARIES["clear"]),
    "set": MethodSpec(SetParams, SetResult, "control", SUMMARIES["set"]),
    "settings.get": MethodSpec(NoParams, SettingsGetResult, "read", SUMMARIES["settings.get"]),
    "reload": MethodSpec(NoParams, ReloadResult, "control", SUMMARIES["reload"]),
    "subscribe": MethodSpec(SubscribeParams, SubscribeResult, "read", SUMMARIES["subscribe"]),
    "unsubscribe": MethodSpec(UnsubscribeParams, Empty, "read", SUMMARIES["unsubscribe"]),
    "schema": MethodSpec(NoParams, SchemaResult, "read", SUMMARIES["schema"]),
    "calibrate.tension": MethodSpec(CalibrateTensionParams, CalibrateTensionResult, "control",
                                    SUMMARIES["calibrate.tension"]),
    "calibrate.release": MethodSpec(NoParams, CalibrateReleaseResult, "control", SUMMARIES["calibrate.release"]),
    "calibrate.sample": MethodSpec(CalibrateSampleParams, CalibrateSampleResult, "read",
                                   SUMMARIES["calibrate.sample"]),
}


def schema_of(methods: dict[str, MethodSpec]) -> SchemaResult:
    return SchemaResult(
        methods={
            name: {
                "summary": spec.summary,
                "access": spec.access,
                "params": spec.params.model_json_schema(),
                "result": spec.result.model_json_schema(),
            }
            for name, spec in sorted(methods.items())
        },
        notification=Notification.model_json_schema(),
    )
