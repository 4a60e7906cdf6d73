"""The Transport contract (after ros2_control's hardware components and python-can's Bus).

Lifecycle: closed -> opening -> active -> faulted -> closed. ``write`` and ``feedback`` run inside the tick and
must never block: a transport queues its batch and returns; its own I/O runs on the event loop outside the tick.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import Any, ClassVar

from pydantic import BaseModel

from tether.daemon.settings import AxisSettings, Settings
from tether.planners.base import FloatArray


class LinkState(StrEnum):
    CLOSED = "closed"
    OPENING = "opening"
    ACTIVE = "active"
    FAULTED = "faulted"


@dataclass(frozen=True)
class AxisBinding:
    """One axis as a transport sees it: its name, device address and settings (for unit conversion)."""

    name: str
    address: int | str | None
    settings: AxisSettings


def bound_axes(axes: Mapping[str, AxisSettings], transport: str) -> list[tuple[int, AxisBinding]]:
    """(index in settings order, binding) of every axis whose settings name ``transport``."""
    return [(i, AxisBinding(name, axis.address, axis)) for i, (name, axis) in enumerate(axes.items())
            if axis.transport == transport]


@dataclass(frozen=True)
class WireBudget:
    """What a link can carry: the highest loop rate at which each tick's setpoints fit, counting the feedback
    and housekeeping traffic the devices send on the same wire. ``detail`` shows the arithmetic."""

    max_rate_hz: float
    detail: str


class Simulator(ABC):
    """A simulated device that speaks a transport's real wire protocol (``tetherd --sim``)."""

    #: Faults it can be told to show (``sim.inject``): name -> what it does. ``clear`` ends them all.
    FAULTS: ClassVar[Mapping[str, str]] = {}

    @abstractmethod
    async def start(self) -> BaseModel:
        """Bring the simulated device up; return the transport options that reach it (a pty path, a bus)."""

    @abstractmethod
    async def stop(self) -> None: ...

    def inject(self, fault: str, address: int | str | None = None, value: float | None = None) -> str:
        """Show a fault from FAULTS on the device at ``address`` (None: every device); returns what was done.
        Raises ValueError naming what is wrong with the request."""
        raise ValueError(f"{type(self).__name__} injects no faults")

    def state(self) -> dict[str, Any]:
        """What the simulated devices show now, for tests and operators (``sim.state``): plain JSON values."""
        return {}


class TransportError(Exception):
    """A transport that cannot open or has failed; the message says which device and why."""


class Transport(ABC):
    Options: ClassVar[type[BaseModel]]
    #: The devices can hold each axis at a force instead of a position (calibration's collect): the transport
    #: implements ``hold_tension`` and ``hold_position``.
    TORQUE_MODE: ClassVar[bool] = False

    def __init__(self, name: str, options: BaseModel, axes: Sequence[AxisBinding]) -> None:
        self.name = name
        self.options = options
        self.axes = tuple(axes)
        self.state = LinkState.CLOSED
        self.reason: str | None = None

    @property
    def kind(self) -> str:
        return type(self).__name__

    def _fail(self, reason: str) -> None:
        """Mark the link faulted; the machine sees it on its next tick and stops in a controlled way."""
        if self.state is not LinkState.FAULTED:
            self.state = LinkState.FAULTED
            self.reason = reason

    @abstractmethod
    async def open(self) -> None:
        """Bring the devices up (closed -> opening -> active). Raises TransportError naming the device."""

    @abstractmethod
    async def close(self) -> None:
        """Leave the devices safe (idle) and release the link."""

    @abstractmethod
    def write(self, position: FloatArray, velocity: FloatArray, dt_s: float) -> None:
        """Queue this tick's setpoints for this transport's axes (in binding order). Never blocks."""

    @abstractmethod
    def feedback(self) -> tuple[FloatArray, FloatArray]:
        """Latest measured position and velocity of each axis (NaN where nothing was received yet)."""

    @abstractmethod
    def estop(self) -> None:
        """Cut the drives now. Never blocks."""

    def hold_tension(self, tensions_n: FloatArray) -> None:
        """Every axis of this transport holds its cable at ``tensions_n`` (N): torque mode. Never blocks."""
        raise TransportError(f"{self.name}: a {self.kind} transport has no torque mode")

    def hold_position(self, position: FloatArray) -> None:
        """Back from torque mode to position control, holding ``position`` (axis units). Never blocks."""
        raise TransportError(f"{self.name}: a {self.kind} transport has no torque mode")

    def wire_budget(self) -> WireBudget | None:
        """The link's capacity; None when it has no wire (an in-process simulation)."""
        return None

    @classmethod
    def validate_axes(cls, options: BaseModel, axes: Sequence[AxisBinding]) -> list[tuple[str, str]]:
        """(field, reason) for each axis this transport cannot drive (addresses, unit maps), checked with the
        settings so that a bad file is refused naming the field. A field is under the transport's options
        unless it starts with ``axes.``."""
        return []

    @classmethod
    def simulator(cls, name: str, options: BaseModel, axes: Sequence[AxisBinding],
                  settings: Settings | None = None) -> Simulator | None:
        """A protocol-level simulator of this transport's devices for ``tetherd --sim``; None: use ``sim``.
        ``settings`` is the whole machine, for simulators that model more than the link (the servos' physics)."""
        return None

    @classmethod
    def simulated_device(cls, axis: AxisSettings) -> dict[str, Any]:
        """What of an axis' settings its simulated device is built from: a change to anything here starts a new
        simulator at a reload, a change elsewhere keeps the running one (with the state its devices are in)."""
        return axis.model_dump(mode="json")

    async def recover(self) -> None:
        """After ``clear``: bring a faulted or e-stopped link back. Default: close, then open again."""
        await self.close()
        await self.open()
