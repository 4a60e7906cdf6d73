"""What the extruder axis does for a point on the path.

The path carries the program's E (physical mm, as the interpreter counts it). At the printed front the extruder axis
adds the path's E increments, each times the live extrude factor (M221) in force when it is laid: a new factor
scales what is extruded from then on, never what already ran, so the axis never jumps. While the path's E moves the
factor ramps to a new value (its step in E speed would be a step the limits layer cannot follow); while it does not,
it takes the new value at once. ``base_mm``, the axis at the printed front, is set in place whenever a job starts or
rejoins its path (as G92 would: the filament is where it is, never driven to a number), so a restart after a power
loss, where the axis comes back at 0, pushes no filament. Over path already printed (reverse, and the way forward
again up to where reverse began) the axis holds instead of following: reverse never runs the filament backwards over
the printed length, and going forward again never extrudes twice over plastic already laid. While reversing it
retracts ``retract_mm`` once, and primes the same amount before extruding again.

Distances are along the path from the job's start (mm), the measure the planner reports progress in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from tether.planners.gcode.ramp import OffsetRamp

#: Distance (mm) under which the cursor counts as at the printed front, not behind it.
FRONT_EPS_MM = 1e-9


@dataclass
class ExtruderMap:
    retract_mm: float
    base_mm: float = 0.0  # the axis' E at the printed front, the retraction aside
    front_mm: float = 0.0  # the furthest distance printed so far
    front_e_mm: float = 0.0  # the path's E there
    factor: float = 1.0  # the extrude factor in force (ramping to factor_target)
    factor_target: float = 1.0
    moving: bool = False  # the axis followed a moving E at the last step
    retract: OffsetRamp = field(default_factory=lambda: OffsetRamp(1))  # 0, or -retract_mm when retracted

    def place(self, axis_e_mm: float, distance_mm: float, path_e_mm: float,
              front: tuple[float, float] | None = None) -> None:
        """The axis is at ``axis_e_mm`` with the cursor ``distance_mm`` along the path (the path's E there is
        ``path_e_mm``); ``front`` is (distance, path E) of the printed front when it lies ahead of the cursor."""
        if front is None or front[0] <= distance_mm:
            front = (distance_mm, path_e_mm)
        self.front_mm, self.front_e_mm = front
        self.base_mm = axis_e_mm - float(self.retract.value[0])

    def printing(self, distance_mm: float) -> bool:
        """The cursor is at the printed front (not over path already printed)."""
        return distance_mm >= self.front_mm - FRONT_EPS_MM

    def axis(self, distance_mm: float, path_e_mm: float, path_e_rate: float, factor_step: float = math.inf
             ) -> tuple[float, float]:
        """The axis' setpoint and rate for the cursor at ``distance_mm``, where the path's E is ``path_e_mm``
        moving at ``path_e_rate``; moves the printed front on. The factor moves at most ``factor_step`` toward
        its target in this step while the axis follows a moving E, and all the way otherwise."""
        ramp = float(self.retract.value[0]), float(self.retract.speed[0])
        printing = self.printing(distance_mm)
        self.moving = printing and (path_e_rate != 0.0 or (distance_mm > self.front_mm and
                                                           path_e_mm != self.front_e_mm))
        change = self.factor_target - self.factor
        self.factor = self.factor + math.copysign(min(abs(change), factor_step), change) if self.moving \
            else self.factor_target
        if not printing:
            return self.base_mm + ramp[0], ramp[1]
        if distance_mm > self.front_mm:
            self.base_mm += self.factor * (path_e_mm - self.front_e_mm)
            self.front_mm, self.front_e_mm = distance_mm, path_e_mm
        return self.base_mm + self.factor * (path_e_mm - self.front_e_mm) + ramp[0], \
            self.factor * path_e_rate + ramp[1]

    def set_factor(self, factor: float) -> None:
        """Head for ``factor``: at once while the filament stands (the machine may not step again before it
        moves), else ramped by ``axis``."""
        self.factor_target = factor
        if not self.moving:
            self.factor = factor

    def step_retract(self, dt_s: float, retracted: bool | None, max_speed: float, max_accel: float) -> None:
        """Head for retracted (True), primed (False) or stay (None), within the given limits."""
        if retracted is not None:
            self.retract.target = np.array([-self.retract_mm if retracted else 0.0])
        self.retract.step(dt_s, max_speed, max_accel)

    @property
    def primed(self) -> bool:
        return self.retract.settled and float(self.retract.value[0]) == 0.0

    def record(self) -> dict[str, float]:
        """What the journal keeps to place the extruder again after a restart (the factor is kept beside it)."""
        return {"front_mm": self.front_mm, "front_e_mm": self.front_e_mm,
                "retracted_mm": -float(self.retract.value[0]), "factor": self.factor}
