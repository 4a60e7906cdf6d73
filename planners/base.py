"""The Planner contract: what the daemon asks of every planner.

A planner turns (time, motion request, feedback) into joint-space setpoints. It never does I/O inside ``step``:
slow work (reading and parsing a program) happens in ``prepare``, which the daemon runs in a worker thread, and the
prepared job becomes current at a tick boundary through ``begin``.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from enum import Enum
from typing import Any, ClassVar

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel

from tether.protocol.messages import Access

FloatArray = npt.NDArray[np.float64]


class Motion(Enum):
    """What the state machine wants from the planner this tick."""

    FORWARD = "forward"  # running
    HOLD = "hold"  # paused or stopping: decelerate along the path and hold
    REVERSE = "reverse"  # reversing: retrace the executed path


@dataclass(frozen=True)
class AxisSpec:
    """The axes a planner drives, in settings order, with their limits in axis units (mm or rad)."""

    names: tuple[str, ...]
    units: tuple[str, ...]
    min_pos: FloatArray
    max_pos: FloatArray
    home: FloatArray
    max_speed: FloatArray
    max_accel: FloatArray
    #: Per axis: "linear", "rotary", "continuous" (turns without end; an angle is taken modulo 2π) or "velocity"
    #: (the setpoint is a speed). Empty for a spec built by hand: every axis is positional.
    kinds: tuple[str, ...] = ()

    @property
    def wraps(self) -> npt.NDArray[np.bool_]:
        """Which axes turn without end."""
        return np.array([kind == "continuous" for kind in self.kinds] or [False] * len(self.names), dtype=bool)

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"no axis named {name!r}") from None


@dataclass(frozen=True)
class Feedback:
    """The latest measured state of every axis (NaN where a transport has nothing yet)."""

    position: FloatArray
    velocity: FloatArray


@dataclass(frozen=True)
class StepResult:
    position: FloatArray  # setpoint per axis, axis units
    velocity: FloatArray  # velocity feed-forward per axis, axis units per second
    finished: bool = False  # the job ended, a stop came to rest, or reverse reached the job's start
    estop: str | None = None  # the program asks for an emergency stop (G-code M112), with why


class JobError(Exception):
    """A program that cannot run, with where it went wrong when known."""

    def __init__(self, message: str, *, line: int | None = None, data: dict[str, Any] | None = None) -> None:
        super().__init__(message)
        self.line = line
        self.data = data or {}


@dataclass(frozen=True)
class JobSource:
    """A program to prepare: a file the daemon may read, or inline text."""

    name: str
    path: str | None = None
    text: str | None = None


class Job(ABC):
    """A prepared program. Immutable once prepared; progress lives in the planner."""

    name: str
    duration_s: float

    @abstractmethod
    def summary(self) -> dict[str, Any]: ...


@dataclass(frozen=True)
class PlannerMethod:
    """An RPC method a planner adds to the protocol (e.g. ``walk``). The handler runs on the event loop, between
    ticks, so it may change planner state directly."""

    params: type[BaseModel]
    result: type[BaseModel]
    access: Access
    summary: str
    handler: Callable[[BaseModel], Awaitable[BaseModel]]


class Planner(ABC):
    #: The planner's settings model, validated from ``[planner.options]``.
    Options: ClassVar[type[BaseModel]]

    def __init__(self, options: BaseModel, axes: AxisSpec) -> None:
        self.options = options
        self.axes = axes

    @classmethod
    def check_axes(cls, options: BaseModel, axes: AxisSpec) -> list[tuple[str, str]]:
        """Disagreements between validated options and the machine's axes, as (field under ``planner.options``,
        reason). Checked with the rest of the settings, so a file where they disagree is refused whole."""
        return []

    @abstractmethod
    def prepare(self, source: JobSource) -> Job:
        """Read and plan a program (off the tick). Raises JobError naming what is wrong."""

    @abstractmethod
    def begin(self, job: Job, position: FloatArray) -> None:
        """Make ``job`` current, starting from the axes' present setpoints (tick boundary)."""

    @abstractmethod
    def rejoin(self, position: FloatArray) -> None:
        """Re-plan the rest of the current job from ``position`` (where the axes stopped after a fault or an
        e-stop), keeping its progress: what was done is not done again."""

    def restore(self, job: Job, position: FloatArray, record: dict[str, Any]) -> None:
        """Make ``job`` current from a journal record (a ``snapshot`` taken before a crash), so that it continues
        where it was interrupted. Raises JobError when the record does not fit the job."""
        raise JobError("this planner cannot resume a job from the journal")

    @classmethod  # noqa: B027 - optional hook, nothing to do by default
    def warm(cls) -> None:
        """Import now what ``prepare`` will need that the module does not import itself (the preflight worker
        calls it as it starts, so that the first load does not wait for it)."""

    def pump(self, budget_s: float) -> None:  # noqa: B027 - optional hook, nothing to do by default
        """Work ahead between ticks (on the event loop, outside the tick) for at most about ``budget_s``: a
        streaming planner reads and plans the next part of its program here."""

    @abstractmethod
    def unload(self) -> None:
        """Forget the current job."""

    @property
    @abstractmethod
    def job(self) -> Job | None: ...

    @abstractmethod
    def step(self, dt_s: float, motion: Motion, feedback: Feedback) -> StepResult:
        """Advance by ``dt_s`` seconds and return this tick's setpoints. Pure computation: no I/O, no blocking."""

    @abstractmethod
    def progress(self) -> tuple[float, float, float]:
        """(path time reached in s at speed factor 1, job duration in s, current path rate)."""

    def set_speed(self, factor: float) -> float:
        """Change the speed factor; returns the factor in force (a planner may cap it). Default: unsupported."""
        raise JobError("this planner has no speed factor")

    @property
    def speed_factor(self) -> float:
        return 1.0

    def set_extrude(self, factor: float) -> float:
        """Change the extrude factor (M221); returns the factor in force. Default: unsupported."""
        raise JobError("this planner has no extrude factor")

    def snapshot(self) -> dict[str, Any]:
        """Planner-specific status for ``status`` and the journal."""
        return {}

    def methods(self) -> dict[str, PlannerMethod]:
        return {}

    def topics(self) -> dict[str, Callable[[], dict[str, Any]]]:
        """Extra subscription topics (e.g. ``scan``): name -> sampler, called between ticks at the subscribers'
        rate, never inside the tick."""
        return {}

    def reconfigure(self, options: BaseModel) -> None:
        """Apply changed options at a tick boundary (the daemon has checked live-ness)."""
        self.options = options
