"""The fast path for the common leg: a pan joint and a planar two-link arm, solved in closed form.

A 3-joint chain is of this kind when the second and third joints turn about parallel axes, and that axis is
perpendicular to both the first joint's axis and its bone: then the second and third bones move in a plane that
holds the first joint's axis, and the first joint turns that plane. The spider's coxa, femur and tibia are one.
For a target, the pan angle points the plane at it (or away from it, the arm reaching back over the axis), and the
law of cosines gives the knee, bent either way: up to four exact solutions. The first within the joint limits is
taken, in the order that keeps the start's pan direction and knee side; where none is within the limits (the
target is out of reach) the caller falls back to FABRIK.

The chains are solved one after the other in plain floats: a leg costs a few microseconds this way, less than
numpy's overhead per call on arrays of four legs (the batch of the general path is FABRIK's). Angles are wrapped
into [-pi, pi), where every limit lies.
"""

from __future__ import annotations

import math
from math import acos, atan2, copysign, cos, hypot, pi, sin, tau
from typing import NamedTuple

import numpy as np

from tether.planners.base import FloatArray
from tether.planners.gait.fabrik import Chains

#: Axes this close to parallel or perpendicular (sine of the angle between them) count as such.
PARALLEL = 1e-9
#: A solution this far (rad) outside a limit is clamped onto it rather than refused (float rounding only).
SLACK_RAD = 1e-9
#: A target this close (mm) to the pan axis has no direction: the pan stays where the start had it.
ON_AXIS_MM = 1e-9


class _Leg(NamedTuple):
    """One chain's constants, in the body frame: its root (r), the pan bone's direction at angle 0 (o), the
    direction a positive pan turns it toward (s) and the arm plane's "up" (u, along the pan axis); the three bones;
    the knee's sign (+1 or -1: the third joint turns with the second's axis or against it); the second bone's
    direction in the arm plane at angle 0 and the third's relative to it (rad); the limits."""

    rx: float
    ry: float
    rz: float
    ox: float
    oy: float
    oz: float
    sx: float
    sy: float
    sz: float
    ux: float
    uy: float
    uz: float
    pan_mm: float
    thigh_mm: float
    shin_mm: float
    knee_sign: float
    offset: float
    bend_offset: float
    low0: float
    high0: float
    low1: float
    high1: float
    low2: float
    high2: float

    def foot(self, pan: float, thigh: float, knee: float) -> tuple[float, float, float]:
        rx, ry, rz, ox, oy, oz, sx, sy, sz, ux, uy, uz, l0, l1, l2, sign, offset, bend_offset = self[:18]
        a = thigh + offset
        b = a + sign * knee + bend_offset
        reach = l0 + l1 * cos(a) + l2 * cos(b)
        lift = l1 * sin(a) + l2 * sin(b)
        c, s = reach * cos(pan), reach * sin(pan)
        return rx + c * ox + s * sx + lift * ux, ry + c * oy + s * sy + lift * uy, rz + c * oz + s * sz + lift * uz

    def solve(self, target: list[float], start: list[float]) -> tuple[float, float, float] | None:
        """The exact solution within the limits that keeps the start's pan direction and knee side if it can;
        None when no exact solution lies within the limits."""
        (rx, ry, rz, ox, oy, oz, sx, sy, sz, ux, uy, uz, l0, l1, l2, knee_sign, offset, bend_offset,
         low0, high0, low1, high1, low2, high2) = self
        dx, dy, dz = target[0] - rx, target[1] - ry, target[2] - rz
        x, y, v = dx * ox + dy * oy + dz * oz, dx * sx + dy * sy + dz * sz, dx * ux + dy * uy + dz * uz
        radius = hypot(x, y)
        toward = atan2(y, x) if radius > ON_AXIS_MM else min(max(start[0], low0), high0)
        away = (toward + tau) % tau - pi  # toward + pi, wrapped
        pans = ((toward, radius), (away, -radius)) if cos(toward - start[0]) >= 0.0 else ((away, -radius),
                                                                                          (toward, radius))
        side = copysign(1.0, sin(knee_sign * start[2] + bend_offset))
        for pan, along in pans:
            if not low0 - SLACK_RAD <= pan <= high0 + SLACK_RAD:
                continue
            u = along - l0
            cos_bend = (u * u + v * v - l1 * l1 - l2 * l2) / (2.0 * l1 * l2)
            if not -1.0 - PARALLEL <= cos_bend <= 1.0 + PARALLEL:
                continue
            bend = acos(min(max(cos_bend, -1.0), 1.0))
            aim, across = atan2(v, u), l1 + l2 * cos(bend)
            for sign in (side, -side):
                thigh = (aim - atan2(l2 * sin(sign * bend), across) - offset + pi) % tau - pi
                knee = (knee_sign * (sign * bend - bend_offset) + pi) % tau - pi
                if low1 - SLACK_RAD <= thigh <= high1 + SLACK_RAD and low2 - SLACK_RAD <= knee <= high2 + SLACK_RAD:
                    return (min(max(pan, low0), high0), min(max(thigh, low1), high1), min(max(knee, low2), high2))
        return None


def _floats(*vectors: FloatArray) -> list[float]:
    return [float(x) for v in vectors for x in v]


def _angle(bone: FloatArray, out: FloatArray, up: FloatArray) -> float:
    """A bone's direction in the arm's plane, from ``out`` toward ``up`` (rad)."""
    return math.atan2(float(bone @ up), float(bone @ out))


class PanPlanar:
    """The closed form for L chains that are each a pan joint with a planar two-link arm."""

    def __init__(self, legs: list[_Leg]) -> None:
        self.legs = legs

    @classmethod
    def of(cls, chains: Chains) -> PanPlanar | None:
        """The closed form of ``chains``, or None when some chain is not of this kind."""
        if chains.joints != 3:
            return None
        legs = []
        for i in range(chains.count):
            a0, b0 = chains.axis[i, 0], chains.bone[i, 0] / chains.length[i, 0]
            normal = np.cross(a0, b0)  # of the arm's plane, which holds b0 and a0
            n, n2 = chains.axis[i, 1], chains.axis[i, 2]
            if np.linalg.norm(np.cross(n, normal)) > PARALLEL or np.linalg.norm(np.cross(n, n2)) > PARALLEL:
                return None
            up = np.cross(n, b0)  # the direction a positive turn of the second joint takes b0 toward (+-a0)
            offset = _angle(chains.bone[i, 1], b0, up)
            frame = chains.frame[i]
            legs.append(_Leg._make([
                *_floats(chains.root[i], frame @ b0, frame @ normal, frame @ up, chains.length[i]),
                float(np.sign(n @ n2)), offset, _angle(chains.bone[i, 2], b0, up) - offset,
                *_floats(np.column_stack([chains.lower[i], chains.upper[i]]).ravel())]))
        return cls(legs)

    def solve(self, target: FloatArray, start: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(angles (L, 3), foot (L, 3), error_mm (L,)); a chain with no exact solution within the limits keeps its
        start (clamped to the limits), and its error says how far that is."""
        angles, feet, errors = [], [], []
        for leg, goal, begin in zip(self.legs, target.tolist(), start.tolist(), strict=True):
            q = leg.solve(goal, begin) or (min(max(begin[0], leg.low0), leg.high0),
                                           min(max(begin[1], leg.low1), leg.high1),
                                           min(max(begin[2], leg.low2), leg.high2))
            foot = leg.foot(*q)
            angles.append(q)
            feet.append(foot)
            errors.append(math.dist(foot, goal))
        return np.array(angles), np.array(feet), np.array(errors)
