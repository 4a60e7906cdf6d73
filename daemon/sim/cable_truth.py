"""The "true" cable machine behind a simulated printer: where its anchors really are, how far each encoder's zero
is off, how stiff its cables are, how noisy its encoders read. It differs from the settings by what the simulator's
options say (``[transports.NAME.options.truth]``), so calibration and flex compensation can be proven without
hardware. Pure math, no I/O.

Frame: the truth is expressed in the calibration gauge's frame (``planners/gcode/calibration.py``): the machine frame
is defined by the floor anchors themselves, as the operator's would be, so a perturbed machine is moved (rigidly)
until its floor anchors' centroid, plane and first anchor's azimuth are where the settings put them.

Physics: the effector keeps its orientation (as the kinematics assume) and hangs in static equilibrium. A cable of
free length l0 and 1 m stiffness k pulls with T = 1000 k / l0 · max(L - l0, 0) toward its anchor, L being the
distance from its attach point; ``pose`` finds where these forces cancel gravity: the minimum of the potential
energy, which is convex in the position (damped Newton from the rigid fit). Rigid cables (no stiffness given)
have no equilibrium of their own when their lengths disagree: the pose is then the least-squares fit of the
lengths, as forward kinematics does.

Winches (``TorqueWinches``, what the ODrive CAN and relay simulators share): a winch in closed loop and torque mode
pays out or reels in until its cable is tight at the tension its torque makes, with the effector held where it hung
when the first of them let go of position control (the operator's hand).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from tether.daemon.settings import Settings
from tether.daemon.sim.truth_options import TruthOptions
from tether.daemon.transports.base import AxisBinding, TransportError
from tether.daemon.transports.units import TurnsMap
from tether.planners.base import FloatArray
from tether.planners.gcode.cables import CableGeometry
from tether.planners.gcode.calibration import Gauge
from tether.planners.gcode.flex import stretch_factor
from tether.planners.gcode.options import GcodeOptions
from tether.planners.gcode.tension import GRAVITY_MM_S2

#: Newton's method stops at this residual force (N), a step this small (mm), or after this many steps.
FORCE_TOLERANCE_N = 1e-7
STEP_TOLERANCE_MM = 1e-9
MAX_NEWTON_STEPS = 60


class TrueMachine:
    def __init__(self, nominal: GcodeOptions, truth: TruthOptions) -> None:
        cables = nominal.cables
        unknown = sorted((set(truth.anchor_error_mm) | set(truth.zero_offset_mm)
                          | set(truth.stiffness_n_per_mm_m if isinstance(truth.stiffness_n_per_mm_m, dict) else ()))
                         - set(cables))
        if unknown:
            raise ValueError(f"truth names cables the planner does not have: {', '.join(unknown)}")
        geometry = nominal.geometry()
        moved = geometry.anchors + np.array([truth.anchor_error_mm.get(c, (0.0, 0.0, 0.0)) for c in cables])
        gauge = Gauge.of(nominal)
        self.cables = cables
        placed, _ = gauge.place(moved - geometry.offsets, geometry.offsets, np.zeros((0, 3)), geometry.anchors,
                                np.array(nominal.home_mm))
        self.geometry = CableGeometry(placed, geometry.offsets)
        self.zero_offset_mm = np.array([truth.zero_offset_mm.get(c, 0.0) for c in cables])
        k = truth.stiffness_n_per_mm_m
        self.stiffness = None if k is None else (
            np.full(len(cables), float(k)) if not isinstance(k, dict) else np.array([k[c] for c in cables]))
        if self.stiffness is not None and len(self.stiffness) != len(cables):
            raise ValueError("truth.stiffness_n_per_mm_m must name every cable, or be one number")
        self.weight_n = (truth.effector_mass_kg or nominal.effector_mass_kg) * GRAVITY_MM_S2 / 1000.0
        self.noise_mm = truth.encoder_noise_mm
        self._rng = np.random.default_rng(truth.seed)
        self.home = np.array(nominal.home_mm, dtype=float)

    def free_lengths(self, readings_mm: FloatArray) -> FloatArray:
        """The cables' true free lengths when their encoders read ``readings_mm`` (the settings' mm)."""
        free: FloatArray = readings_mm - self.zero_offset_mm
        return free

    def pose(self, free_mm: FloatArray, guess: FloatArray | None = None) -> FloatArray:
        """Where the effector hangs when the winches have paid out ``free_mm`` (n,) of each cable."""
        start = self.home if guess is None else guess
        p = self.geometry.position_of(free_mm, start)
        if self.stiffness is None:
            return p
        gain = 1000.0 * self.stiffness / free_mm  # N/mm of each cable
        # The potential energy (cables' strain, gravity) is convex in p: damped Newton with a line search on it.
        # The damping keeps the step finite while every cable is slack (then only gravity pulls).
        damping = 1e-3 * float(gain.sum())
        energy, force = self._energy(p, free_mm, gain), self._force(p, free_mm, gain)
        for _ in range(MAX_NEWTON_STEPS):
            if float(np.max(np.abs(force))) < FORCE_TOLERANCE_N:
                break
            step = np.linalg.solve(damping * np.eye(3) - self._stiffness(p, free_mm, gain), force)
            scale = 1.0
            while scale > 1e-12:
                trial = p + scale * step
                trial_energy = self._energy(trial, free_mm, gain)
                if trial_energy <= energy:
                    break
                scale /= 2.0
            p, energy, force = trial, trial_energy, self._force(trial, free_mm, gain)
            if scale * float(np.max(np.abs(step))) < STEP_TOLERANCE_MM:
                break
        return p

    def _energy(self, p: FloatArray, free_mm: FloatArray, gain: FloatArray) -> float:
        _, lengths = self._toward(p)
        return float(0.5 * np.sum(gain * np.maximum(lengths - free_mm, 0.0) ** 2) + self.weight_n * p[2])

    def _toward(self, p: FloatArray) -> tuple[FloatArray, FloatArray]:
        toward = self.geometry.reach - p[None, :]
        lengths: FloatArray = np.linalg.norm(toward, axis=1)
        unit: FloatArray = toward / lengths[:, None]
        return unit, lengths

    def tensions(self, p: FloatArray, free_mm: FloatArray) -> FloatArray:
        """Each cable's tension (N) with the effector at ``p``."""
        if self.stiffness is None:
            raise ValueError("rigid cables carry no tension the model can tell")
        _, lengths = self._toward(p)
        tension: FloatArray = 1000.0 * self.stiffness / free_mm * np.maximum(lengths - free_mm, 0.0)
        return tension

    def _force(self, p: FloatArray, free_mm: FloatArray, gain: FloatArray) -> FloatArray:
        unit, lengths = self._toward(p)
        tension = gain * np.maximum(lengths - free_mm, 0.0)
        force: FloatArray = unit.T @ tension
        force[2] -= self.weight_n
        return force

    def _stiffness(self, p: FloatArray, free_mm: FloatArray, gain: FloatArray) -> FloatArray:
        """d(force)/dp: each taut cable's axial stiffness along it, and its tension turning it sideways."""
        unit, lengths = self._toward(p)
        taut = lengths > free_mm
        tension = gain * np.maximum(lengths - free_mm, 0.0)
        outer = np.einsum("ni,nj->nij", unit, unit)
        sideways = (np.eye(3)[None, :, :] - outer) * (tension / lengths)[:, None, None]
        matrix: FloatArray = -np.einsum("n,nij->ij", gain * taut, outer) - sideways.sum(axis=0)
        return matrix

    def tight_readings(self, p: FloatArray, tension_n: float | FloatArray) -> FloatArray:
        """What the encoders read when every winch, in torque mode, holds its cable at ``tension_n`` with the
        effector at ``p`` (held there): the free length that stretches to the distance, plus zero and noise."""
        _, lengths = self._toward(p)
        tension = np.broadcast_to(np.asarray(tension_n, dtype=float), lengths.shape)
        free = lengths if self.stiffness is None else lengths / stretch_factor(tension, self.stiffness)
        noise = self._rng.normal(0.0, self.noise_mm, len(free)) if self.noise_mm > 0.0 else 0.0
        readings: FloatArray = free + self.zero_offset_mm + noise
        return readings


