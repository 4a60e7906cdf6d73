"""Calibration's torque mode in the machine: which axes pull instead of holding a position, and the watch the limits
layer keeps on them meanwhile.

While tensioned, the winches hold their cables at a tension and the encoders move with the effector (the operator's
hand, or nothing). The limits layer cannot clamp what it does not command, so it watches what comes back: feedback
outside an axis' travel, or an axis faster than ``max_speed_mm_s``, is a fault, and the machine goes back to holding
position where the encoders are. Meanwhile the setpoints follow the encoders, so leaving torque mode moves nothing.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from tether.daemon.transports.base import LinkState, Transport
from tether.planners.base import AxisSpec, Feedback, FloatArray

#: Speeds are measured over at least this long: one tick's difference of two noisy estimates would be mostly noise.
SPEED_WINDOW_S = 0.05
#: The winches take up their cables' slack as torque mode begins (a jump of the zero errors' size, quickly): the
#: speed bound applies from this long after, the limits throughout, and calibrate.sample reads from then on.
TAKE_UP_S = 0.5


class TensionRefused(Exception):
    """Torque mode cannot be entered now; the message says why."""


class NoTorqueMode(TensionRefused):
    """A transport that drives cables cannot hold them at a tension (``field``: its kind in the settings)."""

    def __init__(self, message: str, field: str) -> None:
        super().__init__(message)
        self.field = field


@dataclass(frozen=True)
class TensionSlot:
    """One transport whose every axis is held at a tension, and which machine axes those are."""

    transport: Transport
    indices: np.ndarray


class Tensioned:
    """The axes in torque mode and the watch on them (limits on their feedback, a speed bound)."""

    def __init__(self, slots: Sequence[TensionSlot], axes: AxisSpec, tension_n: float, max_speed_mm_s: float,
                 position: FloatArray) -> None:
        self.slots = tuple(slots)
        self.indices = np.concatenate([s.indices for s in self.slots])
        self.axes = axes
        self.tension_n = tension_n
        self.max_speed_mm_s = max_speed_mm_s
        self._checkpoint = position[self.indices].copy()
        self._elapsed_s = 0.0
        self._take_up_s = TAKE_UP_S

    def problem(self, feedback: Feedback, dt_s: float) -> str | None:
        """Why the machine must leave torque mode now (a fault's reason), or None."""
        idx = self.indices
        position, velocity = feedback.position[idx], feedback.velocity[idx]
        names = [self.axes.names[i] for i in idx]
        lost = ~np.isfinite(position)
        if lost.any():
            return f"{names[int(np.argmax(lost))]}: no feedback while tensioned"
        low, high = position < self.axes.min_pos[idx], position > self.axes.max_pos[idx]
        if (low | high).any():
            k = int(np.argmax(low | high))
            side, bound = ("below the minimum", self.axes.min_pos[idx][k]) if low[k] else \
                ("above the maximum", self.axes.max_pos[idx][k])
            return f"{names[k]}: feedback {position[k]:.6g} mm {side} {bound:g} mm while tensioned"
        if self._take_up_s > 0.0:
            self._take_up_s -= dt_s
            self._checkpoint = position.copy()
            return None
        speed = np.where(np.isfinite(velocity), np.abs(velocity), 0.0)
        self._elapsed_s += dt_s
        if self._elapsed_s >= SPEED_WINDOW_S:
            speed = np.maximum(speed, np.abs(position - self._checkpoint) / self._elapsed_s)
            self._checkpoint, self._elapsed_s = position.copy(), 0.0
        fast = speed > self.max_speed_mm_s
        if fast.any():
            k = int(np.argmax(fast))
            return (f"{names[k]}: moving at {speed[k]:.0f} mm/s while tensioned (calibration.max_speed_mm_s "
                    f"{self.max_speed_mm_s:g})")
        return None

    @staticmethod
    def slots_for(cables: Sequence[int], axes: AxisSpec, transports: Sequence[tuple[Transport, np.ndarray]]
                  ) -> list[TensionSlot]:
        """The transports that drive ``cables`` (machine axis indices); TensionRefused when one cannot hold a
        tension, is not up, or drives an axis that is not one of them (it would pull too)."""
        wanted = set(int(i) for i in cables)
        slots = []
        for transport, indices in transports:
            mine = [int(i) for i in indices if int(i) in wanted]
            if not mine:
                continue
            if not transport.TORQUE_MODE:
                raise NoTorqueMode(f"transport {transport.name} ({transport.kind}) has no torque mode: its cables "
                                   "cannot be held at a tension (ODrive boards can, over CAN or the Arduino relay: "
                                   "odrive_can, arduino_uart)", f"transports.{transport.name}.kind")
            others = [axes.names[int(i)] for i in indices if int(i) not in wanted]
            if others:
                raise TensionRefused(f"transport {transport.name} also drives {', '.join(others)}, which must not "
                                     "be put in torque mode with the cables")
            if transport.state is not LinkState.ACTIVE:
                raise TensionRefused(f"transport {transport.name} is {transport.state.value}"
                                     + (f": {transport.reason}" if transport.reason else ""))
            slots.append(TensionSlot(transport, np.asarray(indices, dtype=int)))
        missing = wanted - {int(i) for s in slots for i in s.indices}
        if missing:
            raise TensionRefused(f"no transport drives {', '.join(axes.names[i] for i in sorted(missing))}")
        return slots
