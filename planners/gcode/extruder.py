"""What the extruder axis does for a point on the path.

The path carries the program's E (physical mm, as the interpreter counts it). The extruder axis follows it shifted
by ``shift_mm``, which is set in place whenever a job starts or rejoins its path (as G92 would: the filament is
where it is, never driven to a number), so a restart after a power loss, where the axis comes back at 0, pushes no
filament. Over path already printed (reverse, and the way forward again up to where reverse began) the axis holds
instead of following: reverse never runs the filament backwards over the printed length, and going forward again
never extrudes twice over plastic already laid. While reversing it retracts ``retract_mm`` once, and primes the
same amount before extruding again.

Distances are along the path from the job's start (mm), the measure the planner reports progress in.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tether.planners.gcode.ramp import OffsetRamp

#: Distance (mm) under which the cursor counts as at the printed front, not behind it.
FRONT_EPS_MM = 1e-9


@dataclass
class ExtruderMap:
    retract_mm: float
    shift_mm: float = 0.0  # axis E = path E + shift, where the path is printed for the first time
    front_mm: float = 0.0  # the furthest distance printed so far
    front_e_mm: float = 0.0  # the path's E there
    retract: OffsetRamp = field(default_factory=lambda: OffsetRamp(1))  # 0, or -retract_mm when retracted

    def place(self, axis_e_mm: float, distance_mm: float, path_e_mm: float,
              front: tuple[float, float] | None = None) -> None:
        """The axis is at ``axis_e_mm`` with the cursor ``distance_mm`` along the path (the path's E there is
        ``path_e_mm``); ``front`` is (distance, path E) of the printed front when it lies ahead of the cursor."""
        if front is None or front[0] <= distance_mm:
            front = (distance_mm, path_e_mm)
        self.front_mm, self.front_e_mm = front
        self.shift_mm = axis_e_mm - float(self.retract.value[0]) - self.front_e_mm

    def printing(self, distance_mm: float) -> bool:
        """The cursor is at the printed front (not over path already printed)."""
        return distance_mm >= self.front_mm - FRONT_EPS_MM

    def axis(self, distance_mm: float, path_e_mm: float, path_e_rate: float) -> tuple[float, float]:
        """The axis' setpoint and rate for the cursor at ``distance_mm``, where the path's E is ``path_e_mm``
        moving at ``path_e_rate``; moves the printed front on."""
        ramp = float(self.retract.value[0]), float(self.retract.speed[0])
        if not self.printing(distance_mm):
            return self.front_e_mm + self.shift_mm + ramp[0], ramp[1]
        if distance_mm > self.front_mm:
            self.front_mm, self.front_e_mm = distance_mm, path_e_mm
        return path_e_mm + self.shift_mm + ramp[0], path_e_rate + ramp[1]

    def step_retract(self, dt_s: float, retracted: bool | None, max_speed: float, max_accel: float) -> None:
        """Head for retracted (True), primed (False) or stay (None), within the given limits."""
        if retracted is not None:
            self.retract.target = np.array([-self.retract_mm if retracted else 0.0])
        self.retract.step(dt_s, max_speed, max_accel)

    @property
    def primed(self) -> bool:
        return self.retract.settled and float(self.retract.value[0]) == 0.0

    def record(self) -> dict[str, float]:
        """What the journal keeps to place the extruder again after a restart."""
        return {"front_mm": self.front_mm, "front_e_mm": self.front_e_mm,
                "retracted_mm": -float(self.retract.value[0])}
