"""Settings: one TOML file, validated whole by pydantic before anything changes.

Every field name carries its unit. Fields marked ``live`` may change while a job runs (they apply at the next tick
boundary); every other field needs the machine idle, and a reload that changes one during a job is refused.
"""

from __future__ import annotations

import math
import re
import tomllib
import typing
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal, NamedTuple

from pydantic import BaseModel, ConfigDict, Field, ValidationError, ValidationInfo, field_validator, model_validator

from tether.daemon.access import group_id, user_id

LIVE: dict[str, Any] = {"live": True}
#: Accepted at any time, but only read at start-up: the reply says a restart is needed.
RESTART: dict[str, Any] = {"live": True, "restart": True}


class Model(BaseModel):
    """Base for every settings table: unknown keys are errors (a key nobody reads is a typo), types are strict
    (``rate_hz = "250"`` and ``max_mm = true`` are errors, not coerced; an integer is a fine float) and numbers
    are finite (TOML can write ``inf`` and ``nan``)."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False)


class MachineSection(Model):
    # Not live: the job journal belongs to the machine by name, and a rename mid-job would orphan it.
    name: str = Field("tether", description="names the machine, its journal file and its status lines")
    description: str = Field("", json_schema_extra=LIVE)


class LoopSection(Model):
    rate_hz: float = Field(250.0, ge=50.0, le=1000.0, description="motion loop rate")
    uvloop: bool = Field(True, description="run the event loop on uvloop", json_schema_extra=RESTART)
    gc_in_slack: bool = Field(True, description="collect garbage between ticks, never inside one")
    spin_us: Annotated[float, Field(ge=0.0, le=5000.0)] | Literal["auto"] = Field(
        "auto", json_schema_extra=LIVE,
        description="wake this long before each deadline (at most half a period) and poll the event loop until "
        "it; 'auto' learns it from how late this machine wakes. Costs CPU, keeps serving clients")
    idle_rate_hz: float = Field(10.0, ge=5.0, le=1000.0, json_schema_extra=LIVE,
                                description="tick rate while nothing moves (no spin); any command brings back "
                                "rate_hz at once. Must keep each link's watchdog fed (the relay's watchdog_ms)")
    core_nice: int = Field(-10, ge=-20, le=19, json_schema_extra=RESTART,
                           description="nice value of the real-time core's process where permitted (root, "
                           "CAP_SYS_NICE or the unit's LimitNICE=): below tetherd's 0 and the preflight worker's 5, "
                           "the tick wins the CPU from the soft side; refused, it stays at 0")
    realtime_priority: int = Field(0, ge=0, le=99, json_schema_extra=RESTART,
                                   description="run the real-time core SCHED_FIFO at this priority with its memory "
                                   "locked (needs CAP_SYS_NICE and CAP_IPC_LOCK, as the unit's realtime.conf "
                                   "grants); 0: ordinary scheduling")


class ServerSection(Model):
    max_frame_bytes: int = Field(1 << 20, ge=1024, le=64 << 20, json_schema_extra=LIVE)
    max_connections: int = Field(256, ge=1, le=4096, json_schema_extra=LIVE)
    status_rate_hz: float = Field(20.0, gt=0.0, le=1000.0, json_schema_extra=LIVE)
    # Access control and limits (tether.daemon.access): checked at every request, so a reload applies at once.
    control_users: list[str] = Field(default_factory=list, json_schema_extra=LIVE,
                                     description="users (names or uids) who may move the machine and change settings")
    control_groups: list[str] = Field(default_factory=list, json_schema_extra=LIVE)
    read_users: list[str] = Field(default_factory=list, json_schema_extra=LIVE,
                                  description="users who may query, subscribe and plan, but move nothing")
    read_groups: list[str] = Field(default_factory=list, json_schema_extra=LIVE)
    others: Literal["none", "read"] = Field("read", json_schema_extra=LIVE,
                                            description="what a peer named nowhere may do (root and the daemon's "
                                            "own user always have control)")
    max_requests_per_s: float = Field(1000.0, gt=0.0, le=1e6, json_schema_extra=LIVE,
                                      description="per connection, after a burst; estop is never limited")
    request_burst: int = Field(2000, ge=1, le=1_000_000, json_schema_extra=LIVE)
    # Back-pressure and fairness (tether.daemon.server): a reload applies to connections already open.
    max_work_ms_per_s: float = Field(200.0, gt=0.0, le=1000.0, json_schema_extra=LIVE,
                                     description="CPU time one connection's requests may take a second on the "
                                     "event loop, as measured, after a burst of work_burst_ms; estop is never "
                                     "limited")
    work_burst_ms: float = Field(1000.0, gt=0.0, le=60_000.0, json_schema_extra=LIVE)
    max_in_flight_requests: int = Field(16, ge=1, le=4096, json_schema_extra=LIVE,
                                        description="requests one connection may have running; at the cap tetherd "
                                        "runs no more of its requests and soon stops reading it (estop excepted)")
    max_connections_per_uid: int = Field(64, ge=1, le=4096, json_schema_extra=LIVE,
                                         description="connections one user may hold (root and the daemon's own "
                                         "user excepted)")
    reserved_control_connections: int | None = Field(
        None, ge=0, le=4095, json_schema_extra=LIVE, description="of max_connections, slots only peers with "
        "control access may take, so that an estop always finds one (default: a quarter, at most 16)")
    idle_timeout_s: float = Field(600.0, gt=0.0, le=86_400.0, json_schema_extra=LIVE,
                                  description="a connection that sends nothing, has nothing running and no "
                                  "subscription for this long is closed")
    slow_reader_timeout_s: float = Field(10.0, gt=0.0, le=3600.0, json_schema_extra=LIVE,
                                         description="a peer that takes none of the output waiting for it for this "
                                         "long is dropped")
    socket_group: str | None = Field(None, json_schema_extra=RESTART,
                                     description="group of the socket the daemon binds itself (mode 0660)")
    max_program_bytes: int = Field(512 << 20, ge=1024, le=1 << 40, json_schema_extra=LIVE,
                                   description="largest program file `load` accepts, checked before any of it is read")
    program_dirs: list[str] = Field(default_factory=list, json_schema_extra=LIVE,
                                    description="folders `load` may read programs from (relative to the settings "
                                    "file); empty: the settings file's own folder")

    @field_validator("control_users", "read_users", "control_groups", "read_groups")
    @classmethod
    def _names_exist(cls, names: list[str], info: ValidationInfo) -> list[str]:
        lookup = user_id if info.field_name and info.field_name.endswith("users") else group_id
        for name in names:
            lookup(name)
        return names

    @field_validator("socket_group")
    @classmethod
    def _socket_group_exists(cls, name: str | None) -> str | None:
        if name is not None:
            group_id(name)
        return name

    @field_validator("reserved_control_connections")
    @classmethod
    def _reserve_leaves_room(cls, reserved: int | None, info: ValidationInfo) -> int | None:
        total = info.data.get("max_connections")
        if reserved is not None and total is not None and reserved >= total:
            raise ValueError(f"must be below max_connections ({total})")
        return reserved

    @property
    def control_reserve(self) -> int:
        """Connection slots kept for control peers."""
        if self.reserved_control_connections is not None:
            return self.reserved_control_connections
        return min(16, self.max_connections // 4)


class JournalSection(Model):
    path: str | None = Field(None, json_schema_extra=RESTART,
                             description="the job journal file (default: $STATE_DIRECTORY/<machine>.journal, else "
                             "$XDG_STATE_HOME/tether/<machine>.journal)")
    interval_s: float = Field(0.2, gt=0.0, le=60.0, description="how often a running job's progress is written "
                              "(and at once on every state change)", json_schema_extra=LIVE)


class RecorderSection(Model):
    """The flight recorder: every job, and a rolling buffer of the last minutes outside jobs, as MCAP files."""

    enabled: bool = Field(True, json_schema_extra=RESTART)
    path: str | None = Field(None, description="the recordings folder (default: recordings/ beside the journal)",
                             json_schema_extra=RESTART)
    buffer_minutes: float = Field(10.0, gt=0.0, le=24 * 60.0, json_schema_extra=LIVE,
                                  description="outside jobs, how much of the recent past is kept")
    segment_s: float = Field(60.0, ge=1.0, le=3600.0, json_schema_extra=LIVE,
                             description="outside jobs, the length of one buffer file")
    max_file_mb: float = Field(512.0, ge=1.0, le=1 << 20, json_schema_extra=LIVE,
                               description="a job's file is continued in a new part beyond this size")
    max_total_mb: float = Field(4096.0, ge=1.0, le=1 << 24, json_schema_extra=LIVE,
                                description="the oldest recordings are deleted beyond this total")
    keep_days: float = Field(30.0, gt=0.0, le=36500.0, json_schema_extra=LIVE,
                             description="job recordings older than this are deleted")
    flush_s: float = Field(1.0, ge=0.05, le=60.0, json_schema_extra=LIVE,
                           description="how often the file is flushed: what a crash or kill -9 can lose at most")
    planner_rate_hz: float = Field(25.0, gt=0.0, le=1000.0, json_schema_extra=LIVE,
                                   description="how often the planner's topics (nozzle, feet, scan) are recorded")
    queue_ticks: int = Field(5000, ge=100, le=1_000_000, json_schema_extra=RESTART,
                             description="snapshots waiting for the writer beyond which they are dropped (counted)")


class FoxgloveSection(Model):
    """The live Foxglove WebSocket server: the recorder's channels, read-only."""

    enabled: bool = Field(False, json_schema_extra=RESTART)
    host: str = Field("127.0.0.1", description="the address to listen on (localhost: this machine only)",
                      json_schema_extra=RESTART)
    port: int = Field(8765, ge=0, le=65535, description="0: any free port (logged)", json_schema_extra=RESTART)
    rate_hz: float = Field(30.0, gt=0.0, le=1000.0, json_schema_extra=LIVE,
                           description="how often joint states and the scene are sent live")


