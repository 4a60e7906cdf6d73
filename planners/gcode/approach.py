"""The way back onto the path after a restart (resume from the journal): up, over, down, never through the part.

From where the nozzle is, it rises straight up to a safe height (``clearance_mm`` above the highest point printed
so far and above the resume point, never lower than where it already is, and within the build volume's top
when the part allows it), moves over at that height to above the resume point, then descends straight onto it.
Each leg starts and ends at rest, at a share of the effector's limits, planned and followed like any path
(``Runner``), so pause and reverse work on it too.
"""

from __future__ import annotations

import numpy as np

from tether.planners.base import FloatArray
from tether.planners.gcode.motion import Segments, unit_vectors
from tether.planners.gcode.runner import PathStore

#: Legs shorter than this (mm) are left out.
MIN_LEG_MM = 1e-6


def approach_points(here: FloatArray, target: FloatArray, top_z_mm: float, clearance_mm: float,
                    ceiling_z_mm: float) -> FloatArray:
    """The corners (k, 3) of the way from ``here`` to ``target`` (x, y, z, mm), both ends included."""
    safe = max(top_z_mm, float(target[2])) + clearance_mm
    safe = max(min(safe, ceiling_z_mm), max(top_z_mm, float(target[2])))  # the part's top, if the volume is short
    safe = max(safe, float(here[2]))
    corners = [here[:3], np.array([here[0], here[1], safe]), np.array([target[0], target[1], safe]), target[:3]]
    kept = [corners[0]]
    for point in corners[1:]:
        if float(np.linalg.norm(point - kept[-1])) > MIN_LEG_MM:
            kept.append(point)
    kept[-1] = target[:3]  # the way ends exactly on the path
    return np.array(kept, dtype=float)


def approach_store(points: FloatArray, speed_mm_s: float, accel_mm_s2: float) -> PathStore:
    """A complete path store of the legs between ``points`` (two or more), each from rest to rest; its E column
    stays 0 (the extruder holds while the nozzle travels)."""
    store = PathStore(np.array([*points[0], 0.0]))
    if len(points) >= 2:
        n = len(points) - 1
        start = np.column_stack((points[:-1], np.zeros(n)))
        delta = np.column_stack((np.diff(points, axis=0), np.zeros(n)))
        length, _ = unit_vectors(delta)
        cap2 = np.full(n, speed_mm_s * speed_mm_s)
        zeros = np.zeros(n)
        store.append(Segments(start, delta, length, cap2, cap2, np.full(n, accel_mm_s2), zeros, zeros, zeros,
                              zeros, np.arange(n, dtype=float), zeros, np.full(n, speed_mm_s)), [])
    store.complete = True
    return store
