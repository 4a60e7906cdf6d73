"""Which beams a head sweep casts, and the log of what they hit: pure bookkeeping over numpy arrays."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt

from tether.planners.scene import FloatArray, Hits

#: Share of a beam step by which a grid angle may miss a tick's end and still belong to it (float rounding).
GRID_SLACK = 1e-9


def beams_crossed(start: float, step: float, before: float, after: float
                  ) -> tuple[npt.NDArray[np.int64], FloatArray, FloatArray]:
    """The grid beams ``start + k * step`` that a head moving from ``before`` to ``after`` sweeps: ``k``, their
    angles, and where within the move each lies (0 at ``before``, 1 at ``after``). A beam at ``after`` belongs to
    this move, one at ``before`` to the move before it, so a beam is never cast twice in a row. In sweep order."""
    if after == before:
        empty = np.zeros(0)
        return np.zeros(0, dtype=np.int64), empty, empty
    low, high = sorted(((before - start) / step, (after - start) / step))
    k = np.arange(math.floor(low) - 1, math.ceil(high) + 2, dtype=np.int64)
    position = k.astype(np.float64)
    b, a = (before - start) / step, (after - start) / step
    if after > before:
        keep = (position > b + GRID_SLACK) & (position <= a + GRID_SLACK)
    else:  # in the order the head meets them
        keep = (position < b - GRID_SLACK) & (position >= a - GRID_SLACK)
        k, keep = k[::-1], keep[::-1]
    k = k[keep]
    angles = start + k * step
    fraction: FloatArray = np.clip((angles - before) / (after - before), 0.0, 1.0)
    return k, angles.astype(np.float64), fraction


class BeamLog:
    """The newest ``capacity`` beams in order, and the newest beam in each angular bin of one revolution."""

    def __init__(self, capacity: int, bins: int) -> None:
        self.capacity, self.bins = capacity, bins
        self.angle = np.zeros(capacity)
        self.range = np.zeros(capacity)
        self.hit = np.zeros(capacity, dtype=bool)
        self.point = np.zeros((capacity, 3))
        self.object = np.zeros(capacity, dtype=np.int64)
        self.t = np.zeros(capacity)
        self.bin_range = np.full(bins, np.nan)
        self.bin_object = np.full(bins, -1, dtype=np.int64)
        self.count = 0
        self.newest_k = 0

    def clear(self) -> None:
        self.count = 0
        self.bin_range[:] = np.nan
        self.bin_object[:] = -1

    def add(self, k: npt.NDArray[np.int64], angles: FloatArray, hits: Hits, t: FloatArray) -> None:
        n = len(k)
        if n > self.capacity:  # more than the log holds: only the newest survive anyway
            k, angles, t = k[-self.capacity:], angles[-self.capacity:], t[-self.capacity:]
            hits = Hits(hits.distance[-self.capacity:], hits.hit[-self.capacity:], hits.shape[-self.capacity:],
                        hits.point[-self.capacity:])
            n = self.capacity
        slots = (self.count + np.arange(n)) % self.capacity
        self.angle[slots], self.range[slots], self.hit[slots] = angles, hits.distance, hits.hit
        self.point[slots], self.object[slots], self.t[slots] = hits.point, hits.shape, t
        bins = k % self.bins
        # A miss reads +inf, out of [range_min, range_max] as sensor_msgs/LaserScan has it, so that no range
        # alone can be taken for a return at range_max.
        self.bin_range[bins], self.bin_object[bins] = np.where(hits.hit, hits.distance, np.inf), hits.shape
        self.count += n
        self.newest_k = int(k[-1])

    def _order(self, last: int | None) -> npt.NDArray[np.int64]:
        kept = min(self.count, self.capacity)
        if last is not None:
            kept = min(kept, last)
        return (self.count - kept + np.arange(kept)) % self.capacity

    def beams(self, last: int | None = None, *, rounded: bool = False) -> dict[str, list[Any]]:
        """The newest beams, oldest first, as JSON-ready lists; ``rounded`` to a µm, a nanoradian and a
        nanosecond (far below any lidar's resolution), which keeps a reply of MAX_HISTORY beams inside a frame."""
        i = self._order(last)
        mm, fine = (3, 9) if rounded else (None, None)
        return {"angle_rad": _list(self.angle[i], fine), "range_mm": _list(self.range[i], mm),
                "hit": self.hit[i].tolist(), "point_mm": _list(self.point[i], mm),
                "object": self.object[i].tolist(), "t_s": _list(self.t[i], fine)}

    def revolution(self) -> dict[str, Any]:
        """The newest beam per bin, as a LaserScan holds them, in JSON (which has no Infinity): a range is null
        where there was no return; its object tells a miss (-1) from a bin not cast yet this session (null)."""
        cast = ~np.isnan(self.bin_range)
        ranges = [r if math.isfinite(r) else None for r in self.bin_range.tolist()]
        objects = [o if c else None for o, c in zip(self.bin_object.tolist(), cast.tolist(), strict=True)]
        return {"ranges": ranges, "objects": objects, "beams": self.count,
                "revolution": self.newest_k // self.bins if self.count else 0}


def _list(values: FloatArray, decimals: int | None) -> list[Any]:
    as_list: list[Any] = (values if decimals is None else values.round(decimals)).tolist()
    return as_list

