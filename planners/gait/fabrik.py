"""Constrained FABRIK (the thesis, section 5.3): inverse kinematics for chains of servos, all chains in one call.

A servo turns in one plane only, within a limited angle. Each joint j turns about an axis fixed in its parent's
frame, and its bone (joint j to joint j+1) lies in the plane through the joint perpendicular to that axis. One run
(``reach``):

1. reference planes: the root joint is turned toward the target first (the thesis's link between J1 and the
   target: for a leg, the coxa by atan2), which puts the rest of the chain in the vertical plane through J1 and the
   target; it keeps that angle. The next joint is turned so the end points at the target with the seed's bends,
   which keeps the knee on the seed's branch;
2. backward reach: from the target toward the root, each joint is projected onto its joint's plane and put one
   bone length from the joint after it;
3. forward reach: from the fixed root outward, each joint's angle is measured in its plane, clamped to the servo's
   range, and the bone laid at that angle; so the end of the chain is the closest point the limited chain reaches.

Steps 2 and 3 repeat up to ``iterations`` times (the thesis's 10) or until every chain is within ``tolerance_mm``.
On its own FABRIK can stall short of a reachable target (a clamped joint undoes what the reach did, or the seed's
branch cannot get there) and converges slowly at the end; ``ik`` finishes each run with Newton steps (``refine``)
and, for a chain still short, searches from other starts.

Every array has the chains first: L chains of J joints, positions in mm in one frame (the robot's body frame).
The per-joint loops are over J (a handful); everything inside them is vectorized over the chains.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tether.planners.base import FloatArray

#: The thesis's iteration count.
ITERATIONS = 10
#: Early exit once every foot is this close to its target (mm).
TOLERANCE_MM = 0.01
#: Bones and projections shorter than this (mm) have no direction: keep the one they had.
DEGENERATE_MM = 1e-9


@dataclass(frozen=True)
class Chains:
    """L chains of J joints, all in one frame.

    ``frame`` is each chain's mount frame (columns: the mount's x, y, z in the body frame). ``axis`` is each joint's
    rotation axis and ``bone`` the vector from the joint to the next one at angle 0, both in the parent's frame
    (the mount frame for the root): turning joint j by its angle turns every later axis and bone with it.
    """

    root: FloatArray  # (L, 3)
    frame: FloatArray  # (L, 3, 3)
    axis: FloatArray  # (L, J, 3), unit
    bone: FloatArray  # (L, J, 3), perpendicular to axis
    lower: FloatArray  # (L, J) rad
    upper: FloatArray  # (L, J) rad
    length: FloatArray = field(init=False)  # (L, J) mm
    basis: FloatArray = field(init=False)  # (L, J, 3, 3): columns axis, bone direction, axis x bone direction
    step: FloatArray = field(init=False)  # (L, J, 3, 3): basis_j^T basis_{j+1}, from one joint's basis to the next's
    first: FloatArray = field(init=False)  # (L, 3, 3): the root joint's basis in the body frame

    def __post_init__(self) -> None:
        length = np.linalg.norm(self.bone, axis=-1)
        e1 = self.bone / length[..., None]
        basis = np.stack([self.axis, e1, np.cross(self.axis, e1)], axis=-1)
        step = np.zeros_like(basis)
        step[:, :-1] = np.swapaxes(basis[:, :-1], -1, -2) @ basis[:, 1:]
        object.__setattr__(self, "length", length)
        object.__setattr__(self, "basis", basis)
        object.__setattr__(self, "step", step)
        object.__setattr__(self, "first", self.frame @ basis[:, 0])

    def take(self, rows: np.ndarray) -> Chains:
        """The chains at ``rows`` (repeats allowed: the same leg tried from several starts)."""
        return Chains(root=self.root[rows], frame=self.frame[rows], axis=self.axis[rows], bone=self.bone[rows],
                      lower=self.lower[rows], upper=self.upper[rows])

    @property
    def count(self) -> int:
        return int(self.root.shape[0])

    @property
    def joints(self) -> int:
        return int(self.axis.shape[1])


class Pose:
    """A chain configuration being worked on: angles, joint positions and each joint's turned basis."""

    def __init__(self, chains: Chains, angles: FloatArray) -> None:
        self.chains = chains
        self.angles = angles
        self.joints = np.empty((chains.count, chains.joints + 1, 3))
        self.joints[:, 0] = chains.root
        self.frames = np.empty_like(chains.basis)
        # A turn about a basis' first column, filled in per joint (one matmul turns the whole basis).
        self._turn = np.zeros((chains.count, 3, 3))
        self._turn[:, 0, 0] = 1.0
        self.lay(0)

    def place(self, j: int, g: FloatArray, theta: FloatArray) -> FloatArray:
        """Turn joint j (whose unturned basis is g) to ``theta`` and lay its bone; returns the next joint's
        unturned basis."""
        cos, sin = np.cos(theta), np.sin(theta)
        turn = self._turn
        turn[:, 1, 1] = cos
        turn[:, 2, 2] = cos
        turn[:, 2, 1] = sin
        turn[:, 1, 2] = -sin
        turned = g @ turn
        self.angles[:, j] = theta
        self.frames[:, j] = turned
        self.joints[:, j + 1] = self.joints[:, j] + self.chains.length[:, j, None] * turned[:, :, 1]
        return np.asarray(turned @ self.chains.step[:, j])

    def lay(self, first: int) -> None:
        """Forward kinematics from joint ``first`` on, with the present angles."""
        g = self.chains.first if first == 0 else self.frames[:, first - 1] @ self.chains.step[:, first - 1]
        for j in range(first, self.chains.joints):
            g = self.place(j, g, self.angles[:, j])

    def aimed(self, j: int, target: FloatArray) -> FloatArray:
        """Joint j's angle turned so the chain's end swings, in j's plane, toward the target (within limits)."""
        here = self.joints[:, j]
        t1, t2 = _in_basis(self.frames[:, j], target - here)
        e1, e2 = _in_basis(self.frames[:, j], self.joints[:, -1] - here)
        turn = np.arctan2(t1 * e2 - t2 * e1, t1 * e1 + t2 * e2)  # from the end's direction to the target's
        # A target or an end on the joint's axis gives no direction: leave the joint where it is.
        turn = np.where((np.hypot(t1, t2) > DEGENERATE_MM) & (np.hypot(e1, e2) > DEGENERATE_MM), -turn, 0.0)
        theta = np.angle(np.exp(1j * (self.angles[:, j] + turn)))
        return np.asarray(np.minimum(np.maximum(theta, self.chains.lower[:, j]), self.chains.upper[:, j]))


