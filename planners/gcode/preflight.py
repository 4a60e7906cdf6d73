"""Preflight: read, plan and check a whole program without moving anything (``tetherctl plan``, and ``load``).

It streams: memory stays bounded whatever the file's size. Checks, each naming the G-code line:
- the nozzle stays inside the build volume (exact for straight segments: the volume is a box);
- every cable stays within its axis' length range (exact per segment: the nearest point of the segment to the
  anchor gives the shortest length, an end the longest);
- the cables can hold the effector still against gravity within [tension_min_n, tension_max_n] at every
  segment end (the tension check);
and per cable, the shortest and longest length and the peak speed, sampled at the loop rate along the time-exact
trajectory, as the daemon would send them.
"""

from __future__ import annotations

import contextlib
import math
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import numpy.typing as npt

from tether.planners.base import FloatArray
from tether.planners.gcode.cables import CableGeometry
from tether.planners.gcode.lexer import GcodeError
from tether.planners.gcode.motion import Profile, Segments, distance_at
from tether.planners.gcode.options import GcodeOptions
from tether.planners.gcode.stream import Lookahead, ProgramReader, ResumePoint, start_point
from tether.planners.gcode.tension import TensionCheck

#: Violations of one kind listed in full; beyond this they are only counted.
LISTED_PER_KIND = 200
#: Trajectory samples processed at once.
SAMPLE_BLOCK = 4096
#: A program planned to run longer than this is refused (a feed or a dwell far too slow, most likely); its
#: trajectory is not sampled past it, so the preflight itself stays bounded.
MAX_DURATION_S = 31 * 24 * 3600.0


def _xyz(point: FloatArray) -> str:
    """A point for a message: mm to the micrometre, no numpy reprs, no 300-digit numbers."""
    return "(" + ", ".join(f"{float(v):.10g}" for v in point) + ")"


@dataclass(frozen=True)
class CableRange:
    low_mm: float
    high_mm: float


@dataclass
class Report:
    moves: int = 0
    path_length_mm: float = 0.0
    extrude_length_mm: float = 0.0
    duration_s: float = 0.0
    segments: int = 0
    lines: int = 0
    cables: dict[str, dict[str, float]] = field(default_factory=dict)
    violations: list[dict[str, Any]] = field(default_factory=list)
    violation_counts: Counter[str] = field(default_factory=Counter)
    unsupported: dict[str, int] = field(default_factory=dict)
    notes: list[dict[str, Any]] = field(default_factory=list)
    extent_mm: dict[str, list[float]] = field(default_factory=dict)

    def add(self, kind: str, line: int, message: str) -> None:
        self.violation_counts[kind] += 1
        if self.violation_counts[kind] <= LISTED_PER_KIND:
            self.violations.append({"line": line, "kind": kind, "message": message})

    @property
    def ok(self) -> bool:
        return not self.violation_counts

    def as_dict(self) -> dict[str, Any]:
        return {"moves": self.moves, "path_length_mm": self.path_length_mm,
                "extrude_length_mm": self.extrude_length_mm, "duration_s": self.duration_s,
                "segments": self.segments, "lines": self.lines, "cables": self.cables,
                "violations": self.violations, "violation_counts": dict(self.violation_counts),
                "unsupported": self.unsupported, "notes": self.notes, "extent_mm": self.extent_mm}


