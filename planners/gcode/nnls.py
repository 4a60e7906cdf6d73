"""Non-negative least squares, min |A x - b| with x >= 0, by Lawson and Hanson's active-set method.

The tension check's exact test solves one small problem (rows: the equilibrium's 3-6 plus one per cable; columns:
two per cable) at a time; numpy does that in tens of microseconds. It runs in the real-time core too (a print
sample's tensions), where importing scipy's NNLS cost a second or more of stalled ticks under load. Pure math.
"""

from __future__ import annotations

import numpy as np

from tether.planners.base import FloatArray


def nnls(a: FloatArray, b: FloatArray, max_iter: int) -> tuple[FloatArray, float]:
    """The solution and its residual norm; after ``max_iter`` inner steps the best found so far (the caller
    judges it by its residual)."""
    rows, cols = a.shape
    x = np.zeros(cols)
    passive = np.zeros(cols, dtype=bool)  # the variables free to be positive; the rest are held at 0
    tol = 10.0 * np.finfo(float).eps * float(np.abs(a).sum(axis=0).max(initial=0.0)) * max(rows, cols)
    gradient = a.T @ b
    steps = 0
    while not passive.all() and steps < max_iter:
        candidates = np.where(passive, -np.inf, gradient)
        if candidates.max() <= tol:
            break  # no held variable would lower the residual: optimal
        passive[int(np.argmax(candidates))] = True
        while steps < max_iter:
            steps += 1
            z = np.zeros(cols)
            z[passive] = np.linalg.lstsq(a[:, passive], b, rcond=None)[0]
            if np.all(z[passive] > tol):
                x = z
                break
            # Step from x toward z as far as keeps every variable non-negative; those that reach 0 are held.
            blocking = passive & (z <= tol)
            drop = x[blocking] - z[blocking]
            alpha = float(np.min(np.where(drop > 0.0, x[blocking] / np.where(drop > 0.0, drop, 1.0), 0.0)))
            x = x + alpha * (z - x)
            passive &= x > tol
            x[~passive] = 0.0
        gradient = a.T @ (b - a @ x)
    return x, float(np.linalg.norm(a @ x - b))