class LoggingSection(Model):
    level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = Field("INFO", json_schema_extra=LIVE)


class Limits(NamedTuple):
    low: float
    high: float
    home: float
    max_speed: float
    max_accel: float
    tracking_tolerance: float


class _AxisLimits(Model):
    """What every axis has; the subclasses name the fields in their unit."""

    UNIT: ClassVar[str]
    transport: str = "sim"
    address: int | str | None = None

    turns_at_zero: float = Field(0.0, description="motor position in turns where the axis is at 0 (devices "
                                 "commanded in turns)")

    def turns_per_unit(self) -> float:
        """Motor turns per mm or per rad, gearing included."""
        return float(getattr(self, f"turns_per_{self.UNIT}"))

    def limits(self) -> Limits:
        """The axis' limits in its unit, whatever that unit is."""
        u = self.UNIT
        return Limits(*(float(getattr(self, name)) for name in (
            f"min_{u}", f"max_{u}", f"home_{u}", f"max_speed_{u}_s", f"max_accel_{u}_s2", f"max_tracking_error_{u}")))

    @model_validator(mode="after")
    def _range(self) -> _AxisLimits:
        low, high, home = self.limits()[:3]
        if not low < high:
            raise ValueError(f"min_{self.UNIT} ({low}) must be below max_{self.UNIT} ({high})")
        if not low <= home <= high:
            raise ValueError(f"home_{self.UNIT} ({home}) must lie within [{low}, {high}]")
        return self


