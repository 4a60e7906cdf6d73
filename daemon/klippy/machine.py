"""What the Klippy endpoint knows of the printer on the soft side: its geometry (for positions and tensions from
the snapshot's cable lengths), the console's modal state, and the print job Moonraker started."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from tether.daemon.settings import Settings
from tether.daemon.snapshot import Snapshot
from tether.planners.gcode.options import GcodeOptions
from tether.planners.gcode.tension import TensionCheck
from tether.protocol.states import LATCHED, MOVING, State


class Geometry:
    """The effector from the cable lengths (forward kinematics, the live trims taken off), in the G-code frame
    (machine frame less planner.options.origin_mm), and the lightest cable tensions that hold it there."""

    def __init__(self, settings: Settings) -> None:
        self.options = GcodeOptions.model_validate(settings.planner.options)
        names = list(settings.axes)
        self.cable_index = [names.index(c) for c in self.options.cables]
        extruder = self.options.extruder_axis
        self.extruder_index = names.index(extruder) if extruder else None
        self.origin_mm = np.array(self.options.origin_mm, dtype=float)
        self._cables = self.options.geometry()
        self._tension = TensionCheck(self._cables, self.options.tension())
        self._guess = np.array(self.options.home_mm, dtype=float)

    def lengths_mm(self, snap: Snapshot) -> list[float]:
        return [snap.position[i] for i in self.cable_index]

    def effector_mm(self, snap: Snapshot) -> np.ndarray:
        trims = snap.planner.get("trims_mm", {})
        lengths = np.array([snap.position[i] - float(trims.get(c, 0.0))
                            for i, c in zip(self.cable_index, self.options.cables, strict=True)])
        machine = self._cables.position_of(lengths, self._guess)
        self._guess = machine  # the next snapshot is close: a step or two of Gauss-Newton
        result: np.ndarray = machine - self.origin_mm
        return result

    def speed_mm_s(self, snap: Snapshot, effector_mm: np.ndarray) -> float:
        """The effector's speed from the cables' speeds (least squares through the same Jacobian as the forward
        kinematics: a cable shortens as fast as the effector moves toward its anchor)."""
        rates = np.array([snap.velocity[i] for i in self.cable_index])
        jacobian = -self._cables.directions(effector_mm + self.origin_mm)
        velocity, *_ = np.linalg.lstsq(jacobian, rates, rcond=None)
        return float(np.linalg.norm(velocity))

    def e_mm(self, snap: Snapshot) -> float:
        return snap.position[self.extruder_index] if self.extruder_index is not None else 0.0

    def tensions_n(self, effector_mm: np.ndarray) -> tuple[list[float], bool]:
        held = self._tension.lightest(effector_mm + self.origin_mm)
        return [round(float(t), 3) for t in held.tensions_n], bool(held.feasible)


@dataclass
class Modal:
    """The console's G-code state between scripts, as Klipper's gcode_move keeps it."""

    absolute_coordinates: bool = True
    absolute_extrude: bool = True
    homing_origin_mm: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0, 0.0])  # G92, per axis
    feed_mm_s: float = 25.0
    speed_factor: float = 1.0  # M220: applied to each job this endpoint starts
    extrude_factor: float = 1.0  # M221: applied to console extrusion
    message: str | None = None  # M117


@dataclass
class PrintJob:
    """The print Moonraker started (SDCARD_PRINT_FILE), followed from the snapshots."""

    filename: str  # as Moonraker names it, relative to its gcodes folder
    path: str
    size_bytes: int
    started_s: float = field(default_factory=time.time)
    job_id: int | None = None  # the core's JobView id once loaded
    state: str = "printing"  # print_stats.state: printing, paused, complete, cancelled, error
    message: str = ""
    cancel_requested: bool = False
    e_start_mm: float | None = None
    filament_used_mm: float = 0.0
    print_duration_s: float = 0.0
    total_duration_s: float = 0.0
    progress: float = 0.0
    file_position: int = 0
    _last_s: float | None = None

    @property
    def active(self) -> bool:
        return self.state in ("printing", "paused")

    def follow(self, snap: Snapshot, progress: float | None, e_mm: float) -> None:
        """The job's state, durations and progress from one snapshot (called at the status rate)."""
        if not self.active:
            return
        now = time.time()
        ours = snap.job is not None and snap.job.id == self.job_id
        if ours:
            if snap.state in LATCHED:
                self.state, self.message = "error", snap.reason or snap.state.value
            elif snap.state is State.PAUSED or (snap.state is State.READY and self.state == "paused"):
                self.state = "paused"
            elif snap.state in MOVING:
                self.state = "printing"
            if progress is not None:
                self.progress = progress
            resume = snap.planner.get("resume")
            if isinstance(resume, dict):
                self.file_position = int(resume.get("offset", self.file_position))
        elif snap.state in LATCHED:
            self.state, self.message = "error", snap.reason or snap.state.value
        else:  # the core unloaded it: it reached its end, or a cancel stopped it
            self.state = "cancelled" if self.cancel_requested else "complete"
            if self.state == "complete":
                self.progress, self.file_position = 1.0, self.size_bytes
        if self.e_start_mm is None:
            self.e_start_mm = e_mm
        self.filament_used_mm = max(self.filament_used_mm, e_mm - self.e_start_mm)
        if self._last_s is not None and self.state == "printing":
            self.print_duration_s += now - self._last_s
        self._last_s = now
        self.total_duration_s = now - self.started_s
