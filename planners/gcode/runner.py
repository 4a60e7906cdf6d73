"""Executing a planned path live: speed factor, pause, stop and reverse, each within one tick and the limits.

The runner keeps every segment of the job from its start (``PathStore``: reverse needs the executed path) and a
cursor on it: segment index, distance into the segment, speed and direction. It plans a window ahead of the
cursor with ``motion.plan`` and follows that profile tick by tick. Whenever what is asked changes (speed factor,
pause, stop, reverse, resume) it plans again from the cursor's present state, so the change starts at the next
tick; ``plan`` decelerates at the full acceleration when the new caps are below the present speed, so every ramp
keeps the limits. It also plans again once the cursor reaches the part of the window whose profile depends on
the window's end, so the path is never planned past what is known. That re-plan (about 1 ms for a window of 1024
segments) is normally done ahead, between ticks (``plan_ahead``), so the tick itself plans only when what is asked
changes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tether.planners.base import FloatArray
from tether.planners.gcode.motion import Profile, Segments, distance_at, empty_segments, plan, unit_vectors
from tether.planners.gcode.path import Mark

#: Distance (mm) under which a segment's remainder counts as done.
EPS_MM = 1e-9


class PathStore:
    """All segments of the job in order, in growing chunks, with global indices, from ``origin`` (x, y, z, e mm:
    where the path starts, the cursor's place until the first segment is read)."""

    def __init__(self, origin: FloatArray) -> None:
        self.origin = np.array(origin, dtype=float)
        self._chunks: list[Segments] = []
        self._first: list[int] = []  # global index of each chunk's first segment
        self._length_before: list[float] = []  # path length before each chunk, mm
        self._total_mm = 0.0
        self.count = 0
        self.complete = False  # the program has been read to its end
        self.marks: dict[int, list[Mark]] = {}
        self._cache: tuple[int, int, Segments] | None = None

    def append(self, segments: Segments, marks: list[Mark]) -> None:
        if len(segments):
            self._chunks.append(segments)
            self._first.append(self.count)
            self._length_before.append(self._total_mm)
            self._total_mm += float(np.sum(segments.length))
            self.count += len(segments)
        for mark in marks:
            self.marks.setdefault(mark.index, []).append(mark)

    @property
    def length_mm(self) -> float:
        """The path length the store holds."""
        return self._total_mm

    def window(self, start: int, stop: int) -> Segments:
        """Segments [start, stop) as one Segments (stop clipped to what is known)."""
        stop = min(stop, self.count)
        if stop <= start:
            return empty_segments()
        if self._cache is not None and self._cache[0] == start and self._cache[1] == stop:
            return self._cache[2]
        first = int(np.searchsorted(self._first, start, side="right")) - 1
        parts, index = [], first
        while index < len(self._chunks) and self._first[index] < stop:
            chunk = self._chunks[index]
            lo = max(start - self._first[index], 0)
            hi = min(stop - self._first[index], len(chunk))
            parts.append(chunk.take(slice(lo, hi)))
            index += 1
        result = Segments.concat(parts) if len(parts) != 1 else parts[0]
        self._cache = (start, stop, result)
        return result

    def length_before(self, index: int) -> float:
        """Path length (mm) from the store's first segment to the start of segment ``index``."""
        if index <= 0 or not self._chunks:
            return 0.0
        chunk = int(np.searchsorted(self._first, index, side="right")) - 1
        inside = index - self._first[chunk]
        return self._length_before[chunk] + float(np.sum(self._chunks[chunk].length[:inside]))

    def row(self, index: int) -> Segments:
        return self.window(index, index + 1)


@dataclass
class Cursor:
    index: int = 0  # segment
    s_mm: float = 0.0  # distance into it, from its start in the forward direction
    speed_mm_s: float = 0.0  # >= 0, along ``direction``
    direction: int = 1  # +1 forward, -1 reverse


@dataclass
class _Window:
    """A planned run of segments in travel order, starting at the cursor."""

    seg: Segments
    profile: Profile
    indices: list[int]  # the path index of each planned segment
    final: int  # how many leading segments are final
    position: int = 0  # which planned segment the cursor is in
    t_s: float = 0.0  # time into it


class Runner:
    def __init__(self, store: PathStore, window_segments: int) -> None:
        self.store = store
        self.window_segments = window_segments
        self.cursor = Cursor()
        self.speed_factor = 1.0
        self._plan: _Window | None = None
        self._mode: tuple[int, bool, float] | None = None  # (direction, stop, factor) of the plan
        self.passed_marks: list[Mark] = []

    def invalidate(self) -> None:
        self._plan = None

    # ----- planning --------------------------------------------------------------------------------------------

    def _forward_window(self) -> tuple[Segments, list[int]]:
        c = self.cursor
        seg = self.store.window(c.index, c.index + self.window_segments)
        seg = _trim_front(seg, c.s_mm)
        return seg, list(range(c.index, c.index + len(seg)))

    def _reverse_window(self) -> tuple[Segments, list[int]]:
        c = self.cursor
        lo = max(0, c.index - self.window_segments + 1)
        seg = self.store.window(lo, c.index + 1)
        seg = _reverse(seg)
        # The first reversed segment is the part of the current one already driven.
        seg = _trim_front(seg, float(seg.length[0]) - c.s_mm) if len(seg) else seg
        return seg, list(range(c.index, lo - 1, -1))

    def _replan(self, direction: int, stop: bool) -> None:
        seg, indices = self._forward_window() if direction > 0 else self._reverse_window()
        if len(seg) == 0:
            self._plan = None
            return
        # Every window ends at rest: past its end nothing is known (or the path ends there).
        profile, final = plan(seg, self.cursor.speed_mm_s, speed_factor=self.speed_factor, stop=stop)
        at_end = (direction > 0 and self.store.complete and indices[-1] == self.store.count - 1) or (
            direction < 0 and indices[-1] == 0)
        if profile.stall < len(seg):
            # The plan comes to rest inside segment ``stall``: that is as far as this plan goes.
            keep = profile.stall + 1
            seg, indices = seg.take(slice(0, keep)), indices[:keep]
            profile = profile.head(keep)
            final, at_end = keep, True
        self._plan = _Window(seg, profile, indices, len(seg) if at_end else final)
        self._mode = (direction, stop, self.speed_factor)

    def plan_ahead(self) -> bool:
        """Between ticks: plan again from the cursor once it is halfway through the window's final part and more of
        the path is known than the window holds, so that the tick seldom has to. True when it planned."""
        p, mode = self._plan, self._mode
        if p is None or mode is None or p.final >= len(p.seg) or 2 * p.position < p.final:
            return False
        direction, stop, _ = mode
        beyond = (self.store.count > p.indices[-1] + 1) if direction > 0 else p.indices[-1] > 0
        if not beyond:
            return False
        self._replan(direction, stop)
        return True

    # ----- following -------------------------------------------------------------------------------------------

    def step(self, dt_s: float, direction: int, stop: bool) -> tuple[FloatArray, FloatArray, bool]:
        """Advance by ``dt_s``; returns (x, y, z, e position, velocity, at rest at the end of what was asked)."""
        c = self.cursor
        if direction != c.direction:
            if c.speed_mm_s > 0.0:
                stop, direction = True, c.direction  # come to rest first, then turn round
            else:
                c.direction = direction
                self._plan = None
        p = self._plan
        if p is None or self._mode != (direction, stop, self.speed_factor) or p.position >= p.final < len(p.seg):
            self._replan(direction, stop)
        p = self._plan
        if p is None:
            c.speed_mm_s = 0.0
            return self.point(), np.zeros(4), True
        remaining = dt_s
        while True:
            k = p.position
            duration = float(p.profile.duration[k])
            if p.t_s + remaining <= duration or k == len(p.seg) - 1:
                p.t_s = min(p.t_s + remaining, duration)
                break
            remaining -= duration - p.t_s
            p.position, p.t_s = k + 1, 0.0
            if p.position >= p.final and p.final < len(p.seg):
                # Past the final part: plan again from the end of the segment just finished.
                self._set_cursor(p, p.position - 1, float(p.profile.duration[k]))
                self._replan(direction, stop)
                if self._plan is None:
                    break
                p = self._plan
        k = p.position
        s, v, _ = distance_at(p.profile, np.array([k]), np.array([p.t_s]))
        self._set_cursor(p, k, p.t_s, float(s[0]), float(v[0]))
        done = k == len(p.seg) - 1 and p.t_s >= float(p.profile.duration[k]) - 1e-12 and c.speed_mm_s < 1e-9
        if done:
            c.speed_mm_s = 0.0
        seg = p.seg
        _, unit = unit_vectors(seg.delta[k:k + 1])
        position = seg.start[k] + unit[0] * float(s[0])
        return position, unit[0] * c.speed_mm_s, done

    def _set_cursor(self, p: _Window, k: int, t_s: float, s: float | None = None, v: float | None = None) -> None:
        """Place the path cursor at planned segment ``k`` of window ``p``, ``t_s`` into it."""
        if s is None or v is None:
            ss, vv, _ = distance_at(p.profile, np.array([k]), np.array([t_s]))
            s, v = float(ss[0]), float(vv[0])
        c = self.cursor
        index = p.indices[k]
        planned_len = float(p.seg.length[k])
        full = float(self.store.row(index).length[0])
        if c.direction > 0:
            # A trimmed first segment starts where the cursor was.
            offset = full - planned_len
            c.s_mm = min(offset + s, full)
        else:
            c.s_mm = max(planned_len - s, 0.0) if k == 0 else max(full - s, 0.0)
        previous = c.index
        c.index, c.speed_mm_s = index, v
        if c.direction > 0:
            for passed in range(previous + 1, index + 1):
                self.passed_marks.extend(self.store.marks.get(passed, ()))
        if c.direction > 0 and c.s_mm >= full - EPS_MM and index + 1 < self.store.count:
            c.index, c.s_mm = index + 1, 0.0  # the end of a segment is the start of the next
            self.passed_marks.extend(self.store.marks.get(index + 1, ()))

    def point(self) -> FloatArray:
        """Where the cursor is: x, y, z, e (mm, machine frame)."""
        c = self.cursor
        if self.store.count == 0:
            return self.store.origin.copy()
        row = self.store.row(c.index)
        length = float(row.length[0])
        fraction = c.s_mm / length if length > 0 else 0.0
        point: FloatArray = row.start[0] + row.delta[0] * fraction
        return point


def _trim_front(seg: Segments, skip_mm: float) -> Segments:
    """The same segments with the first one starting ``skip_mm`` along it (its entry cap then is the cursor's)."""
    if len(seg) == 0 or skip_mm <= EPS_MM:
        return seg
    first = seg.take(slice(0, 1))
    length = float(first.length[0])
    keep = max(length - skip_mm, 0.0)
    fraction = skip_mm / length if length > 0 else 1.0
    start = first.start + first.delta * fraction
    delta = first.delta * (1.0 - fraction)
    head = Segments(start, delta, np.array([keep]), first.cruise2, first.axis_cap2, first.accel,
                    np.array([math.inf]), first.dwell_s * 0.0, first.line, first.offset, first.command, first.modal,
                    first.feed)
    return Segments.concat([head, seg.take(slice(1, None))])


def _reverse(seg: Segments) -> Segments:
    """The segments driven backwards: reversed order and direction; a junction keeps its cap; no dwells."""
    r = seg.take(slice(None, None, -1))
    junction = np.concatenate(([math.inf], seg.junction2[:0:-1]))
    return Segments(r.start + r.delta, -r.delta, r.length, r.cruise2, r.axis_cap2, r.accel,
                    np.where(r.dwell_s > 0, 0.0, junction), r.dwell_s * 0.0, r.line, r.offset, r.command, r.modal,
                    r.feed)