class Spool(Model):
    """A winch drum whose winding radius grows with the cable wound on it (spool build-up). The cable packs in
    square layers across the drum's width, so the radius with ``w`` mm wound is sqrt(r0² + w d² / (π W))."""

    drum_radius_mm: float = Field(gt=0.0, description="bare drum radius")
    cable_diameter_mm: float = Field(gt=0.0)
    width_mm: float = Field(gt=0.0, description="width of the drum the cable winds across")
    wound_at_zero_mm: float = Field(ge=0.0, description="cable on the drum when the axis reads 0 mm; each mm the "
                                                        "axis grows comes off the drum")
    gear_ratio: float = Field(1.0, gt=0.0, description="motor turns per drum turn")


class LinearAxis(_AxisLimits):
    """An axis measured in millimetres (a cable length, a carriage)."""

    UNIT = "mm"
    kind: Literal["linear"] = "linear"
    min_mm: float
    max_mm: float
    home_mm: float = 0.0
    max_speed_mm_s: float = Field(gt=0.0)
    max_accel_mm_s2: float = Field(gt=0.0)
    max_tracking_error_mm: float = Field(1.0, gt=0.0)
    turns_per_mm: float = Field(1.0, gt=0.0, description="motor turns per mm of travel, gearing included (ignored "
                                                         "with a spool)")
    spool: Spool | None = Field(None, description="winch drum with spool build-up: mm of cable to motor turns")

    @model_validator(mode="after")
    def _spool_holds_the_cable(self) -> LinearAxis:
        if self.spool is not None and self.spool.wound_at_zero_mm < self.max_mm:
            raise ValueError(f"spool.wound_at_zero_mm ({self.spool.wound_at_zero_mm}) must be at least max_mm "
                             f"({self.max_mm}): the drum cannot pay out more cable than it holds")
        return self


