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
        # The ranges squared, with a nanometre's tolerance.
        self.low2 = np.where(self.low > 1e-9, (self.low - 1e-9) ** 2, -np.inf)
        self.high2 = (self.high + 1e-9) ** 2
        self._reach2 = np.einsum("ij,ij->i", self.geometry.reach, self.geometry.reach)[None, :]
        n = len(options.cables)
        # Squared: the square root, monotonic, is taken once at the end.
        self._min2 = np.full(n, np.inf)
        self._max2 = np.full(n, -np.inf)
        self._peak2 = np.zeros(n)
        self._lo = np.full(3, np.inf)
        self._hi = np.full(3, -np.inf)
        self._t = 0.0  # path time at the start of the next chunk
        self._next_sample = 0.0

    def chunk(self, seg: Segments, profile: Profile) -> None:
        self.report.segments += len(seg)
        ends = seg.start[:, :3] + seg.delta[:, :3]
        lines = seg.line.astype(int)
        inside = self._workspace(ends, lines)
        start2 = self._squared(seg.start[:, :3])  # the squared cable lengths at the starts, for both checks below
        self._cable_ranges(seg, lines, inside, start2)
        if self.tension is not None:
            # Points outside the build volume are refused already; the equilibrium is solved for the others.
            for i in inside[self.tension.infeasible(ends[inside])]:
                self.report.add("tension", int(lines[i]), f"the cables cannot hold the effector at {_xyz(ends[i])} mm "
                                f"with tensions within [{self.options.tension_min_n:g}, "
                                f"{self.options.tension_max_n:g}] N")
        self._sample(seg, profile, lines, start2)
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

    def _cable_ranges(self, seg: Segments, lines: FloatArray, inside: npt.NDArray[np.intp],
                      start2: FloatArray) -> None:
        """Exact per segment: the shortest length is at the segment's point nearest the anchor, the longest at
        an end. All in squared lengths, |r - s|² - 2 f (r - s)·d + f² |d|² for reach r, start s, direction d and
        the nearest fraction f (one matrix product per term, for all cables at once)."""
        start, delta = seg.start[:, :3], seg.delta[:, :3]
        reach = self.geometry.reach
        dd = np.einsum("ij,ij->i", delta, delta)
        toward = delta @ reach.T - np.einsum("ij,ij->i", start, delta)[:, None]  # (r - s)·d
        with np.errstate(invalid="ignore", divide="ignore"):
            f = np.clip(toward / dd[:, None], 0.0, 1.0)
        f = np.nan_to_num(f)
        shortest2 = np.maximum(start2 - 2.0 * f * toward + f * f * dd[:, None], 0.0)
        end2 = self._squared(start + delta)
        longest2 = np.maximum(start2, end2)
        self._min2 = np.minimum(self._min2, shortest2.min(axis=0, initial=np.inf))
        self._max2 = np.maximum(self._max2, longest2.max(axis=0, initial=-np.inf))
        bad = (shortest2 < self.low2) | (longest2 > self.high2)
        if not bad.any():
            return
        bad[np.setdiff1d(np.arange(len(bad)), inside)] = False  # a segment that leaves the volume is refused already
        for k, c in zip(*np.nonzero(bad), strict=True):
            name = self.options.cables[c]
            value = math.sqrt(shortest2[k, c] if shortest2[k, c] < self.low2[c] else longest2[k, c])
            self.report.add("cable_range", int(lines[k]), f"{name} would be {value:.6g} mm long, outside its range "
                            f"[{self.low[c]:g}, {self.high[c]:g}] mm")

    def _squared(self, points: FloatArray) -> FloatArray:
        """(k, n) squared cable lengths for (k, 3) effector positions: |p|² - 2 p·r + |r|²."""
        squared: FloatArray = (np.einsum("ij,ij->i", points, points)[:, None]
                               - 2.0 * (points @ self.geometry.reach.T) + self._reach2)
        return squared

    def _sample(self, seg: Segments, profile: Profile, lines: FloatArray, start2: FloatArray) -> None:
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
            reach = self.geometry.reach
            needed = np.flatnonzero(self._may_raise_peak(seg, profile, unit, start2))
            # Segment i holds the samples from t0[i] up to t0[i + 1] (the first and the last segment also those
            # before and after the chunk): where searchsorted puts a sample, found from the few needed segments.
            opens = profile.t0[needed]
            closes = np.where(needed + 1 < len(seg), profile.t0[np.minimum(needed + 1, len(seg) - 1)], np.inf)
            opens[needed == 0] = -np.inf
        # In blocks that fit the cache: the temporaries are (block, cables) arrays (small enough that BLAS
        # runs them on one thread). The samples lie on the
        # segments, whose exact shortest and longest lengths _cable_ranges has: here only the cable speeds,
        # (p - r)·v / L, kept squared (no square root per sample), and only on the segments where a sample may
        # be above a peak already found (the others cannot change the result).
        while self._next_sample < stop:
            here = int(np.clip(np.searchsorted(profile.t0, self._next_sample - self._t, side="right") - 1, 0,
                               len(seg) - 1))
            if seg.dwell_s[here] > 0.0:  # nothing moves in a dwell: on to the first sample after it
                after = self._t + float(profile.t0[here] + profile.duration[here])
                self._next_sample += max(math.ceil((after - self._next_sample) / self.dt), 1) * self.dt
                continue
            times = self._next_sample + self.dt * np.arange(SAMPLE_BLOCK)
            times = times[times < stop]
            self._next_sample = float(times[-1]) + self.dt
            local = times - self._t
            first = np.searchsorted(local, opens, side="left")
            counts = np.searchsorted(local, closes, side="left") - first
            total = int(counts.sum())
            if not total:
                continue
            index = np.repeat(needed, counts)
            local = local[np.arange(total) + np.repeat(first - (np.cumsum(counts) - counts), counts)]
            s, v, _ = distance_at(profile, index, local - profile.t0[index])
            direction = unit[index]
            points = seg.start[index, :3] + direction * s[:, None]
            # (p - r)·u v: the speed along the path times the direction's component along each cable.
            along = (np.einsum("ij,ij->i", points, direction)[:, None] - direction @ reach.T)
            along *= v[:, None]
            with np.errstate(invalid="ignore", divide="ignore"):
                self._peak2 = np.maximum(self._peak2, (along * along / self._squared(points)).max(axis=0))
        self._t = end

    def _may_raise_peak(self, seg: Segments, profile: Profile, unit: FloatArray,
                        start2: FloatArray) -> npt.NDArray[np.bool_]:
        """The segments on which some cable's speed may exceed the peak found so far. A cable's speed is the path
        speed times |cos| of the angle between path and cable; along a line, |cos| = |a + s| / √((a + s)² + b²)
        (a: the anchor's foot along the line, b its distance from it) grows with |a + s|, so it is largest at an
        end. Bounded by the segment's fastest speed times that, with a margin for rounding."""
        start = seg.start[:, :3]
        foot = np.einsum("ij,ij->i", start, unit)[:, None] - unit @ self.geometry.reach.T
        far = np.maximum(foot * foot, (foot + seg.length[:, None]) ** 2)
        side2 = np.maximum(start2 - foot * foot, 0.0)
        fastest = np.maximum(np.maximum(profile.v_entry, profile.v_exit), profile.v_peak)
        with np.errstate(invalid="ignore", divide="ignore"):
            bound2 = (fastest * fastest)[:, None] * far / (far + side2)
        below: npt.NDArray[np.bool_] = bound2 * (1.0 + 1e-6) <= self._peak2  # NaN (an anchor on the path): sampled
        needed: npt.NDArray[np.bool_] = ~np.all(below, axis=1)
        return needed

    def finish(self, reader: ProgramReader) -> Report:
        r = self.report
        stats = reader.stats
        r.moves, r.path_length_mm, r.extrude_length_mm = stats.moves, stats.path_length_mm, stats.extrude_length_mm
        r.duration_s = self._t
        r.unsupported = dict(stats.unsupported)
        r.notes = [{"line": line, "message": message} for line, message in stats.notes]
        for error in stats.errors:
            r.add("gcode", error.line, f"column {error.column}: {error.message}: {error.text}")
        if np.all(np.isfinite(self._min2)):  # nothing planned (an empty program): no statistics
            low, high, peak = (np.sqrt(np.maximum(v, 0.0)) for v in (self._min2, self._max2, self._peak2))
            r.cables = {name: {"min_mm": float(low[i]), "max_mm": float(high[i]), "peak_speed_mm_s": float(peak[i])}
                        for i, name in enumerate(self.options.cables)}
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
