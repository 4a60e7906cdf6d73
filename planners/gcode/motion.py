"""Look-ahead motion planning: trapezoidal velocity per segment, junction deviation at corners, vectorized.

Segments are straight in x, y, z, e. The path parameter s of a segment is its XYZ length (its E length for a move
of the extruder alone), and every axis follows s linearly, so E is planned with XYZ. Each segment has a cruise cap
(its feed, and each axis' speed limit along its direction), an acceleration (M204 print, travel or retract, and
each axis' limit along its direction) and a cap on its entry speed (the junction with the previous segment: zero
at rest points such as dwells and M400).

``plan`` finds the fastest profile that keeps every cap and can stop at the end of the window, with two passes
that are each a running minimum (numpy accumulate) over cumulative "2 a d" sums, so a window of thousands of
segments plans in microseconds per segment. The entry speed may be above the caps (the speed factor was just
lowered, or the machine must stop now): the profile then decelerates at the full acceleration, which is the
fastest legal way down, and it never breaks a junction cap that the previous plan kept.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from tether.planners.base import FloatArray

SQRT2_MINUS_1 = math.sqrt(2.0) - 1.0


@dataclass(frozen=True)
class MachineLimits:
    """The planner's view of the machine: effector speed and acceleration limits (mm/s, mm/s²), the junction
    deviation (mm, as Klipper's square_corner_velocity defines it) and the largest step of extruder speed allowed
    at a corner (mm/s)."""

    max_speed_mm_s: float
    max_accel_mm_s2: float
    square_corner_velocity_mm_s: float
    extruder_corner_velocity_mm_s: float


@dataclass
class Segments:
    """Struct of arrays, one row a segment."""

    start: FloatArray  # (n, 4) x, y, z, e at the start, mm
    delta: FloatArray  # (n, 4)
    length: FloatArray  # path parameter length (XYZ, or E for an extruder-only move), mm
    cruise2: FloatArray  # cruise cap squared at speed factor 1 (feed and axis limits), (mm/s)²
    axis_cap2: FloatArray  # the axis limits alone, squared: the speed factor cannot lift the cap above this
    accel: FloatArray  # mm/s²
    junction2: FloatArray  # cap on the entry speed squared; 0 at a rest point
    dwell_s: FloatArray  # > 0 for a dwell (a segment of zero length)
    line: FloatArray
    offset: FloatArray
    command: FloatArray
    modal: FloatArray  # number of the modal state the segment was made under
    feed: FloatArray  # the requested feed (mm/s, M220 applied), for the journal

    def __len__(self) -> int:
        return len(self.length)

    def take(self, index: slice | FloatArray) -> Segments:
        return Segments(*(getattr(self, name)[index] for name in _FIELDS))

    @staticmethod
    def concat(parts: list[Segments]) -> Segments:
        return Segments(*(np.concatenate([getattr(p, name) for p in parts]) for name in _FIELDS))


_FIELDS = tuple(Segments.__dataclass_fields__)


def empty_segments() -> Segments:
    return Segments(np.empty((0, 4)), np.empty((0, 4)), *(np.empty(0) for _ in _FIELDS[2:]))


def unit_vectors(delta: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Path length and d(x, y, z, e)/ds per segment."""
    xyz = np.sqrt(np.einsum("ij,ij->i", delta[:, :3], delta[:, :3]))
    length = np.where(xyz > 0.0, xyz, np.abs(delta[:, 3]))
    with np.errstate(invalid="ignore", divide="ignore"):
        unit = np.where(length[:, None] > 0.0, delta / length[:, None], 0.0)
    return length, unit


def junction_caps(prev_unit: FloatArray, unit: FloatArray, accel: FloatArray, limits: MachineLimits) -> FloatArray:
    """Entry speed cap squared where a segment of direction ``prev_unit`` meets one of ``unit`` (rows).

    Junction deviation (after grbl and Klipper): the corner may be taken at the speed at which a circle of radius
    R, tangent to both segments, is driven at the full acceleration, with R set by the deviation
    scv² (√2 - 1) / a. A corner where either side has no XYZ motion is taken from rest, and the extruder's speed
    may not jump by more than its corner velocity."""
    deviation = limits.square_corner_velocity_mm_s ** 2 * SQRT2_MINUS_1 / accel
    a_xyz, b_xyz = prev_unit[:, :3], unit[:, :3]
    moving = (np.einsum("ij,ij->i", a_xyz, a_xyz) > 0.5) & (np.einsum("ij,ij->i", b_xyz, b_xyz) > 0.5)
    cos_theta = -np.einsum("ij,ij->i", a_xyz, b_xyz)
    sin_half = np.sqrt(np.clip(0.5 * (1.0 - cos_theta), 0.0, 1.0))
    with np.errstate(divide="ignore"):
        corner2 = np.where(sin_half < 1.0 - 1e-12, accel * deviation * sin_half / (1.0 - sin_half), np.inf)
    # A straight continuation (theta = 180 degrees between -a and b) has sin_half = 1 - tiny: no cap from it.
    corner2 = np.where(cos_theta < -0.999999999, np.inf, corner2)
    e_step = np.abs(prev_unit[:, 3] - unit[:, 3])
    with np.errstate(divide="ignore"):
        extruder2 = np.where(e_step > 0.0, (limits.extruder_corner_velocity_mm_s / e_step) ** 2, np.inf)
    return np.where(moving, np.minimum(corner2, extruder2), 0.0)


@dataclass
class Profile:
    """The velocity profile of a run of segments: phase 1 from ``v_entry`` to ``v_peak`` at ``a1`` (signed),
    cruise at ``v_peak``, phase 3 to ``v_exit`` at ``a3``; ``t1``, ``t2``, ``t3`` the phase durations (a dwell is
    all ``t2`` at zero speed) and ``t0`` the start time of each segment from the window's start."""

    v_entry: FloatArray
    v_peak: FloatArray
    v_exit: FloatArray
    a1: FloatArray
    a3: FloatArray
    t1: FloatArray
    t2: FloatArray
    t3: FloatArray
    t0: FloatArray
    duration: FloatArray
    #: The first segment the profile does not cover to its end (it comes to rest inside it: a stop, or a start
    #: that cannot move); ``len`` when it covers them all. Nothing after it is reached.
    stall: int = 0

    def head(self, n: int) -> Profile:
        """The profile of the first ``n`` segments."""
        return Profile(self.v_entry[:n], self.v_peak[:n], self.v_exit[:n], self.a1[:n], self.a3[:n], self.t1[:n],
                       self.t2[:n], self.t3[:n], self.t0[:n], self.duration[:n], min(self.stall, n))


def plan(seg: Segments, v0: float, *, speed_factor: float = 1.0, stop: bool = False,
         end_at_rest: bool = True) -> tuple[Profile, int]:
    """The profile of ``seg`` starting at speed ``v0``; with ``stop`` every cap is zero (come to rest as soon as
    the acceleration allows). Also returns how many leading segments are final: no segment that comes after
    the window can change them (their distance to the window's end covers a stop from the fastest cap)."""
    n = len(seg)
    two_ad = 2.0 * seg.accel * seg.length
    cap2 = np.zeros(n) if stop else np.minimum(seg.cruise2 * (speed_factor * speed_factor), seg.axis_cap2)
    # Entry caps: the junction, and the cruise caps of the segments on both sides of it.
    entry_cap = np.minimum(seg.junction2, cap2)
    entry_cap[1:] = np.minimum(entry_cap[1:], cap2[:-1])
    entry_cap[0] = math.inf  # the start is where the machine is, at v0
    dwell = seg.dwell_s > 0.0
    # Backward pass: E_i = min_{j >= i} (M_j + C_j) - C_i, with M_n = 0 at the window's end.
    c = np.concatenate(([0.0], np.cumsum(two_ad)))
    m = np.concatenate((entry_cap, [0.0 if end_at_rest else math.inf]))
    backward = np.minimum.accumulate((m + c)[::-1])[::-1] - c
    # Forward pass from v0: F_i = min(E_i, F_{i-1} + 2 a d), but never below F_{i-1} - 2 a d (the fastest
    # deceleration): F_i = max(min_{j <= i}(E_j - C_j) + C_i, v0² - C_i), clipped at 0.
    v02 = v0 * v0
    backward[0] = v02
    forward = np.minimum.accumulate(backward - c) + c
    forward = np.maximum(forward, v02 - c)
    # Clipped at 0, and so is what is left of v0² - C_i by rounding when a stop takes exactly the whole path (a
    # few ulps of v0²: a speed of micrometres a second that would keep the job from ever ending at rest).
    forward = np.where(forward > 1e-12 * (v02 + c), forward, 0.0)
    ve2, vx2 = forward[:-1], forward[1:]
    ve, vx = np.sqrt(ve2), np.sqrt(vx2)
    a = seg.accel
    over = (ve2 > cap2 * (1 + 1e-12)) | (vx2 > cap2 * (1 + 1e-12))
    # Normal: accelerate to the peak the distance allows (at most the cap). Over a cap: decelerate to the cap
    # (or to the exit speed, if that is above the cap), cruise, then go to the exit speed.
    vp_normal = np.maximum(np.sqrt(np.minimum(cap2, (two_ad + ve2 + vx2) / 2.0)), np.maximum(ve, vx))
    vp_over = np.minimum(np.sqrt(np.maximum(cap2, vx2)), ve)
    vp = np.where(over, np.maximum(vp_over, vx), vp_normal)
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = np.abs(vp - ve) / a
        t3 = np.abs(vp - vx) / a
        d1 = np.abs(vp * vp - ve2) / (2.0 * a)
        d3 = np.abs(vp * vp - vx2) / (2.0 * a)
        d2 = np.maximum(seg.length - d1 - d3, 0.0)
        t2 = np.where(vp > 0.0, d2 / vp, 0.0)
    t1 = np.where(dwell, 0.0, np.nan_to_num(t1))
    t3 = np.where(dwell, 0.0, np.nan_to_num(t3))
    t2 = np.where(dwell, seg.dwell_s, t2)
    a1 = np.where(vp >= ve, a, -a)
    a3 = np.where(vx >= vp, a, -a)
    duration = t1 + t2 + t3
    t0 = np.concatenate(([0.0], np.cumsum(duration)[:-1]))
    short = (vp <= 0.0) & (seg.length - d1 - d3 > 1e-9) & ~dwell
    stall = int(np.argmax(short)) if short.any() else n
    # Final segments: those whose remaining distance to the window's end covers a stop from the fastest cap.
    fastest2 = float(np.max(cap2)) if n else 0.0
    final = int(np.searchsorted(c, c[-1] - fastest2, side="right")) - 1 if end_at_rest else n
    final = max(0, min(final, n))
    return Profile(ve, vp, vx, a1, a3, t1, t2, t3, t0, duration, stall), min(final, stall)


def distance_at(profile: Profile, index: npt.NDArray[np.integer[Any]],
                t: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Distance, speed and acceleration along segment ``index`` (rows of the profile) at time ``t`` from its start."""
    ve, vp, a1, a3 = profile.v_entry[index], profile.v_peak[index], profile.a1[index], profile.a3[index]
    t1, t2 = profile.t1[index], profile.t2[index]
    t = np.clip(t, 0.0, profile.duration[index])
    in1 = t < t1
    in3 = t > t1 + t2
    d1 = ve * t1 + 0.5 * a1 * t1 * t1
    tc = np.clip(t - t1, 0.0, t2)
    t3 = np.maximum(t - t1 - t2, 0.0)
    s = np.where(in1, ve * t + 0.5 * a1 * t * t, d1 + vp * tc + vp * t3 + 0.5 * a3 * t3 * t3)
    v = np.where(in1, ve + a1 * t, np.where(in3, vp + a3 * t3, vp))
    acc = np.where(in1, a1, np.where(in3, a3, 0.0))
    return s, v, acc
