"""Batches from the interpreter into plannable segments: lengths, directions, caps, junctions, rest points."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tether.planners.base import FloatArray
from tether.planners.gcode.interpreter import Batch, Modal
from tether.planners.gcode.motion import MachineLimits, Segments, junction_caps, unit_vectors


@dataclass(frozen=True)
class Mark:
    """Something that happens when the path reaches the start of segment ``index``: an e-stop (M112) or a
    progress report (M73)."""

    index: int
    kind: str
    value: float
    line: int


def _row_min(values: FloatArray, initial: float) -> FloatArray:
    """The least of each row of (n, 4) ``values`` and ``initial``: column by column (a reduction along rows of
    four is several times slower in numpy)."""
    least: FloatArray = np.minimum(np.minimum(np.minimum(values[:, 0], values[:, 1]),
                                              np.minimum(values[:, 2], values[:, 3])), initial)
    return least


class SegmentBuilder:
    """Turns batches into Segments, numbering them from 0 over the whole job, and remembers the direction of the
    last segment so the junction between two batches is planned like any other. With ``keep_modals`` it keeps
    every modal state by number (the daemon needs them for the journal; the preflight does not)."""

    def __init__(self, limits: MachineLimits, keep_modals: bool = False) -> None:
        self.limits = limits
        self.count = 0
        self.keep_modals = keep_modals
        self.modals: dict[int, Modal] = {}
        self._last_unit = np.zeros((1, 4))
        self._rest_next = True  # the job starts at rest

    def _limit_columns(self, batch: Batch) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Per segment: axis speed limits (n, 4), axis accelerations (n, 4), and (n, 3) print, travel and retract
        accelerations, from the modal state each segment was made under."""
        ids, inverse = np.unique(batch.modal_id, return_inverse=True)
        rows = [batch.modals[int(i)].limits for i in ids]
        speed = np.array([r.max_speed_mm_s for r in rows if r is not None])
        accel = np.array([r.max_accel_mm_s2 for r in rows if r is not None])
        kinds = np.array([(r.print_accel_mm_s2, r.travel_accel_mm_s2, r.retract_accel_mm_s2)
                          for r in rows if r is not None])
        return speed[inverse], accel[inverse], kinds[inverse]

    def build(self, batch: Batch) -> tuple[Segments, list[Mark]]:
        if self.keep_modals:
            self.modals.update(batch.modals)
        n = len(batch)
        starts = np.vstack((batch.start[None, :], batch.end[:-1])) if n else np.empty((0, 4))
        delta = batch.end - starts
        length, unit = unit_vectors(delta)
        if n:
            axis_speed, axis_accel, kinds = self._limit_columns(batch)
        else:
            axis_speed = axis_accel = np.empty((0, 4))
            kinds = np.empty((0, 3))
        with np.errstate(divide="ignore"):
            speed_cap = _row_min(axis_speed / np.abs(unit), self.limits.max_speed_mm_s)
            accel_cap = _row_min(axis_accel / np.abs(unit), self.limits.max_accel_mm_s2)
        xyz = (delta[:, 0] != 0.0) | (delta[:, 1] != 0.0) | (delta[:, 2] != 0.0)
        kind_accel = np.where(xyz & (delta[:, 3] > 0.0), kinds[:, 0], np.where(xyz, kinds[:, 1], kinds[:, 2]))
        accel = np.minimum(accel_cap, kind_accel)
        axis_cap2 = speed_cap * speed_cap
        cruise2 = np.minimum(batch.feed_mm_s * batch.feed_mm_s, axis_cap2)
        previous = np.vstack((self._last_unit, unit[:-1])) if n else np.empty((0, 4))
        junction2 = junction_caps(previous, unit, accel, self.limits)
        if n and self._rest_next:
            junction2[0] = 0.0
        if n:
            self._last_unit = unit[-1:]
            self._rest_next = False
        segments = Segments(starts, delta, length, cruise2, axis_cap2, accel, junction2, np.zeros(n),
                            batch.line, batch.offset, batch.command, batch.modal_id, batch.feed_mm_s)
        marks: list[Mark] = []
        event = batch.event
        if event is not None:
            at = self.count + n
            if event.kind == "dwell" or event.kind == "sync":
                self._rest_next = True
                if event.kind == "dwell" and event.value > 0.0:
                    here = batch.end[-1:] if n else batch.start[None, :]
                    last_modal = batch.modal_id[-1] if n else float(max(batch.modals))
                    dwell = Segments(here.copy(), np.zeros((1, 4)), np.zeros(1), np.zeros(1), np.zeros(1),
                                     np.ones(1), np.zeros(1), np.array([event.value]), np.array([event.line],
                                     dtype=float), np.array([event.offset], dtype=float),
                                     np.array([batch.command[-1] if n else -1.0]), np.array([last_modal]),
                                     np.zeros(1))
                    segments = Segments.concat([segments, dwell])
            else:
                marks.append(Mark(at, event.kind, event.value, event.line))
        self.count += len(segments)
        return segments, marks
