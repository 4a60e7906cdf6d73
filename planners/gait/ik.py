"""Inverse kinematics for all legs in one call: the closest point each chain reaches to its target, within its
joint limits.

``Solver.solve`` runs, for all chains at once:

1. the fast path, where every chain is a pan joint with a planar two-link arm (the spider's legs): the closed
   form, the first exact solution within the limits in the order that keeps the start's branch (``closed_form``);
2. otherwise, FABRIK from the start (the thesis's constrained FABRIK, ``fabrik``) and, for a chain it leaves
   further than ``tolerance_mm`` from its target, damped Newton steps within the limits (``refine``);
3. for every chain still further than ``tolerance_mm`` (out of reach, or FABRIK stuck against a limit or on the
   wrong knee branch): the Newton finish from a grid of starts over the whole joint range, all in one batch, and
   the best end kept (the first attempt's among them). Where several ends are equally close, the one whose angles
   are nearest the start wins, which keeps the knee's branch.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from tether.planners.base import FloatArray
from tether.planners.gait.closed_form import PanPlanar
from tether.planners.gait.commands import MAX_TARGET_MM
from tether.planners.gait.fabrik import ITERATIONS, TOLERANCE_MM, Chains, forward_kinematics, reach
from tether.planners.gait.refine import refine

#: A foot this close to its target counts as there (mm), whatever the early-exit tolerance.
REACHED_MM = 0.1
#: Starts per joint in the search grid (levels**joints starts, capped at MAX_STARTS).
LEVELS = 3
MAX_STARTS = 81
#: Ends within this (mm) of the best one count as equally close: the nearest to the start among them wins.
TIE_MM = 1e-6
#: Chains searched together, so the arrays of one batch stay small.
BATCH = 2048


@dataclass(frozen=True)
class Solution:
    chains: Chains
    angles: FloatArray  # (L, J) rad, root joint first, each within its limits
    foot: FloatArray  # (L, 3) mm: where the angles put each chain's end
    error_mm: FloatArray  # (L,) distance from the end to the target
    reached: np.ndarray  # (L,) bool: the end is within REACHED_MM (or the tolerance, if larger) of the target
    iterations: int  # FABRIK iterations of the first attempt (0 on the fast path)

    @cached_property
    def joints(self) -> FloatArray:
        """Every joint (L, J + 1, 3) mm, from the root to the end."""
        return forward_kinematics(self.chains, self.angles)


def check_targets(target: FloatArray) -> None:
    """Refuse targets that are not finite or beyond MAX_TARGET_MM on some axis (ValueError)."""
    if not np.abs(target).max() <= MAX_TARGET_MM:  # also False for NaN
        if not np.all(np.isfinite(target)):
            raise ValueError("foot targets must be finite numbers")
        raise ValueError(f"foot targets must lie within {MAX_TARGET_MM:g} mm of the body frame's origin on every axis")


def _grid(chains: Chains) -> FloatArray:
    """Starts (S, J) as fractions of each joint's range: the centres of a LEVELS**J grid, or a fixed sample of
    MAX_STARTS when that is more."""
    j = chains.joints
    levels = (np.arange(LEVELS) + 0.5) / LEVELS
    if LEVELS**j <= MAX_STARTS:
        return np.array(list(itertools.product(levels, repeat=j)))
    return np.random.default_rng(0).uniform(0.0, 1.0, size=(MAX_STARTS, j))


class Solver:
    """The solver for one set of chains (precomputes the closed form's constants where the chains allow it)."""

    def __init__(self, chains: Chains, *, iterations: int = ITERATIONS, tolerance_mm: float = TOLERANCE_MM,
                 closed_form: bool = True) -> None:
        self.chains = chains
        self.iterations = iterations
        self.tolerance_mm = tolerance_mm
        self.fast = PanPlanar.of(chains) if closed_form else None
        self.grid = _grid(chains)

    def solve(self, target: FloatArray, start: FloatArray) -> Solution:
        """Angles (within the limits) putting each chain's end on ``target`` (L, 3), or as close as the limits
        allow; ``start`` (L, J) is the previous solution, or the seed whose bends pick the knee branch."""
        target = np.asarray(target, dtype=float)
        check_targets(target)
        start = np.asarray(start, dtype=float)
        iterations = 0
        if self.fast is not None:
            angles, foot, error = self.fast.solve(target, start)
        else:
            pose, iterations = reach(self.chains, target, start, iterations=self.iterations,
                                     tolerance_mm=self.tolerance_mm)
            angles, foot = pose.angles, pose.joints[:, -1]
            error = _distance(foot, target)
            short = np.flatnonzero(error > self.tolerance_mm)
            if short.size:  # the Newton finish, for the chains FABRIK left short
                finished = refine(self.chains.take(short), target[short], angles[short])
                angles[short], foot[short] = finished.angles, finished.joints[:, -1]
                error[short] = _distance(foot[short], target[short])
        if error.max() > self.tolerance_mm:
            missed = np.flatnonzero(error > self.tolerance_mm)
            angles, foot, error = angles.copy(), foot.copy(), error.copy()
            for rows in np.array_split(missed, math.ceil(missed.size * len(self.grid) / BATCH)):
                angles[rows], foot[rows], error[rows] = self._search(rows, target[rows], start[rows], angles[rows],
                                                                     error[rows])
        return Solution(chains=self.chains, angles=angles, foot=foot, error_mm=error,
                        reached=error <= max(self.tolerance_mm, REACHED_MM), iterations=iterations)

    def _search(self, rows: np.ndarray, target: FloatArray, start: FloatArray, angles: FloatArray,
                error: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(angles, foot, error) of the chains at ``rows``: the best of the Newton finish from every grid start and
        of the first attempt (``angles``, ``error``), so a search never makes a chain worse."""
        count, starts = len(rows), len(self.grid)
        chains = self.chains.take(np.repeat(rows, starts))
        seeds = chains.lower + np.tile(self.grid, (count, 1)) * (chains.upper - chains.lower)
        goals = np.repeat(target, starts, axis=0)
        pose = refine(chains, goals, seeds)
        tried = np.concatenate([angles[:, None], pose.angles.reshape(count, starts, -1)], axis=1)
        ends = np.concatenate([error[:, None], _distance(pose.joints[:, -1], goals).reshape(count, starts)], axis=1)
        far = ((tried - start[:, None]) ** 2).sum(axis=2)
        best = np.argmin(np.where(ends <= ends.min(axis=1, keepdims=True) + TIE_MM, far, np.inf), axis=1)
        picked = tried[np.arange(count), best]
        return picked, forward_kinematics(self.chains.take(rows), picked)[:, -1], ends[np.arange(count), best]


def _distance(a: FloatArray, b: FloatArray) -> FloatArray:
    out: FloatArray = np.sqrt(((a - b) ** 2).sum(axis=1))
    return out
