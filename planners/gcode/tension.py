"""Static tension check: can the cables hold the effector still against gravity, each within [min, max] N?

At a position p the cables pull along unit vectors u_i with tensions t_i; the effector (mass m, centre of mass
at p + c) is in equilibrium when the forces cancel gravity and the moments about the centre of mass cancel:

    sum t_i u_i = (0, 0, m g)        sum (o_i - c) x t_i u_i = 0

(the moment rows matter when cables attach away from the centre; with point attachment they vanish). Such a
tension set within [t_min, t_max] exists exactly when the non-negative least-squares problem
    A s = b - A t_min,  s + r = t_max - t_min,  s, r >= 0
has zero residual; scipy's NNLS answers that. A cheaper test comes first, for all points at once: the
solution closest to the middle of the range; when it is within the bounds the point is fine.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from tether.planners.base import FloatArray
from tether.planners.gcode.cables import CableGeometry

GRAVITY_MM_S2 = 9806.65
#: Residual (N) below which the equilibrium counts as met.
RESIDUAL_N = 1e-6


@dataclass(frozen=True)
class TensionLimits:
    mass_kg: float
    min_n: float
    max_n: float
    com_offset_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class TensionResult:
    feasible: bool
    tensions_n: FloatArray  # the best set found (within bounds when feasible)
    residual_n: float


class TensionCheck:
    def __init__(self, geometry: CableGeometry, limits: TensionLimits) -> None:
        self.geometry = geometry
        self.limits = limits
        arm = geometry.offsets - np.array(limits.com_offset_mm)
        self._arm_m = arm / 1000.0
        self._moments = bool(np.any(arm != 0.0))
        rows = 6 if self._moments else 3
        self._wrench = np.zeros(rows)
        self._wrench[2] = limits.mass_kg * GRAVITY_MM_S2 / 1000.0  # N

    @property
    def wrench(self) -> FloatArray:
        """What the cables must carry: gravity's force (N), and zero moment when cables attach off-centre."""
        return self._wrench

    def _matrix(self, point: FloatArray) -> FloatArray:
        u = self.geometry.directions(point)
        if not self._moments:
            return u.T
        return np.vstack((u.T, np.cross(self._arm_m, u).T))

    def matrices(self, points: FloatArray) -> FloatArray:
        """(k, rows, n) equilibrium matrices for many points."""
        toward = self.geometry.reach[None, :, :] - points[:, None, :]
        u = toward / np.linalg.norm(toward, axis=2)[:, :, None]
        forces = np.transpose(u, (0, 2, 1))
        if not self._moments:
            return forces
        moments = np.transpose(np.cross(self._arm_m[None, :, :], u), (0, 2, 1))
        return np.concatenate((forces, moments), axis=1)

    def solve(self, point: FloatArray) -> TensionResult:
        """The exact test at one point."""
        # Imported here: only the preflight's rare exact tests need scipy, and importing scipy.optimize with this
        # module cost the core and tetherd most of a second at start-up.
        from scipy.optimize import nnls

        low, high = self.limits.min_n, self.limits.max_n
        a = self._matrix(point)
        n = a.shape[1]
        rows = a.shape[0]
        big = np.zeros((rows + n, 2 * n))
        big[:rows, :n] = a
        big[rows:, :n] = np.eye(n)
        big[rows:, n:] = np.eye(n)
        rhs = np.concatenate((self._wrench - a @ np.full(n, low), np.full(n, high - low)))
        solution, residual = nnls(big, rhs, maxiter=50 * n)
        tensions = low + solution[:n]
        return TensionResult(bool(residual <= RESIDUAL_N * max(1.0, self._wrench[2])), tensions, float(residual))

    def lightest(self, point: FloatArray, exact: bool = True) -> TensionResult:
        """A tension set for display, near the least the cables may carry: least squares from every cable at
        ``min_n``, clamping the cables that leave the bounds and solving again for the rest (a few tiny solves,
        microseconds). When that finds no set in bounds, the exact test's set; without ``exact``, the clamped set,
        not feasible (the real-time core's print sample: the exact test imports scipy, which stalled its loop
        for seconds under load)."""
        a = self._matrix(point)
        low, high = self.limits.min_n, self.limits.max_n
        t = np.full(a.shape[1], low)
        free = np.ones(a.shape[1], dtype=bool)
        for _ in range(a.shape[1]):
            af = a[:, free]
            rhs = self._wrench - a[:, ~free] @ t[~free] - af @ np.full(af.shape[1], low)
            try:
                t[free] = low + af.T @ np.linalg.solve(af @ af.T, rhs)
            except np.linalg.LinAlgError:
                break
            out = free & ((t < low - 1e-9) | (t > high + 1e-9))
            if not out.any():
                residual = float(np.linalg.norm(a @ t - self._wrench))
                if residual <= RESIDUAL_N * max(1.0, self._wrench[2]):
                    return TensionResult(True, t, residual)
                break
            t[out] = np.clip(t[out], low, high)
            free &= ~out
        if not exact:
            t = np.clip(t, low, high)
            return TensionResult(False, t, float(np.linalg.norm(a @ t - self._wrench)))
        return self.solve(point)

    def infeasible(self, points: FloatArray) -> npt.NDArray[np.intp]:
        """Indices of the (k, 3) points where no tension set within the bounds holds the effector."""
        if len(points) == 0:
            return np.empty(0, dtype=int)
        low, high = self.limits.min_n, self.limits.max_n
        middle = (low + high) / 2.0
        t = self._forces_only(points, middle) if not self._moments else self._with_moments(points, middle)
        # Singular geometry (all cables in one plane) gives NaN or infinity: the exact test decides.
        suspect = np.flatnonzero(~np.all((t >= low - 1e-9) & (t <= high + 1e-9), axis=1))
        return np.array([i for i in suspect if not self.solve(points[i]).feasible], dtype=int)

    def _with_moments(self, points: FloatArray, middle: float) -> FloatArray:
        """(k, n) tensions closest to ``middle``: t = m + A^T (A A^T)^-1 (b - A m), batched."""
        a = self.matrices(points)
        gram = a @ np.transpose(a, (0, 2, 1))
        miss = self._wrench[None, :] - a @ np.full(a.shape[2], middle)
        try:
            y = np.linalg.solve(gram, miss[:, :, None])[:, :, 0]
        except np.linalg.LinAlgError:
            return np.full((len(points), a.shape[2]), np.nan)
        tensions: FloatArray = middle + np.einsum("kri,kr->ki", a, y)
        return tensions

    def _forces_only(self, points: FloatArray, middle: float) -> FloatArray:
        """As ``_with_moments`` for point attachment: A's rows are the x, y, z of the cables' unit vectors, so
        A A^T is a symmetric 3x3 per point, solved by its adjugate, all on (k, n) arrays (a batched LAPACK solve
        and a norm along an axis of 3 cost several times more for 3x3)."""
        reach = self.geometry.reach
        ux, uy, uz = (reach[None, :, axis] - points[:, axis, None] for axis in range(3))
        inverse = 1.0 / np.sqrt(ux * ux + uy * uy + uz * uz)
        ux *= inverse
        uy *= inverse
        uz *= inverse

        def total(values: FloatArray) -> FloatArray:
            summed: FloatArray = np.einsum("ki->k", values)  # einsum: numpy's reductions along short rows are slow
            return summed

        xx, yy, zz, xy, xz, yz = (total(a * b) for a, b in ((ux, ux), (uy, uy), (uz, uz), (ux, uy), (ux, uz),
                                                              (uy, uz)))
        wrench = self._wrench
        bx, by, bz = (wrench[r] - middle * total(u) for r, u in enumerate((ux, uy, uz)))
        cxx, cyy, czz = yy * zz - yz * yz, xx * zz - xz * xz, xx * yy - xy * xy
        cxy, cxz, cyz = xz * yz - xy * zz, xy * yz - xz * yy, xy * xz - xx * yz
        with np.errstate(divide="ignore", invalid="ignore"):
            scale = 1.0 / (xx * cxx + xy * cxy + xz * cxz)
            y0 = (cxx * bx + cxy * by + cxz * bz) * scale
            y1 = (cxy * bx + cyy * by + cyz * bz) * scale
            y2 = (cxz * bx + cyz * by + czz * bz) * scale
        tensions: FloatArray = middle + ux * y0[:, None] + uy * y1[:, None] + uz * y2[:, None]
        return tensions