class RotaryAxis(_AxisLimits):
    """An axis measured in radians (a servo joint, a lidar head)."""

    UNIT = "rad"
    kind: Literal["rotary"] = "rotary"
    min_rad: float
    max_rad: float
    home_rad: float = 0.0
    max_speed_rad_s: float = Field(gt=0.0)
    max_accel_rad_s2: float = Field(gt=0.0)
    max_tracking_error_rad: float = Field(0.05, gt=0.0)
    turns_per_rad: float = Field(1.0 / (2.0 * 3.141592653589793), gt=0.0,
                                 description="motor turns per rad of the joint, gearing included")


class ContinuousAxis(_AxisLimits):
    """A rotary axis that turns without end (a lidar head, a drone's yaw): no travel limits; a requested angle is
    taken modulo 2π and reached the short way round. The output stays continuous (it counts whole turns), so a
    device in position mode never spins back a turn at the wrap. Speed and acceleration limits still hold."""

    UNIT = "rad"
    kind: Literal["continuous"] = "continuous"
    home_rad: float = 0.0
    max_speed_rad_s: float = Field(gt=0.0)
    max_accel_rad_s2: float = Field(gt=0.0)
    max_tracking_error_rad: float = Field(0.05, gt=0.0)
    turns_per_rad: float = Field(1.0 / (2.0 * math.pi), gt=0.0,
                                 description="motor turns per rad of the joint, gearing included")

    def limits(self) -> Limits:
        return Limits(-math.inf, math.inf, self.home_rad, self.max_speed_rad_s, self.max_accel_rad_s2,
                      self.max_tracking_error_rad)


class VelocityAxis(_AxisLimits):
    """A speed-commanded axis (a drone rotor): the setpoint is a speed in rad/s. Its limits are stated in the
    setpoint's own terms, so the limits layer treats it like any axis: the speed must lie in the range (refused
    otherwise), and it changes no faster than ``max_accel_rad_s2`` (the setpoint's own rate of change)."""

    UNIT = "rad_s"
    kind: Literal["velocity"] = "velocity"
    max_speed_rad_s: float = Field(gt=0.0)
    max_accel_rad_s2: float = Field(gt=0.0)
    reversible: bool = Field(False, description="may turn both ways (range ±max_speed_rad_s, else 0..max)")
    max_tracking_error_rad_s: float = Field(10.0, gt=0.0)
    turns_per_rad: float = Field(1.0 / (2.0 * math.pi), gt=0.0,
                                 description="motor turns per rad of the rotor, gearing included")

    def turns_per_unit(self) -> float:
        return self.turns_per_rad  # turns/s per rad/s

    #: A speed's rate of change may go from zero to its limit this fast (one tick at the fastest loop rate), so
    #: only ``max_accel_rad_s2`` binds it in practice; a finite bound keeps every planner's arithmetic finite.
    RAMP_S: ClassVar[float] = 1e-3

    def limits(self) -> Limits:
        low = -self.max_speed_rad_s if self.reversible else 0.0
        return Limits(low, self.max_speed_rad_s, 0.0, self.max_accel_rad_s2, self.max_accel_rad_s2 / self.RAMP_S,
                      self.max_tracking_error_rad_s)