class TorqueWinches:
    """A transport's winches (its axes, in binding order; every cable of the true machine among them) on the true
    machine: where those in torque mode bring their motors, and where the effector is."""

    def __init__(self, name: str, truth: TrueMachine, axes: Sequence[AxisBinding]) -> None:
        names = [a.name for a in axes]
        missing = [c for c in truth.cables if c not in names]
        if missing:
            raise ValueError(f"{name}: a true machine needs every cable on this transport ({', '.join(missing)} are "
                             "not)")
        self.truth = truth
        self.turns = TurnsMap(axes)  # the settings the machine was built on: its motors' turns keep their meaning
        self.order = np.array([names.index(c) for c in truth.cables])
        self.held: FloatArray | None = None  # where the effector is held while winches are in torque mode

    def _readings(self, position_turns: FloatArray) -> FloatArray:
        readings, _ = self.turns.from_turns(position_turns, np.zeros(len(position_turns)))
        return readings

    def pull(self, position_turns: FloatArray, torque_nm: FloatArray, pulling: np.ndarray) -> FloatArray:
        """Each motor's position (turns) once the winches in torque mode (``pulling``) have their cables tight at
        the tension ``torque_nm`` makes; the others stay where they are."""
        if not pulling.any():
            self.held = None
            return position_turns
        readings = self._readings(position_turns)
        if self.held is None:
            self.held = self.truth.pose(self.truth.free_lengths(readings[self.order]))
        tension = self.turns.tension_n(readings, torque_nm)
        tight = readings.copy()
        tight[self.order] = self.truth.tight_readings(self.held, tension[self.order])
        turns, _ = self.turns.to_turns(tight, np.zeros(len(tight)))
        moved: FloatArray = np.where(pulling, turns, position_turns)
        return moved

    def effector_mm(self, position_turns: FloatArray) -> FloatArray:
        """Where the effector is with the motors at ``position_turns``: held, or hanging on the cables."""
        if self.held is not None:
            return self.held
        return self.truth.pose(self.truth.free_lengths(self._readings(position_turns)[self.order]))


def machine_for(settings: Settings | None, transport: str, truth: TruthOptions) -> TrueMachine:
    """The true machine a simulated transport's ``truth`` options describe: the G-code planner's geometry, moved."""
    if settings is None or settings.planner.kind != "gcode":
        raise TransportError(f"transports.{transport}.options.truth: a true machine needs the G-code planner's "
                             "settings (its anchors)")
    try:
        return TrueMachine(GcodeOptions.model_validate(settings.planner.options), truth)
    except ValueError as exc:
        raise TransportError(f"transports.{transport}.options.truth: {exc}") from None
