"""Axis units (mm, rad) to motor turns and back, for devices commanded in turns (ODrive). The one place this
conversion happens: planners and the limits layer work in axis units, transports convert at the edge.

Most axes are linear: ``turns = turns_at_zero + turns_per_unit * position``. A winch with spool build-up is not:
its winding radius grows with the cable on the drum, so a turn pays out more cable when the drum is full. For a
drum of bare radius r0, cable diameter d and width W, with w mm wound the radius is r(w) = sqrt(r0² + k w),
k = d² / (π W), and the drum has turned theta(w) = (r(w) - r0) / (π k) times since it was empty.

Paying out cable turns the motor forward (its turns grow: ``turns_per_mm`` is positive, and so is a spool's
rate), so a winch holds its cable at a tension T with the torque that reels it in, a negative one:
-T / (2π · turns per m of cable), the tension times the drum's radius where the cable leaves it, over the gear.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from tether.daemon.settings import AxisSettings, LinearAxis
from tether.daemon.transports.base import AxisBinding
from tether.planners.base import FloatArray

#: mm per m, for turns per mm of cable to turns per m in the torque a tension makes.
MM_PER_M = 1000.0


class TurnsMap:
    """Axis position and velocity <-> motor turns and turns/s, for a transport's bindings."""

    def __init__(self, axes: Sequence[AxisBinding]) -> None:
        self.scale = np.array([a.settings.turns_per_unit() for a in axes], dtype=float)
        self.offset = np.array([a.settings.turns_at_zero for a in axes], dtype=float)
        spools = [a.settings.spool if isinstance(a.settings, LinearAxis) else None for a in axes]
        self.spooled = np.array([s is not None for s in spools])
        r0 = np.array([s.drum_radius_mm if s else 1.0 for s in spools])
        self._r0 = r0
        self._k = np.array([s.cable_diameter_mm ** 2 / (math.pi * s.width_mm) if s else 1.0 for s in spools])
        self._w0 = np.array([s.wound_at_zero_mm if s else 0.0 for s in spools])
        self._gear = np.array([s.gear_ratio if s else 1.0 for s in spools])

    def _radius(self, wound: FloatArray) -> FloatArray:
        radius: FloatArray = np.sqrt(self._r0 ** 2 + self._k * np.maximum(wound, 0.0))
        return radius

    def _drum_turns(self, wound: FloatArray) -> FloatArray:
        turns: FloatArray = (self._radius(wound) - self._r0) / (math.pi * self._k)
        return turns

    def to_turns(self, position: FloatArray, velocity: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Axis position and velocity -> motor turns and turns/s."""
        turns = self.offset + self.scale * position
        turns_s = self.scale * velocity
        if self.spooled.any():
            wound = self._w0 - position
            # Paying out cable (position up) unwinds the drum: the motor turns forward.
            spool_turns = self.offset + self._gear * (self._drum_turns(self._w0) - self._drum_turns(wound))
            spool_rate = self._gear * velocity / (2.0 * math.pi * self._radius(wound))
            turns = np.where(self.spooled, spool_turns, turns)
            turns_s = np.where(self.spooled, spool_rate, turns_s)
        return turns, turns_s

    def from_turns(self, turns: FloatArray, turns_s: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Motor turns and turns/s -> axis position and velocity."""
        position = (turns - self.offset) / self.scale
        velocity = turns_s / self.scale
        if self.spooled.any():
            drum = self._drum_turns(self._w0) - (turns - self.offset) / self._gear
            radius = self._r0 + math.pi * self._k * drum
            wound = (radius ** 2 - self._r0 ** 2) / self._k
            position = np.where(self.spooled, self._w0 - wound, position)
            velocity = np.where(self.spooled, turns_s / self._gear * 2.0 * math.pi * radius, velocity)
        return position, velocity

    def _turns_per_m(self, position_mm: FloatArray) -> FloatArray:
        """Motor turns per m of cable paid out at ``position_mm``."""
        _, turns_per_mm = self.to_turns(position_mm, np.ones(len(self.scale)))
        per_m: FloatArray = turns_per_mm * MM_PER_M
        return per_m

    def reel_in_torque_nm(self, position_mm: FloatArray, tensions_n: FloatArray) -> FloatArray:
        """The motor torque (N m) that holds each cable at ``tensions_n`` (N) with the axes at ``position_mm``:
        toward reeling in, the tension times the drum's radius where the cable leaves it (over the gear)."""
        torque: FloatArray = -np.asarray(tensions_n, dtype=float) / (2.0 * math.pi * self._turns_per_m(position_mm))
        return torque

    def tension_n(self, position_mm: FloatArray, torque_nm: FloatArray) -> FloatArray:
        """The tension (N) a motor torque holds each cable at (``reel_in_torque_nm``'s inverse); none from a torque
        that pays out."""
        tension: FloatArray = np.maximum(-np.asarray(torque_nm, dtype=float) * 2.0 * math.pi
                                         * self._turns_per_m(position_mm), 0.0)
        return tension


def turns_device(axis: AxisSettings) -> dict[str, Any]:
    """What a simulated motor that counts turns is built from: not the axis' unit map or home, so that a new one of
    the same axes (``calibrate apply``) reads the same winches otherwise and their simulator (its true machine,
    where its motors are) carries on."""
    return axis.model_dump(mode="json", exclude={"turns_at_zero", "turns_per_mm", "home_mm"})