AxisSettings = LinearAxis | RotaryAxis | ContinuousAxis | VelocityAxis
Axis = Annotated[AxisSettings, Field(discriminator="kind")]


class TransportSection(Model):
    """One transport instance. ``kind`` picks the implementation (entry point ``tether.transports``); the
    implementation validates ``options`` with its own model."""

    kind: str
    options: dict[str, Any] = Field(default_factory=dict)


class PlannerSection(Model):
    """``kind`` picks the planner (entry point ``tether.planners``); it validates ``options`` itself."""

    kind: str = "sweep"
    options: dict[str, Any] = Field(default_factory=dict)


class KlippySection(Model):
    """Klipper's API server protocol on a second Unix socket (tether.daemon.klippy), for Moonraker."""

    enabled: bool = Field(False, json_schema_extra=RESTART, description="serve the Klippy API socket")
    socket: str = Field("klippy_uds", json_schema_extra=RESTART,
                        description="its path (relative to the settings file); Moonraker's "
                        "[server] klippy_uds_address")
    socket_group: str | None = Field(None, json_schema_extra=RESTART,
                                     description="group of the socket (mode 0660); who may do what is "
                                     "server.control_* / read_*, as on tether's own socket")
    gcodes_dir: str | None = Field(None, json_schema_extra=LIVE,
                                   description="Moonraker's gcodes folder (relative to the settings file): "
                                   "SDCARD_PRINT_FILE loads from it; it must be one of server.program_dirs")
    status_rate_hz: float = Field(4.0, gt=0.0, le=50.0, json_schema_extra=LIVE,
                                  description="status updates a second at most, to the subscribed client")
    console_feed_mm_s: float = Field(25.0, gt=0.0, le=1000.0, json_schema_extra=LIVE,
                                     description="feed of a console move that names none (G1 without F)")

    @field_validator("socket_group")
    @classmethod
    def _group_exists(cls, name: str | None) -> str | None:
        if name is not None:
            group_id(name)
        return name


class Settings(Model):
    machine: MachineSection = MachineSection()
    loop: LoopSection = LoopSection()
    server: ServerSection = ServerSection()
    logging: LoggingSection = LoggingSection()
    journal: JournalSection = JournalSection()
    recorder: RecorderSection = RecorderSection()
    foxglove: FoxgloveSection = FoxgloveSection()
    planner: PlannerSection = PlannerSection()
    klippy: KlippySection = KlippySection()
    transports: dict[str, TransportSection] = Field(
        default_factory=lambda: {"sim": TransportSection(kind="sim")})
    axes: dict[str, Axis] = Field(min_length=1)

    @model_validator(mode="after")
    def _axes_use_known_transports(self) -> Settings:
        for name, axis in self.axes.items():
            if axis.transport not in self.transports:
                known = ", ".join(sorted(self.transports)) or "none"
                raise ValueError(f"axes.{name}.transport: no transport named {axis.transport!r} (known: {known})")
        if self.klippy.enabled and self.planner.kind != "gcode":
            raise ValueError(f"klippy.enabled: the Klippy API serves a printer (planner.kind = \"gcode\"), not "
                             f"planner.kind = {self.planner.kind!r}")
        return self


class SettingsError(Exception):
    """A settings file that cannot be used. ``errors`` lists (field path, reason)."""

    def __init__(self, source: str, errors: list[tuple[str, str]]) -> None:
        self.source = source
        self.errors = errors
        detail = "; ".join(f"{path}: {reason}" if path else reason for path, reason in errors)
        super().__init__(f"{source}: {detail}")