class Preflight:
    """Accumulates the checks and statistics over the chunks of a program."""

    def __init__(self, options: GcodeOptions, ranges: dict[str, CableRange], rate_hz: float,
                 tension: bool = True) -> None:
        self.options = options
        self.geometry: CableGeometry = options.geometry()
        self.low = np.array([ranges[c].low_mm for c in options.cables])
        self.high = np.array([ranges[c].high_mm for c in options.cables])
        self.tension = TensionCheck(self.geometry, options.tension()) if tension else None
        self.dt = 1.0 / rate_hz
        self.report = Report()
        n = len(options.cables)
        self._min = np.full(n, np.inf)
        self._max = np.full(n, -np.inf)
        self._peak = np.zeros(n)
        self._lo = np.full(3, np.inf)
        self._hi = np.full(3, -np.inf)
        self._t = 0.0  # path time at the start of the next chunk
        self._next_sample = 0.0

    def chunk(self, seg: Segments, profile: Profile) -> None:
        self.report.segments += len(seg)
        ends = seg.start[:, :3] + seg.delta[:, :3]
        lines = seg.line.astype(int)
        inside = self._workspace(ends, lines)
        self._cable_ranges(seg, lines, inside)
        if self.tension is not None:
            # Points outside the build volume are refused already; the equilibrium is solved for the others.
            for i in inside[self.tension.infeasible(ends[inside])]:
                self.report.add("tension", int(lines[i]), f"the cables cannot hold the effector at {_xyz(ends[i])} mm "
                                f"with tensions within [{self.options.tension_min_n:g}, "
                                f"{self.options.tension_max_n:g}] N")
        self._sample(seg, profile, lines)
        self._lo = np.minimum(self._lo, ends.min(axis=0, initial=np.inf))
        self._hi = np.maximum(self._hi, ends.max(axis=0, initial=-np.inf))

    def _workspace(self, ends: FloatArray, lines: FloatArray) -> npt.NDArray[np.intp]:
        """Reports the points outside the build volume; returns the indices of those inside."""
        lo, hi = np.array(self.options.build_volume.min_mm), np.array(self.options.build_volume.max_mm)
        out = np.any((ends < lo - 1e-9) | (ends > hi + 1e-9), axis=1)
        for i in np.flatnonzero(out):
            self.report.add("workspace", int(lines[i]), f"{_xyz(ends[i])} mm is outside the build volume "
                            f"{_xyz(lo)}..{_xyz(hi)} mm")
        return np.flatnonzero(~out)

    def _cable_ranges(self, seg: Segments, lines: FloatArray, inside: npt.NDArray[np.intp]) -> None:
        start, delta = seg.start[:, :3], seg.delta[:, :3]
        reach = self.geometry.reach
        # Nearest point of each segment to each anchor: the fraction along the segment, clipped to [0, 1].
        dd = np.einsum("ij,ij->i", delta, delta)
        rel = reach[None, :, :] - start[:, None, :]
        with np.errstate(invalid="ignore", divide="ignore"):
            f = np.clip(np.einsum("kcj,kj->kc", rel, delta) / dd[:, None], 0.0, 1.0)
        f = np.nan_to_num(f)
        nearest = start[:, None, :] + f[:, :, None] * delta[:, None, :]
        shortest = np.linalg.norm(reach[None, :, :] - nearest, axis=2)
        longest = np.maximum(self.geometry.lengths(start), self.geometry.lengths(start + delta))
        self._min = np.minimum(self._min, shortest.min(axis=0, initial=np.inf))
        self._max = np.maximum(self._max, longest.max(axis=0, initial=-np.inf))
        bad = (shortest < self.low - 1e-9) | (longest > self.high + 1e-9)
        bad[np.setdiff1d(np.arange(len(bad)), inside)] = False  # a segment that leaves the volume is refused already
        for k, c in zip(*np.nonzero(bad), strict=True):
            name = self.options.cables[c]
            value = shortest[k, c] if shortest[k, c] < self.low[c] else longest[k, c]
            self.report.add("cable_range", int(lines[k]), f"{name} would be {value:.6g} mm long, outside its range "
                            f"[{self.low[c]:g}, {self.high[c]:g}] mm")

    def _sample(self, seg: Segments, profile: Profile, lines: FloatArray) -> None:
        end = self._t + float(profile.t0[-1] + profile.duration[-1]) if len(seg) else self._t
        if end > MAX_DURATION_S >= self._t:
            over = int(np.searchsorted(self._t + profile.t0 + profile.duration, MAX_DURATION_S))
            self.report.add("duration", int(lines[over]), f"the program would run longer than "
                            f"{MAX_DURATION_S / 86400:g} days (a feed, an acceleration or a dwell far too slow?); it "
                            "is not sampled past that")
        # Past a point outside the build volume the statistics mean nothing (and absurd numbers would make
        # sampling them slow): the program is refused for that point anyway.
        stop = min(end, MAX_DURATION_S) if not self.report.violation_counts["workspace"] else self._next_sample
        if self._next_sample < stop:
            with np.errstate(invalid="ignore", divide="ignore"):
                unit = np.where(seg.length[:, None] > 0, seg.delta / seg.length[:, None], 0.0)[:, :3]
        # In blocks that fit the cache: the temporaries are (block, cables) arrays.
        while self._next_sample < stop:
            here = int(np.clip(np.searchsorted(profile.t0, self._next_sample - self._t, side="right") - 1, 0,
                               len(seg) - 1))
            if seg.dwell_s[here] > 0.0:  # nothing moves in a dwell: on to the first sample after it
                after = self._t + float(profile.t0[here] + profile.duration[here])
                self._next_sample += max(math.ceil((after - self._next_sample) / self.dt), 1) * self.dt
                continue
            times = self._next_sample + self.dt * np.arange(SAMPLE_BLOCK)
            times = times[times < stop]
            local = times - self._t
            index = np.clip(np.searchsorted(profile.t0, local, side="right") - 1, 0, len(seg) - 1)
            s, v, _ = distance_at(profile, index, local - profile.t0[index])
            direction = unit[index]
            points = seg.start[index, :3] + direction * s[:, None]
            lengths = self.geometry.lengths(points)
            rates = self.geometry.rates(points, direction * v[:, None], lengths)
            self._min = np.minimum(self._min, lengths.min(axis=0))
            self._max = np.maximum(self._max, lengths.max(axis=0))
            self._peak = np.maximum(self._peak, np.abs(rates).max(axis=0))
            self._next_sample = float(times[-1]) + self.dt
        self._t = end

    def finish(self, reader: ProgramReader) -> Report:
        r = self.report
        stats = reader.stats
        r.moves, r.path_length_mm, r.extrude_length_mm = stats.moves, stats.path_length_mm, stats.extrude_length_mm
        r.duration_s = self._t
        r.unsupported = dict(stats.unsupported)
        r.notes = [{"line": line, "message": message} for line, message in stats.notes]
        for error in stats.errors:
            r.add("gcode", error.line, f"column {error.column}: {error.message}: {error.text}")
        if np.all(np.isfinite(self._min)):  # nothing sampled (an empty program): no statistics
            r.cables = {name: {"min_mm": float(self._min[i]), "max_mm": float(self._max[i]),
                               "peak_speed_mm_s": float(self._peak[i])} for i, name in enumerate(self.options.cables)}
        if np.all(np.isfinite(self._lo)):
            r.extent_mm = {"min": self._lo.tolist(), "max": self._hi.tolist()}
        return r


def preflight(program: str | Path | BinaryIO, options: GcodeOptions, ranges: dict[str, CableRange], rate_hz: float,
              *, start: ResumePoint | None = None, tension: bool = True, fast: bool = True) -> Report:
    """Plan and check the whole program (a file's path, or a stream read from its start). A syntax error (with
    ``on_error = "stop"``) ends the reading there and is reported as a violation; everything up to it is still
    checked. ``fast`` reads plain moves a block at a time (``fastpath``); without it, line by line."""
    check = Preflight(options, ranges, rate_hz, tension)
    with open(program, "rb") if isinstance(program, str | Path) else contextlib.nullcontext(program) as stream:
        reader = ProgramReader(stream, options, start or start_point(options), fast=fast)
        lookahead = Lookahead(options.lookahead_segments)
        try:
            for segments, _marks in reader:
                for chunk in lookahead.push(segments):
                    check.chunk(*chunk)
        except GcodeError as exc:
            check.report.add("gcode", exc.line, f"column {exc.column}: {exc.message}: {exc.text}")
        for chunk in lookahead.finish():
            check.chunk(*chunk)
        check.report.lines = reader.interpreter.last_line
    return check.finish(reader)
