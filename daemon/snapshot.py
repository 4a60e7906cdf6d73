"""What the real-time core tells tetherd after each tick: one plain, picklable record of the machine.

The soft side (status, subscriptions, the journal, systemd) reads only these, never the core's objects, so
nothing it does can reach into a tick.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from tether.protocol.states import State


@dataclass(frozen=True, slots=True)
class JobView:
    id: int  # a new number each time the core makes a job current
    name: str
    path: str | None
    duration_s: float
    summary: dict[str, Any]


@dataclass(frozen=True, slots=True)
class Snapshot:
    tick: int
    t: float  # time.monotonic() when the tick ran
    started_ns: int  # when the tick began (monotonic ns): the systemd watchdog follows the core's ticks
    state: State
    reason: str | None
    idle: bool  # no job and nothing moving
    at_rest: bool
    position: list[float]
    velocity: list[float]
    feedback_position: list[float | None]
    feedback_velocity: list[float | None]
    job: JobView | None
    progress: tuple[float, float, float]  # path time reached, duration, rate
    speed_factor: float
    planner: dict[str, Any]
    loop: dict[str, Any]  # LoopStats fields, refreshed a few times a second
    transports: list[dict[str, Any]]  # TransportStatus fields, refreshed with the loop figures
    rate_hz: float  # the loop rate a moving machine runs at
    dropped: int = 0  # snapshots the core could not hand over (tetherd was not reading, or a catch-up tick ran first)
    samples: dict[str, dict[str, Any]] = field(default_factory=dict)  # planner topics due this tick
    #: What the planner asked for before the limits layer (None: the tick held or braked): the limiter's action
    #: is requested - position.
    requested: list[float] | None = None
    #: Calibration: the cables are held at this tension (N, torque mode); None: position control.
    tension_n: float | None = None