#: The tags pydantic puts in an error's location for the member of a union it tried: an axis' kind, or a type
#: ("constrained-float", "literal['auto']", "int"). No settings field is named so.
AXIS_KINDS = frozenset(str(cls.model_fields["kind"].default) for cls in typing.get_args(AxisSettings))
_UNION_TAG = re.compile(r".*[-\[].*|int|float|str|bool|none")


def _field_path(loc: tuple[int | str, ...]) -> str:
    """The dotted path of the field an error is about, without the union tags pydantic adds (the user wrote
    ``axes.cable1.max_mm``, not ``axes.cable1.linear.max_mm``)."""
    parts = [str(part) for part in loc]
    if len(parts) > 2 and parts[0] == "axes" and parts[2] in AXIS_KINDS:
        del parts[2]
    return ".".join(part for i, part in enumerate(parts) if i < 2 or not _UNION_TAG.fullmatch(part))


def _errors(exc: ValidationError) -> list[tuple[str, str]]:
    """(field, reason) per field: the reasons of the members of one union are joined into one entry."""
    errors: dict[str, list[str]] = {}
    for error in exc.errors():
        errors.setdefault(_field_path(error["loc"]), []).append(error["msg"])
    return [(path, " or ".join(dict.fromkeys(reasons))) for path, reasons in errors.items()]


def parse_settings(data: dict[str, Any], source: str = "<settings>") -> Settings:
    """Validate a settings mapping, including the planner's and transports' own options."""
    try:
        settings = Settings.model_validate(data)
    except ValidationError as exc:
        raise SettingsError(source, _errors(exc)) from None
    from tether.daemon.plugins import validate_plugin_options  # late: plugins import settings

    errors = validate_plugin_options(settings)
    if errors:
        raise SettingsError(source, errors)
    return settings


def load_settings(path: Path) -> Settings:
    """Read and validate the whole file; raises SettingsError naming the file, field and reason."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise SettingsError(str(path), [("", f"cannot read: {exc.strerror}")]) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SettingsError(str(path), [("", f"not valid TOML: {exc}")]) from None
    return parse_settings(data, str(path))


def simulated(settings: Settings, replaced: dict[str, TransportSection] | None = None) -> Settings:
    """The same machine for ``tetherd --sim``: the transports in ``replaced`` take that section (a real transport
    pointed at its protocol simulator), every other one becomes the ``sim`` transport."""
    sim = {name: (replaced or {}).get(name, TransportSection(kind="sim")) for name in settings.transports}
    return settings.model_copy(update={"transports": sim})


def _flags(model: type[BaseModel], name: str) -> dict[str, Any]:
    extra = model.model_fields[name].json_schema_extra
    return extra if isinstance(extra, dict) else {}


def changed_fields(old: BaseModel, new: BaseModel, prefix: str = "") -> Iterator[tuple[str, dict[str, Any]]]:
    """Yield (dotted path, flags) for every leaf that differs between two settings of the same model; flags
    are the field's ``live`` / ``restart`` markers."""
    for name in type(old).model_fields:
        before, after = getattr(old, name), getattr(new, name)
        if before == after:
            continue
        path = f"{prefix}{name}"
        if isinstance(before, BaseModel) and type(before) is type(after):
            yield from changed_fields(before, after, path + ".")
        else:
            yield path, _flags(type(old), name)


def with_value(settings: Settings, dotted: str, value: Any) -> Settings:
    """A copy of ``settings`` with one field replaced, validated whole (for ``set`` on a settings path)."""
    data = settings.model_dump(mode="python")
    node: Any = data
    parts = dotted.split(".")
    for part in parts[:-1]:
        if not isinstance(node, dict) or part not in node:
            raise SettingsError("set", [(dotted, "no such settings field")])
        node = node[part]
    if not isinstance(node, dict) or parts[-1] not in node:
        raise SettingsError("set", [(dotted, "no such settings field")])
    node[parts[-1]] = value
    return parse_settings(data, "set")
