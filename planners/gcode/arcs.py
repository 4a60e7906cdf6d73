"""G2/G3 arcs in the XY plane as chords within a tolerance, and their true length."""

from __future__ import annotations

import math

import numpy as np

from tether.planners.base import FloatArray

#: How far the end may be off the circle through the start (mm): slicers round coordinates to 3 decimals.
RADIUS_MISMATCH_MM = 0.05
#: The most chords one arc may take: a full circle of 20 km radius at 0.01 mm tolerance. Beyond that the numbers
#: are a mistake, and the points would not fit in memory.
MAX_ARC_CHORDS = 100_000


class ArcError(ValueError):
    pass


def arc_center(start: tuple[float, float], end: tuple[float, float], clockwise: bool, *,
               offset: tuple[float, float] | None = None, radius: float | None = None) -> tuple[float, float]:
    """The centre from the I/J offset (relative to the start) or from R (negative R: the arc over 180 degrees)."""
    if offset is not None:
        cx, cy = start[0] + offset[0], start[1] + offset[1]
        r_start = math.hypot(start[0] - cx, start[1] - cy)
        r_end = math.hypot(end[0] - cx, end[1] - cy)
        if r_start == 0.0:
            raise ArcError("the arc's centre is its start point (I and J are both 0)")
        if abs(r_start - r_end) > max(RADIUS_MISMATCH_MM, 1e-3 * r_start):
            raise ArcError(f"the end is not on the arc: radius {r_start:.4g} mm at the start, "
                           f"{r_end:.4g} mm at the end")
        return cx, cy
    assert radius is not None
    dx, dy = end[0] - start[0], end[1] - start[1]
    chord = math.hypot(dx, dy)
    if chord == 0.0:
        raise ArcError("an R arc needs an end point different from its start")
    half = chord / 2
    if half > abs(radius) + RADIUS_MISMATCH_MM:
        raise ArcError(f"R {radius:g} mm is too small for a chord of {chord:.4g} mm")
    h = math.sqrt(max(radius * radius - half * half, 0.0))
    # The centre lies on the chord's perpendicular bisector; G2 with positive R turns right of the chord.
    side = -1.0 if clockwise else 1.0
    if radius < 0:
        side = -side
    mx, my = start[0] + dx / 2, start[1] + dy / 2
    return mx - side * h * dy / chord, my + side * h * dx / chord


def arc_sweep(start: tuple[float, float], end: tuple[float, float], center: tuple[float, float],
              clockwise: bool) -> float:
    """Signed swept angle in rad (negative clockwise); a closed arc is a full turn."""
    a0 = math.atan2(start[1] - center[1], start[0] - center[0])
    a1 = math.atan2(end[1] - center[1], end[0] - center[0])
    sweep = a1 - a0
    if clockwise:
        if sweep >= -1e-12:
            sweep -= 2 * math.pi
    elif sweep <= 1e-12:
        sweep += 2 * math.pi
    return sweep


def arc_points(start: FloatArray, end: FloatArray, center: tuple[float, float], sweep: float,
               tolerance_mm: float) -> FloatArray:
    """Chord end points (k, 4) for x, y, z, e from the arc's start (excluded) to ``end`` (exact), each chord within
    ``tolerance_mm`` of the arc; z and e change linearly with the angle."""
    radius = math.hypot(start[0] - center[0], start[1] - center[1])
    tol = min(tolerance_mm, radius)
    max_step = 2.0 * math.acos(1.0 - tol / radius) if tol < radius else math.pi / 2
    count = max(1, math.ceil(abs(sweep) / max_step - 1e-9))
    if count > MAX_ARC_CHORDS:
        raise ArcError(f"an arc of radius {radius:g} mm would take {count:,} chords within the tolerance: no "
                       "machine draws one that large")
    fraction = np.arange(1, count + 1, dtype=float) / count
    angle = math.atan2(start[1] - center[1], start[0] - center[0]) + sweep * fraction
    points = np.empty((count, 4))
    points[:, 0] = center[0] + radius * np.cos(angle)
    points[:, 1] = center[1] + radius * np.sin(angle)
    points[:, 2:] = start[2:] + np.outer(fraction, end[2:] - start[2:])
    points[-1] = end
    return points


def arc_length(radius: float, sweep: float, dz: float) -> float:
    """Length of the arc as an arc (a helix when z changes), not of its chords."""
    return math.hypot(radius * sweep, dz)