def _in_basis(g: FloatArray, v: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Coordinates of v along a joint's bone direction and its perpendicular in the joint's plane."""
    c = (v[:, None, :] @ g)[:, 0]
    return c[:, 1], c[:, 2]


def _norm(v: FloatArray) -> FloatArray:
    norm: FloatArray = np.sqrt((v * v).sum(axis=-1))
    return norm


def forward_kinematics(chains: Chains, angles: FloatArray) -> FloatArray:
    """Joint positions (L, J + 1, 3), root first, for the given angles."""
    return Pose(chains, np.array(angles, dtype=float)).joints



def reach(chains: Chains, target: FloatArray, seed: FloatArray, *, iterations: int = ITERATIONS,
          tolerance_mm: float = TOLERANCE_MM) -> tuple[Pose, int]:
    """FABRIK from ``seed`` (L, J): the chains' pose after at most ``iterations`` iterations, and how many ran.

    The seed's bends pick the knee branch: before reaching, the root and the joint after it are turned so the end
    points at the target with the seed's bends, which puts the knee on the seed's side of the line to the target.
    """
    n = chains.joints
    pose = Pose(chains, np.array(seed, dtype=float))
    for j in range(min(n - 1, 2)):  # step 1: the reference planes, root first
        pose.angles[:, j] = pose.aimed(j, target)
        pose.lay(j)
    joints = pose.joints
    root_next = pose.frames[:, 0] @ chains.step[:, 0]
    error = _norm(joints[:, -1] - target)
    done = 0
    reach = np.empty_like(joints)
    while done < iterations and float(error.max()) > tolerance_mm:
        # Step 2, backward: from the target toward the root, each joint projected onto its joint's plane. The
        # joint after the root is not needed: the root stays aimed at the target, which fixes the first bone.
        reach[:, n] = target
        for j in range(n - 1, 1, -1):
            d = joints[:, j] - reach[:, j + 1]
            u = pose.frames[:, j, :, 0]
            d = d - (d * u).sum(axis=1, keepdims=True) * u
            norm = _norm(d)[:, None]
            bad = norm < DEGENERATE_MM
            if bad.any():  # pointing straight along the axis: keep the bone's previous direction
                d = np.where(bad, joints[:, j] - joints[:, j + 1], d)
                norm = _norm(d)[:, None]
            reach[:, j] = reach[:, j + 1] + chains.length[:, j, None] * d / norm
        # Step 3, forward: from the fixed root, each joint's angle measured in its plane, clamped to its range.
        # The root keeps its step-1 angle: the reference planes are built once.
        g = root_next
        for j in range(1, n):
            b1, b2 = _in_basis(g, reach[:, j + 1] - joints[:, j])
            theta = np.minimum(np.maximum(np.arctan2(b2, b1), chains.lower[:, j]), chains.upper[:, j])
            g = pose.place(j, g, theta)
        error = _norm(joints[:, -1] - target)
        done += 1
    return pose, done
