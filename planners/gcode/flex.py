"""Cable stretch (flex) compensation: command each cable shorter by the stretch its static tension causes.

A cable of free (unstretched) length l0 whose 1 m piece has stiffness k (N/mm) stretches, under tension T, to

    L = l0 (1 + T / (1000 k))            (Hooke's law on the free length: stiffness 1000 k / l0 N/mm)

so a winch that pays out l0 = L / (1 + T / (1000 k)) holds the effector exactly where the rigid kinematics put it,
provided the tensions T are an equilibrium at that point. Which equilibrium: with more cables than the effector
has degrees of freedom the tensions are not fixed by statics, the commanded lengths choose them. Here they are the
set nearest a pretension t_ref that holds the effector,

    T = t_ref + Aᵀ (A Aᵀ)⁻¹ (w - A t_ref)      (A: the tension check's equilibrium matrix, w: gravity's wrench)

clipped to the tension limits. It is smooth in the position (the tick's lengths never jump, so the limits layer
sees the same speeds and accelerations as without it) and costs one small solve per point, vectorized over points.
Where the clip acts, the set is no longer an exact equilibrium and the compensation is approximate there; the
preflight's tension check is what guarantees that some set in the limits exists. Pure math, no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tether.planners.base import FloatArray
from tether.planners.gcode.tension import TensionCheck


def stretch_factor(tensions_n: FloatArray, stiffness_n_per_mm_m: FloatArray) -> FloatArray:
    """L / l0 for tensions (k, n) on cables of 1 m stiffness (n,): 1 + T / (1000 k)."""
    factor: FloatArray = 1.0 + tensions_n / (1000.0 * stiffness_n_per_mm_m)
    return factor


@dataclass(frozen=True)
class FlexCompensation:
    check: TensionCheck  # the geometry and gravity's wrench
    stiffness_n_per_mm_m: FloatArray  # (n,)
    pretension_n: float

    def tensions(self, points: FloatArray) -> FloatArray:
        """(k, n) static tensions in N for (k, 3) effector positions: the equilibrium nearest the pretension."""
        a = self.check.matrices(points)
        limits = self.check.limits
        reference = np.full(a.shape[2], self.pretension_n)
        miss = self.check.wrench[None, :] - a @ reference
        gram = a @ np.transpose(a, (0, 2, 1))
        y = np.linalg.solve(gram, miss[:, :, None])[:, :, 0]
        tensions: FloatArray = np.clip(reference + np.einsum("kri,kr->ki", a, y), limits.min_n, limits.max_n)
        return tensions

    def commanded(self, points: FloatArray, lengths_mm: FloatArray) -> FloatArray:
        """(k, n) free lengths to pay out so that the cables, stretched, are ``lengths_mm`` long at ``points``."""
        factor = stretch_factor(self.tensions(points), self.stiffness_n_per_mm_m)
        commanded: FloatArray = lengths_mm / factor
        return commanded

    def stretched(self, points: FloatArray, free_mm: FloatArray) -> FloatArray:
        """(k, n) lengths of cables of free length ``free_mm`` under the tensions at ``points``: the inverse."""
        stretched: FloatArray = free_mm * stretch_factor(self.tensions(points), self.stiffness_n_per_mm_m)
        return stretched
