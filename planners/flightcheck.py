"""Whether a flight stays inside its axes' ranges over its whole continuous path (not only at sampled instants),
and how long it takes: pure math, no I/O.

The check follows the flight piece by piece (planners/flight.py: between two events every quantity moves on known
constant-acceleration phases) and bounds each stretch of a piece:

- height and heading exactly: their extremes lie at the stretch's ends, at phase changes or where the rate is 0;
- x and y exactly while the heading is constant (a straight line, flown forward: they move one way); while the
  drone turns, from the stretch's two ends and the range its velocity components can take (the speed range times
  the cosine and sine of the heading range), a bound that tightens as the stretch shortens.

A stretch whose bound crosses a range while its ends lie inside is halved until the bound fits or an end lies
outside; below SHORTEST_S its bound decides (conservatively).

Holds (pause, stop, reverse) brake where the drone is: speed at ``accel_mm_s2``, climb at ``climb_accel_mm_s2``,
turn rate at ``yaw_accel_rad_s2``. On a straight line a hold stops on the line short of where the flight stops
(nothing in a flight brakes harder than a hold, and its heading never changes again once it is constant), and a
climb or descent stops short of its goal, so those holds stay inside when the path does. While the drone turns, a
hold goes straight on instead of following the curve: the check bounds those holds too, a braking distance
v²/(2a) along any heading between the present one and the one where the turn rate comes to zero.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Generator
from dataclasses import dataclass, replace

from tether.planners.flight import (
    FlightParams,
    FlightState,
    Piece,
    Stage,
    advance,
    cross,
    forward_xy,
    next_piece,
    state_in,
)
from tether.planners.ramp import Phases, state_at

TAU = 2.0 * math.pi
#: Beyond a range by less than this share of its bound (of 1 mm or rad at least) is float rounding, not a path.
ROUNDING = 1e-9
#: The shortest stretch the check halves to (s).
SHORTEST_S = 1e-4
#: A flight has a handful of pieces (about two per stage); far more would be a bug, not a flight.
MAX_PIECES = 1000

Span = tuple[float, float]
Box = tuple[Span, Span, Span, Span]  # x, y, z (mm) and yaw (rad)


@dataclass(frozen=True)
class Bounds:
    """The ranges of x, y, z (mm) and yaw (rad), in that order; ±inf where an axis has none."""

    low: tuple[float, float, float, float]
    high: tuple[float, float, float, float]

    def passed(self, axis: int, span: Span) -> tuple[float, float] | None:
        """(the furthest value, the bound) when ``span`` passes a bound of ``axis`` by more than rounding."""
        lo, hi = span
        for value, bound, beyond in ((hi, self.high[axis], hi - self.high[axis]),
                                     (lo, self.low[axis], self.low[axis] - lo)):
            if beyond > ROUNDING * max(1.0, abs(bound)):
                return value, bound
        return None

    def holds(self, box: Box) -> bool:
        return all(self.passed(axis, span) is None for axis, span in enumerate(box))


@dataclass(frozen=True)
class Excursion:
    """Where a flight leaves a range: the stage it first does in, the axis (0-3: x, y, z, yaw), the furthest value
    it reaches and the bound it passes, and whether only a hold could (the path itself stays inside)."""

    stage: Stage
    axis: int
    value: float
    bound: float
    by_hold: bool

    @property
    def beyond(self) -> float:
        return abs(self.value - self.bound)


@dataclass(frozen=True)
class PathCheck:
    end: FlightState  # where the flight ends
    duration_s: float
    excursion: Excursion | None  # None: the whole path (and every hold from it) stays inside


def check(s: FlightState, p: FlightParams, bounds: Bounds) -> PathCheck:
    """The rest of the flight from ``s``, checked against ``bounds``, all at once."""
    steps = walk(s, p, bounds)
    while True:
        try:
            next(steps)
        except StopIteration as done:
            result: PathCheck = done.value
            return result


def walk(s: FlightState, p: FlightParams, bounds: Bounds) -> Generator[None, None, PathCheck]:
    """The check, a stretch at a time: it yields after each stretch it bounds, so that a caller can spread it over
    the slack of several ticks, and returns the PathCheck."""
    findings = _Findings(bounds)
    start = s
    findings.note(s.stage, _point(s), by_hold=False)
    for _ in range(MAX_PIECES):
        if s.finished:
            return PathCheck(s, s.t_s - start.t_s, findings.excursion)
        piece = next_piece(s, p, True)
        end = advance(s, piece, piece.until_s)
        yield from _bound(s, piece, p, (0.0, piece.until_s), (s, end), findings)
        s = cross(end, p, piece)
    raise RuntimeError(f"the flight did not end within {MAX_PIECES} pieces")


class _Findings:
    """The first excursion of the path and of a hold, each with the furthest value found on its axis."""

    def __init__(self, bounds: Bounds) -> None:
        self.bounds = bounds
        self.path: Excursion | None = None
        self.hold: Excursion | None = None

    @property
    def excursion(self) -> Excursion | None:
        return self.path or self.hold

    def note(self, stage: Stage, box: Box, *, by_hold: bool) -> bool:
        """Record where ``box`` passes a bound; whether it does."""
        found = False
        for axis, span in enumerate(box):
            passed = self.bounds.passed(axis, span)
            if passed is None:
                continue
            found = True
            value, bound = passed
            first = self.hold if by_hold else self.path
            if first is None:
                first = Excursion(stage, axis, value, bound, by_hold)
            elif first.axis == axis and first.bound == bound and abs(value - bound) > first.beyond:
                first = replace(first, value=value)
            if by_hold:
                self.hold = first
            else:
                self.path = first
        return found


def _bound(s0: FlightState, piece: Piece, p: FlightParams, times: Span, ends: tuple[FlightState, FlightState],
           findings: _Findings) -> Generator[None, None, None]:
    """Bound the stretch ``times`` of ``piece`` (which starts at ``s0``) whose ends are ``ends``."""
    yield
    a, b = times
    sa, sb = ends
    path, reach = _stretch(s0, piece, p, times, ends)
    if findings.bounds.holds(reach):
        return
    turning = path[3][0] != path[3][1]
    point = _point(sb)
    if findings.note(sb.stage, point, by_hold=False) or (
            turning and findings.note(sb.stage, _held(sb, p), by_hold=True)):
        return  # the stretch's end is outside: no need to look closer
    if b - a <= SHORTEST_S:
        if not findings.note(sb.stage, path, by_hold=False):
            findings.note(sb.stage, reach, by_hold=True)
        return
    m = 0.5 * (a + b)
    dx, dy = forward_xy(s0, piece, a, m)
    sm = state_in(s0, piece, m, sa.x + dx, sa.y + dy)
    yield from _bound(s0, piece, p, (a, m), (sa, sm), findings)
    yield from _bound(s0, piece, p, (m, b), (sm, sb), findings)


def _stretch(s0: FlightState, piece: Piece, p: FlightParams, times: Span,
             ends: tuple[FlightState, FlightState]) -> tuple[Box, Box]:
    """Bounds of the path over the stretch, and of the path together with every hold from it."""
    a, b = times
    sa, sb = ends
    z = _extent(s0.z, s0.vz, piece.z, a, b)
    heading = _extent(s0.yaw, s0.wz, piece.yaw, a, b)
    if heading[0] == heading[1]:  # a straight line, flown forward (speed is never negative)
        path = (_ends(sa.x, sb.x), _ends(sa.y, sb.y), z, heading)
        return path, path
    speed = _rates(s0.speed, piece.speed, a, b)
    x = _between(sa.x, sb.x, b - a, _product(speed, _cos_span(*heading)))
    y = _between(sa.y, sb.y, b - a, _product(speed, _cos_span(heading[0] - math.pi / 2, heading[1] - math.pi / 2)))
    hold_x, hold_y = _hold_reach(x, y, heading, _rates(s0.wz, piece.yaw, a, b), speed[1], p)
    return (x, y, z, heading), (hold_x, hold_y, z, heading)


def _point(s: FlightState) -> Box:
    return (s.x, s.x), (s.y, s.y), (s.z, s.z), (s.yaw, s.yaw)


def _held(s: FlightState, p: FlightParams) -> Box:
    """Where a hold from ``s``, while it turns, can take the drone."""
    x, y = _hold_reach((s.x, s.x), (s.y, s.y), (s.yaw, s.yaw), (s.wz, s.wz), s.speed, p)
    return x, y, (s.z, s.z), (s.yaw, s.yaw)


def _hold_reach(x: Span, y: Span, heading: Span, turn_rate: Span, speed: float, p: FlightParams) -> tuple[Span, Span]:
    """Where holds from anywhere in (x, y) can take the drone: braking from at most ``speed`` covers v²/(2a)
    along headings from the present one to where the turn rate, braking too, comes to zero."""
    reach = speed * speed / (2.0 * p.accel_mm_s2)

    def turned(rate: float) -> float:
        return rate * abs(rate) / (2.0 * p.yaw_accel_rad_s2)

    lo, hi = heading[0] + min(0.0, turned(turn_rate[0])), heading[1] + max(0.0, turned(turn_rate[1]))
    cos, sin = _cos_span(lo, hi), _cos_span(lo - math.pi / 2, hi - math.pi / 2)
    return ((x[0] + reach * min(0.0, cos[0]), x[1] + reach * max(0.0, cos[1])),
            (y[0] + reach * min(0.0, sin[0]), y[1] + reach * max(0.0, sin[1])))


def _extent(p: float, v: float, phases: Phases, a: float, b: float) -> Span:
    """The lowest and highest position over [a, b] seconds into ``phases`` from (p, v): each lies at an end, a
    phase change or where the velocity passes zero."""
    times, start, rate = [a, b], 0.0, v
    for d, accel in phases:
        if accel != 0.0 and 0.0 < -rate / accel < d:
            times.append(start - rate / accel)
        start += d
        rate += accel * d
        times.append(start)
    values = [state_at(p, v, phases, t)[0] for t in times if a <= t <= b]
    return min(values), max(values)


def _rates(v: float, phases: Phases, a: float, b: float) -> Span:
    """The lowest and highest velocity over [a, b] seconds into ``phases`` (piecewise linear: at an end or a phase
    change)."""
    times = [a, b, *itertools.accumulate(d for d, _ in phases)]
    values = [state_at(0.0, v, phases, t)[1] for t in times if a <= t <= b]
    return min(values), max(values)


def _cos_span(lo: float, hi: float) -> Span:
    """The range of cos over [lo, hi]."""
    ends = (math.cos(lo), math.cos(hi))
    top = 1.0 if math.floor(hi / TAU) * TAU >= lo else max(ends)
    bottom = -1.0 if math.floor((hi - math.pi) / TAU) * TAU + math.pi >= lo else min(ends)
    return bottom, top


def _product(a: Span, b: Span) -> Span:
    corners = (a[0] * b[0], a[0] * b[1], a[1] * b[0], a[1] * b[1])
    return min(corners), max(corners)


def _ends(a: float, b: float) -> Span:
    return min(a, b), max(a, b)


def _between(pa: float, pb: float, h: float, velocity: Span) -> Span:
    """The lowest and highest position over a stretch of ``h`` seconds from ``pa`` to ``pb`` at a velocity within
    ``velocity``: the position lies below both pa + vmax t and pb - vmin (h - t), and above both pa + vmin t and
    pb - vmax (h - t); the extremes are where those lines cross, or at an end."""
    vmin, vmax = velocity
    if vmax <= vmin:
        return _ends(pa, pb)
    t = min(max((pb - pa - vmin * h) / (vmax - vmin), 0.0), h)
    hi = max(pa, pb, min(pa + vmax * t, pb - vmin * (h - t)))
    t = min(max((vmax * h - (pb - pa)) / (vmax - vmin), 0.0), h)
    lo = min(pa, pb, max(pa + vmin * t, pb - vmax * (h - t)))
    return lo, hi
