"""Calibration of a cable machine from its own encoders: anchors, each cable's zero and (optionally) drum scale.

At each of k still poses p_j (unknown) every winch holds its cable tight at a low tension T and its encoder reads

    m_ij = (1 + s_i) c_i |a_i - o_i - p_j| + z_i

with a_i the anchor, o_i the attach offset (known), c_i = 1 / (1 + T / (1000 k_i)) the stretch at T (1 without a
stiffness), z_i the zero offset (reading minus true free length) and s_i the drum's scale error (fitted only with
``fit_scale``). With n cables that is n k equations for 3n + n + 3k unknowns, less the 6 of a rigid motion, which
lengths cannot see: 9 cables need at least 6 poses; 20 spread through the volume determine everything well.

Gauge: the fit runs with six inner constraints (no net translation or rotation of the anchors away from the
settings'), then the result is moved rigidly into the machine frame the floor defines: the centroid of the
gauge-plane anchors (default: the lowest ones, printer9's floor ring) and the plane through them stay where the
settings put them, and so does the azimuth of the first of them (the x axis). With ``fit_scale`` the drums' common
scale is a seventh invisible motion (it scales the whole machine); the scales' mean is held at 0 (the drums' mm
per turn as set), and only their differences are fitted.

Outliers: a robust fit (soft L1) comes first; a reading whose residual exceeds ``outlier_mm`` is flagged by sample
and cable and left out, a cable with most of its readings flagged, or whose anchor lands more than
``max_anchor_shift_mm`` from its setting (a swapped wire fits perfectly, at the other cable's anchor), is flagged
and left out, and the rest is fitted again by plain least squares. Pure math, no I/O.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt
from numpy.typing import NDArray

from tether.planners.base import FloatArray
from tether.planners.gcode.cables import CableGeometry
from tether.planners.gcode.flex import stretch_factor

if TYPE_CHECKING:
    from scipy.optimize import OptimizeResult

#: How close to the lowest anchor (mm) another anchor must be to count as on the floor (the default gauge plane).
FLOOR_TOLERANCE_MM = 1.0
#: Smallest singular value, relative to the largest, of a fit the data determine.
MIN_CONDITION = 1e-9


class CalibrationError(ValueError):
    """Calibration data or settings that cannot give a result; the message says what is wrong."""


@dataclass(frozen=True)
class Gauge:
    """Which anchors fix the machine frame: ``plane`` (indices, at least three) and ``x_axis`` among them."""

    plane: tuple[int, ...]
    x_axis: int

    @classmethod
    def choose(cls, cables: tuple[str, ...], anchors: FloatArray, plane: tuple[str, ...] | None = None,
               x_axis: str | None = None) -> Gauge:
        if plane is None:
            low = float(np.min(anchors[:, 2]))
            chosen = tuple(int(i) for i in np.flatnonzero(anchors[:, 2] <= low + FLOOR_TOLERANCE_MM))
        else:
            missing = [c for c in plane if c not in cables]
            if missing:
                raise CalibrationError(f"calibration.gauge_plane names {', '.join(missing)}: not a cable")
            chosen = tuple(cables.index(c) for c in plane)
        if len(chosen) < 3:
            raise CalibrationError(f"the gauge needs three anchors to fix the floor plane, found {len(chosen)} "
                                   "at the lowest height: name them in calibration.gauge_plane")
        span = anchors[list(chosen)] - anchors[list(chosen)].mean(axis=0)
        if np.linalg.svd(span, compute_uv=False)[1] < 1.0:
            raise CalibrationError("the gauge plane's anchors lie on one line: they cannot fix a plane")
        x = chosen[0] if x_axis is None else cables.index(x_axis) if x_axis in cables else -1
        if x not in chosen:
            raise CalibrationError(f"calibration.gauge_x {x_axis!r} must be one of the gauge plane's cables")
        return cls(chosen, x)

    @classmethod
    def of(cls, options: object) -> Gauge:
        """The gauge of a G-code planner's options (``GcodeOptions``)."""
        from tether.planners.gcode.options import GcodeOptions  # late: options imports this module's users

        assert isinstance(options, GcodeOptions)
        c = options.calibration
        return cls.choose(options.cables, options.geometry().anchors,
                          tuple(c.gauge_plane) if c.gauge_plane else None, c.gauge_x)

    def frame(self, anchors: FloatArray, inside: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Origin and axes (columns x, y, z) that the gauge anchors define; z points to ``inside``'s side."""
        floor = anchors[list(self.plane)]
        origin = floor.mean(axis=0)
        normal = np.linalg.svd(floor - origin)[2][2]
        if float(normal @ (inside - origin)) < 0.0:
            normal = -normal
        along = anchors[self.x_axis] - origin
        x = along - (along @ normal) * normal
        x /= np.linalg.norm(x)
        return origin, np.column_stack((x, np.cross(normal, x), normal))

    def transform(self, anchors: FloatArray, reference: FloatArray,
                  inside: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Rotation R and shift t (x' = R x + t) that give ``anchors`` the frame ``reference`` has."""
        origin, axes = self.frame(anchors, inside)
        ref_origin, ref_axes = self.frame(reference, inside)
        rotation: FloatArray = ref_axes @ axes.T
        return rotation, ref_origin - rotation @ origin

    def place(self, reach: FloatArray, offsets: FloatArray, points: FloatArray, reference: FloatArray,
              inside: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Anchors and points moved into the frame ``reference`` has. What lengths cannot see is a rigid motion of
        the anchors' reach (anchor minus attach offset) with the points, not of the anchors: the effector keeps
        its orientation, so its offsets do not turn. The frame is the anchors', so this iterates (the offsets are
        small beside the frame, a few rounds converge)."""
        rotation, shift = np.eye(3), np.zeros(3)
        for _ in range(20):
            anchors = reach @ rotation.T + shift + offsets
            step, move = self.transform(anchors, reference, inside)
            rotation, shift = step @ rotation, step @ shift + move
            if float(np.max(np.abs(step - np.eye(3)))) < 1e-15 and float(np.max(np.abs(move))) < 1e-9:
                break
        moved_points: FloatArray = points @ rotation.T + shift
        placed: FloatArray = reach @ rotation.T + shift + offsets
        return placed, moved_points


@dataclass(frozen=True)
class FitOptions:
    outlier_mm: float = 0.5
    max_anchor_shift_mm: float = 200.0
    fit_scale: bool = False


@dataclass(frozen=True)
class Flag:
    sample: str | None  # None: the whole cable
    cable: str
    residual_mm: float
    reason: str


@dataclass
class Calibration:
    cables: tuple[str, ...]
    samples: tuple[str, ...]
    anchors_mm: FloatArray  # (n, 3) in the gauge's frame
    zero_offset_mm: FloatArray  # (n,) reading minus true free length
    scale: FloatArray  # (n,) drum scale error s_i (0 without fit_scale)
    poses_mm: FloatArray  # (k, 3) where the effector was at each sample
    residuals_mm: FloatArray  # (k, n) reading minus model, every reading (flagged ones too)
    anchor_sigma_mm: FloatArray  # (n,) one standard deviation of each anchor's position
    flags: list[Flag] = field(default_factory=list)

    def rms_mm(self, axis: int, used: FloatArray) -> FloatArray:
        squares = np.where(used, self.residuals_mm ** 2, 0.0)
        rms: FloatArray = np.sqrt(squares.sum(axis=axis) / np.maximum(used.sum(axis=axis), 1))
        return rms

    @property
    def used(self) -> FloatArray:
        """(k, n) True for the readings the final fit used."""
        mask = np.ones(self.residuals_mm.shape, dtype=bool)
        for f in self.flags:
            i = self.cables.index(f.cable)
            if f.sample is None:
                mask[:, i] = False
            else:
                mask[self.samples.index(f.sample), i] = False
        return mask

    @property
    def cable_flags(self) -> list[Flag]:
        return [f for f in self.flags if f.sample is None]


class _Problem:
    """Parameters [anchors (3n), zeros (n), scales (n, with fit_scale), poses (3k)] and their residuals."""

    def __init__(self, reach0: FloatArray, offsets: FloatArray, readings: FloatArray, stretch: FloatArray,
                 fit_scale: bool) -> None:
        self.n, self.k = reach0.shape[0], readings.shape[0]
        self.offsets, self.readings, self.stretch, self.fit_scale = offsets, readings, stretch, fit_scale
        self.anchors0 = reach0
        self.arm = reach0 - reach0.mean(axis=0)
        self.mask = np.ones(readings.shape, dtype=bool)
        self.weight = np.ones(readings.shape)  # the robust pass's reweighting

    @property
    def effective(self) -> FloatArray:
        weight: FloatArray = self.mask * self.weight
        return weight

    def unpack(self, x: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        n, k = self.n, self.k
        anchors = x[:3 * n].reshape(n, 3)
        zeros = x[3 * n:4 * n]
        scales = x[4 * n:5 * n] if self.fit_scale else np.zeros(n)
        poses = x[(5 if self.fit_scale else 4) * n:].reshape(k, 3)
        return anchors, zeros, scales, poses

    def model(self, x: FloatArray) -> tuple[FloatArray, FloatArray]:
        anchors, zeros, scales, poses = self.unpack(x)
        d = (anchors - self.offsets)[None, :, :] - poses[:, None, :]  # (k, n, 3)
        distance: FloatArray = np.linalg.norm(d, axis=2)
        predicted: FloatArray = (1.0 + scales) * self.stretch * distance + zeros
        return predicted, d

    def residuals(self, x: FloatArray) -> FloatArray:
        anchors, _, scales, _ = self.unpack(x)
        predicted, _ = self.model(x)
        fit = ((predicted - self.readings) * self.effective).ravel()
        moved = anchors - self.anchors0
        gauge = [moved.sum(axis=0), np.cross(self.arm, moved).sum(axis=0)]
        if self.fit_scale:
            gauge.append(np.array([scales.sum()]))
        return np.concatenate([fit, *gauge])

    def jacobian(self, x: FloatArray) -> FloatArray:
        n, k = self.n, self.k
        _, _, scales, _ = self.unpack(x)
        _, d = self.model(x)
        distance = np.linalg.norm(d, axis=2)
        unit = d / distance[:, :, None]
        weight = self.effective
        gain = ((1.0 + scales) * self.stretch)[None, :, None] * unit * weight[:, :, None]  # (k, n, 3)
        extra = 7 if self.fit_scale else 6
        columns = (5 if self.fit_scale else 4) * n + 3 * k
        jac = np.zeros((k * n + extra, columns))
        rows = np.arange(k * n).reshape(k, n)
        cable = np.arange(n)
        for axis in range(3):
            jac[rows, 3 * cable[None, :] + axis] = gain[:, :, axis]
            jac[rows, (5 if self.fit_scale else 4) * n + 3 * np.arange(k)[:, None] + axis] = -gain[:, :, axis]
        jac[rows, 3 * n + cable[None, :]] = weight
        if self.fit_scale:
            jac[rows, 4 * n + cable[None, :]] = self.stretch[None, :] * distance * weight
            jac[k * n + 6, 4 * n:5 * n] = 1.0
        base = k * n
        for axis in range(3):
            jac[base + axis, 3 * cable + axis] = 1.0
        # d/da of sum(arm x a): the cross product's matrix, per anchor.
        for i in range(n):
            ax, ay, az = self.arm[i]
            jac[base + 3:base + 6, 3 * i:3 * i + 3] = np.array([[0.0, -az, ay], [az, 0.0, -ax], [-ay, ax, 0.0]])
        return jac


def pattern(geometry: CableGeometry, low_mm: FloatArray, high_mm: FloatArray, count: int, share: float,
            infeasible: Callable[[FloatArray], npt.NDArray[np.intp]]) -> FloatArray:
    """(count, 3) poses for ``collect``, bottom to top: chosen greedily from a 5 x 5 x 5 grid over the central
    ``share`` of the volume (the poses the cables can hold: ``infeasible`` gives the others' indices) to make the
    fit's information about the anchors and zeros largest (D-optimal: each pick maximizes the determinant, the
    poses' own coordinates eliminated). Regular patterns are a trap: poses that all lie on one quadric surface
    (the corners of a box at several heights lie on a cylinder) leave the anchors undetermined."""
    centre, half = (low_mm + high_mm) / 2.0, (high_mm - low_mm) / 2.0 * share
    steps = np.linspace(-1.0, 1.0, 5)
    grid = np.array([centre + half * np.array(s) for s in itertools.product(steps, steps, steps)])
    grid = np.delete(grid, infeasible(grid), axis=0)
    if len(grid) < count:
        raise CalibrationError(f"only {len(grid)} poses of the calibration grid can be held by the cables "
                               f"({count} wanted): check the build volume and the tension limits")
    n = geometry.anchors.shape[0]
    reach = geometry.reach
    information = []
    for pose in grid:
        toward = reach - pose
        unit = toward / np.linalg.norm(toward, axis=1)[:, None]
        g = np.zeros((n, 4 * n))  # d(reading)/d(anchor i, zero i): the unit vector and 1
        for i in range(n):
            g[i, 3 * i:3 * i + 3] = unit[i]
            g[i, 3 * n + i] = 1.0
        h = -unit  # d(reading)/d(pose)
        projected = g - h @ np.linalg.solve(h.T @ h, h.T @ g)
        information.append(g.T @ projected)
    arm = geometry.anchors - geometry.anchors.mean(axis=0)
    gauge = np.zeros((6, 4 * n))  # the rigid motions lengths cannot see, held still
    for i in range(n):
        gauge[0:3, 3 * i:3 * i + 3] = np.eye(3)
        ax, ay, az = arm[i]
        gauge[3:6, 3 * i:3 * i + 3] = np.array([[0.0, -az, ay], [az, 0.0, -ax], [-ay, ax, 0.0]])
    total = gauge.T @ gauge + 1e-9 * np.eye(4 * n)
    chosen: list[int] = []
    for _ in range(count):
        scores = [np.linalg.slogdet(total + m)[1] if k not in chosen else -np.inf
                  for k, m in enumerate(information)]
        best = int(np.argmax(scores))
        chosen.append(best)
        total = total + information[best]
    poses: FloatArray = grid[sorted(chosen, key=lambda k: (grid[k, 2], grid[k, 0], grid[k, 1]))]
    return poses


def tour(poses_mm: FloatArray, start_mm: FloatArray) -> list[int]:
    """An order to visit ``poses_mm`` (k, 3) in from ``start_mm`` with little travel: nearest neighbour, then 2-opt
    (reversing any stretch that shortens the open path) until nothing improves. The pattern's own order (bottom to
    top) zigzags across the volume: a third longer on printer9."""
    points = np.vstack([start_mm[None, :], poses_mm])
    gap = np.linalg.norm(points[:, None, :] - points[None, :, :], axis=2)
    order = [0]
    left = set(range(1, len(points)))
    while left:
        nearest = min(left, key=lambda k: (gap[order[-1], k], k))
        order.append(nearest)
        left.remove(nearest)
    improved = True
    while improved:
        improved = False
        for i in range(1, len(order) - 1):
            for j in range(i + 1, len(order)):
                after = order[j + 1] if j + 1 < len(order) else None
                old = gap[order[i - 1], order[i]] + (gap[order[j], after] if after is not None else 0.0)
                new = gap[order[i - 1], order[j]] + (gap[order[i], after] if after is not None else 0.0)
                if new < old - 1e-9:
                    order[i:j + 1] = order[i:j + 1][::-1]
                    improved = True
    return [k - 1 for k in order[1:]]


def minimum_samples(cables: int, fit_scale: bool = False) -> int:
    """The fewest poses whose readings outnumber the unknowns (less the gauge's)."""
    per_cable = 5 if fit_scale else 4
    gauge = 7 if fit_scale else 6
    unknowns_fixed = per_cable * cables - gauge
    return max(int(np.ceil((unknowns_fixed + 1) / (cables - 3))), 1) if cables > 3 else 10 ** 9


def check_readings(cables: tuple[str, ...], names: tuple[str, ...], readings: FloatArray, fit_scale: bool) -> None:
    if cables and len(cables) < 4:
        raise CalibrationError(f"{len(cables)} cables cannot be calibrated from their own lengths: at least 4 "
                               "(each pose adds 3 unknowns, and n cables give n readings)")
    if readings.ndim != 2 or readings.shape[1] != len(cables):
        raise CalibrationError(f"each sample must have one reading per cable ({len(cables)}), got shape "
                               f"{readings.shape}")
    bad = np.argwhere(~np.isfinite(readings))
    if len(bad):
        j, i = (int(v) for v in bad[0])
        raise CalibrationError(f"sample {names[j]!r}: {cables[i]} reading is not a finite number")
    need = minimum_samples(len(cables), fit_scale)
    if readings.shape[0] < need:
        raise CalibrationError(f"{len(cables)} cables need at least {need} samples for a fit (got "
                               f"{readings.shape[0]}); 20 spread through the volume are better")


def solve(cables: tuple[str, ...], geometry: CableGeometry, readings_mm: FloatArray, names: tuple[str, ...],
          gauge: Gauge, inside_mm: FloatArray, options: FitOptions = FitOptions(),
          stiffness_n_per_mm_m: FloatArray | None = None, tension_n: float = 0.0) -> Calibration:
    """Fit anchors and zero offsets to (k, n) readings taken at still poses. ``geometry`` is the settings' (the
    starting point and the gauge's reference); ``inside_mm`` a point inside the frame (the effector's home)."""
    readings = np.asarray(readings_mm, dtype=float)
    check_readings(cables, names, readings, options.fit_scale)
    n = len(cables)
    stretch = np.ones(n) if stiffness_n_per_mm_m is None else 1.0 / stretch_factor(np.full(n, tension_n),
                                                                                     stiffness_n_per_mm_m)
    problem = _Problem(geometry.anchors, geometry.offsets, readings, stretch, options.fit_scale)
    # Start: the settings' anchors, no zero offset, each pose where the settings' kinematics put it.
    poses0 = np.array([geometry.position_of(m / stretch, inside_mm) for m in readings])
    x0 = np.concatenate([geometry.anchors.ravel(), np.zeros(n), np.zeros(n if options.fit_scale else 0),
                         poses0.ravel()])
    # Plain least squares converges in a few steps from the settings; the robust fit then starts close.
    plain = _levenberg_marquardt(problem, x0)
    _check_determined(problem, problem.jacobian(plain.x))
    robust = _reweighted(problem, plain.x, options.outlier_mm / 5.0)
    flags = _flags(problem, robust, cables, names, geometry.anchors, options)
    for f in flags:
        if f.sample is None:
            problem.mask[:, cables.index(f.cable)] = False
        else:
            problem.mask[names.index(f.sample), cables.index(f.cable)] = False
    final = _levenberg_marquardt(problem, robust)
    jac = problem.jacobian(final.x)
    kept, normal = _check_determined(problem, jac)
    anchors, zeros, scales, poses = problem.unpack(final.x)
    predicted, _ = problem.model(final.x)
    residuals = readings - predicted
    used = problem.mask
    dof = max(int(used.sum()) - (jac.shape[1] - (7 if options.fit_scale else 6)), 1)
    sigma2 = float(np.sum(np.where(used, residuals ** 2, 0.0))) / dof
    # The parameters' covariance, sigma² (JᵀJ)⁻¹, from the decomposition the check made (a cable left out: 0).
    diagonal = np.zeros(jac.shape[1])
    diagonal[kept] = np.diag(np.linalg.inv(normal)) * sigma2
    variances = diagonal[:3 * n].reshape(n, 3).sum(axis=1)
    placed, placed_poses = gauge.place(anchors - geometry.offsets, geometry.offsets, poses, geometry.anchors,
                                       poses.mean(axis=0))
    return Calibration(cables, names, placed, zeros.copy(), scales.copy(), placed_poses, residuals,
                       np.sqrt(variances), flags)


def _levenberg_marquardt(problem: _Problem, x0: FloatArray) -> OptimizeResult:
    # scipy is imported here, not with the module: the simulators' process and the daemon import this module for
    # its gauge alone, and scipy.optimize costs them most of a second at start-up.
    from scipy.optimize import least_squares

    return least_squares(problem.residuals, x0, jac=problem.jacobian, method="lm", x_scale="jac")


def _reweighted(problem: _Problem, x: FloatArray, scale_mm: float, rounds: int = 8) -> FloatArray:
    """The soft-L1 fit by iteratively reweighted least squares (each round one MINPACK solve: much cheaper than
    scipy's robust trust region, whose dense decompositions spend most of their time starting BLAS threads):
    weights (1 + (r/f)²)^(-1/4) make the squared residuals the soft-L1 loss's local model."""
    for _ in range(rounds):
        predicted, _ = problem.model(x)
        problem.weight = (1.0 + ((predicted - problem.readings) / scale_mm) ** 2) ** -0.25
        x = _levenberg_marquardt(problem, x).x
    problem.weight = np.ones(problem.readings.shape)
    return x


def _check_determined(problem: _Problem, jac: FloatArray) -> tuple[NDArray[np.bool_], FloatArray]:
    """Refuse a fit the data do not determine; the kept columns and their JᵀJ, for the covariance."""
    n = problem.n
    kept = np.ones(jac.shape[1], dtype=bool)  # a cable left out has no data: its parameters stay where they were
    for i in np.flatnonzero(~problem.mask.any(axis=0)):
        kept[[3 * i, 3 * i + 1, 3 * i + 2, 3 * n + i, *([4 * n + i] if problem.fit_scale else [])]] = False
    normal = jac[:, kept].T @ jac[:, kept]
    eigen = np.linalg.eigvalsh(normal)  # the singular values of J, squared
    if eigen[0] < MIN_CONDITION ** 2 * eigen[-1]:
        raise CalibrationError("the samples do not determine the machine: the poses must spread through the "
                               "volume (not all on one line, nor on one cylinder or other smooth surface), each "
                               "far from the others")
    return kept, normal


def _flags(problem: _Problem, x: FloatArray, cables: tuple[str, ...], names: tuple[str, ...],
           nominal: FloatArray, options: FitOptions) -> list[Flag]:
    predicted, _ = problem.model(x)
    residuals = problem.readings - predicted
    anchors = problem.unpack(x)[0]
    bad = np.abs(residuals) > options.outlier_mm
    flags: list[Flag] = []
    k = residuals.shape[0]
    for i, cable in enumerate(cables):
        shift = float(np.linalg.norm(anchors[i] - nominal[i]))
        worst = float(residuals[np.argmax(np.abs(residuals[:, i])), i])
        if bad[:, i].sum() * 2 > k:
            flags.append(Flag(None, cable, worst, f"{int(bad[:, i].sum())} of its {k} readings do not fit "
                                                  "(a reversed motor, a slipping drum, or a wrong axis?)"))
        elif shift > options.max_anchor_shift_mm:
            flags.append(Flag(None, cable, worst, f"its anchor fits {shift:.0f} mm from its setting (beyond "
                                                  f"{options.max_anchor_shift_mm:g}): is it wired to another "
                                                  "winch, or its anchor set wrong?"))
        else:
            flags.extend(Flag(names[j], cable, float(residuals[j, i]),
                              f"reading off by {float(residuals[j, i]):+.2f} mm (slipped line, or the effector "
                              "moved while it was read)") for j in np.flatnonzero(bad[:, i]))
    return flags


def solve_settings(options: object, readings_mm: FloatArray, names: tuple[str, ...]) -> Calibration:
    """``solve`` with what a G-code planner's options (``GcodeOptions``) say: geometry, gauge, the stretch at the
    collect tension, the outlier thresholds."""
    from tether.planners.gcode.options import GcodeOptions  # late, as in Gauge.of

    assert isinstance(options, GcodeOptions)
    c = options.calibration
    return solve(options.cables, options.geometry(), readings_mm, names, Gauge.of(options),
                 np.array(options.home_mm), FitOptions(c.outlier_mm, c.max_anchor_shift_mm, c.fit_scale),
                 options.stiffness, c.tension_n)


def collect_pattern(options: object) -> FloatArray:
    """The poses ``collect`` visits, from a G-code planner's options: within the build volume, ones the cables
    can hold by the tension check."""
    from tether.planners.gcode.options import GcodeOptions
    from tether.planners.gcode.tension import TensionCheck

    assert isinstance(options, GcodeOptions)
    check = TensionCheck(options.geometry(), options.tension())
    volume = options.build_volume
    return pattern(options.geometry(), np.array(volume.min_mm), np.array(volume.max_mm), options.calibration.poses,
                   options.calibration.pattern_share, check.infeasible)
