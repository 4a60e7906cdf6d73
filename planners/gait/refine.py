"""The exact finish after FABRIK: damped Newton steps in joint space, within the joint limits.

FABRIK gets a chain near its target fast but converges slowly at the end, and a clamped joint can stall it. From
where it stops, each step minimises the squared distance from the end to the target over the joints that are free
to move (a joint at a limit that the distance pulls further out is held there), with the full Hessian: the
Gauss-Newton term plus the bones' curvature weighted by the residual, which Gauss-Newton drops and which an
unreachable target makes large (without it the steps overshoot around the closest point). The Hessian's
eigenvalues are taken by magnitude plus a damping, so every step goes downhill; the step is clamped to the limits
and kept only if the end came closer, and a rejected step raises the damping. Where the target is reachable this
converges to it to float precision, where it is not to a point where no joint within its limits brings the end
closer (a local minimum of the distance, which is why the solver tries several starts).

Every array has the chains first, as in ``fabrik``.
"""

from __future__ import annotations

import numpy as np

from tether.planners.base import FloatArray
from tether.planners.gait.fabrik import Chains, Pose

#: Most Newton steps per solve.
STEPS = 40
#: A chain whose end is this close (mm) to its target, or whose step moved no joint more than ``STILL_RAD``, is done.
EXACT_MM = 1e-7
STILL_RAD = 1e-10
#: Damping, as a share of the largest eigenvalue: the start, the factor a rejected step multiplies it by, and the
#: factor an accepted one divides it by. Beyond ``GIVE_UP`` no step can help.
DAMPING = 1e-6
RAISE = 8.0
LOWER = 4.0
GIVE_UP = 1e6
#: Eigenvalues below this share of the largest count as this (mm²): a joint that does not move the end gets no step.
FLOOR = 1e-12


def _squared_error(pose: Pose, target: FloatArray) -> FloatArray:
    r = pose.joints[:, -1] - target
    out: FloatArray = (r * r).sum(axis=1)
    return out


def refine(chains: Chains, target: FloatArray, angles: FloatArray, *, steps: int = STEPS) -> Pose:
    """The pose after damped Newton steps from ``angles`` (L, J) toward ``target`` (L, 3), within the limits."""
    lower, upper = chains.lower, chains.upper
    n = chains.joints
    pose = Pose(chains, np.minimum(np.maximum(angles, lower), upper))
    error2 = _squared_error(pose, target)
    damping = np.full(chains.count, DAMPING)
    active = error2 > EXACT_MM**2
    first = np.minimum.outer(np.arange(n), np.arange(n))  # of joints i and j, the one nearer the root
    last = np.maximum.outer(np.arange(n), np.arange(n))
    eye = np.eye(n)
    for _ in range(steps):
        if not active.any():
            break
        q = pose.angles
        foot = pose.joints[:, -1]
        axis = pose.frames[:, :, :, 0]  # (L, J, 3) each joint's axis in the body frame
        jac = np.cross(axis, foot[:, None, :] - pose.joints[:, :-1])  # (L, J, 3): d foot / d angle_j
        residual = foot - target
        grad = (jac * residual[:, None, :]).sum(axis=2)  # (L, J): half the gradient of the squared error
        # d² foot / d angle_i d angle_j = axis_i x jac_j for i <= j: the nearer joint turns the farther one's lever.
        curvature = (np.cross(axis[:, first], jac[:, last]) * residual[:, None, None, :]).sum(axis=3)
        hessian = jac @ np.swapaxes(jac, 1, 2) + curvature  # (L, J, J)
        free = ~(((q <= lower) & (grad > 0)) | ((q >= upper) & (grad < 0)))
        pair = free[:, :, None] & free[:, None, :]
        hessian = np.where(pair, hessian, eye)
        values, vectors = np.linalg.eigh(hessian)
        size = np.abs(values).max(axis=1, keepdims=True)
        values = np.maximum(np.abs(values), FLOOR * size) + damping[:, None] * size
        along = (vectors * (grad * free)[:, :, None]).sum(axis=1) / values  # in the eigenvector basis
        step = -(vectors @ along[:, :, None])[:, :, 0]
        trial = Pose(chains, np.minimum(np.maximum(q + step, lower), upper))
        trial_error2 = _squared_error(trial, target)
        better = active & (trial_error2 < error2)
        moved = np.abs(trial.angles - q).max(axis=1)
        pose.angles = np.where(better[:, None], trial.angles, q)
        pose.joints = np.where(better[:, None, None], trial.joints, pose.joints)
        pose.frames = np.where(better[:, None, None, None], trial.frames, pose.frames)
        error2 = np.where(better, trial_error2, error2)
        damping = np.where(better, damping / LOWER, damping * RAISE)
        active &= (error2 > EXACT_MM**2) & ~(better & (moved < STILL_RAD)) & (damping < GIVE_UP)
    return pose
