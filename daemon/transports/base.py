"""The Transport contract (after ros2_control's hardware components and python-can's Bus).

Lifecycle: closed -> opening -> active -> faulted -> closed. ``write`` and ``feedback`` run inside the tick and
must never block: a transport queues its batch and returns; its own I/O runs on the event loop outside the tick.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import ClassVar

from pydantic import BaseModel

from tether.daemon.settings import LinearAxis, RotaryAxis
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
    settings: LinearAxis | RotaryAxis


class TransportError(Exception):
    """A transport that cannot open or has failed; the message says which device and why."""


class Transport(ABC):
    Options: ClassVar[type[BaseModel]]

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

    async def recover(self) -> None:
        """After ``clear``: bring a faulted or e-stopped link back. Default: close, then open again."""
        await self.close()
        await self.open()
