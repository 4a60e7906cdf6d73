"""The G-code interpreter: modal state, and commands into straight segments in the machine frame.

It turns lines (from the lexer) into ``Batch``es of segments, each batch ending in at most one event (a dwell, a
wait for the moves to finish, an e-stop, a progress mark). Every segment carries the number of the modal state it
was made under (the state changes often: slicers set M204 every few moves), so the modal state before any line is
known: that is what the journal records to resume from.

Units are converted here, at the edge: inches (G20) and mm/min feeds become mm and mm/s. M808 repeat blocks are
run here too: the body is read again from its byte offset (``reread``), so a loop costs no memory.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np

from tether.planners.base import FloatArray
from tether.planners.gcode.arcs import ArcError, arc_center, arc_length, arc_points, arc_sweep
from tether.planners.gcode.lexer import BARE, Command, GcodeError, Params, parse_line

log = logging.getLogger(__name__)

MM_PER_INCH = 25.4
#: Segments a batch holds at most: large for throughput offline; the daemon reads in small batches so that
#: reading ahead between ticks never holds the event loop for long.
BATCH_SEGMENTS = 4096

ErrorPolicy = Literal["stop", "skip"]
UnsupportedPolicy = Literal["warn", "ignore", "error"]
EventKind = Literal["dwell", "sync", "estop", "progress"]

_MOVE_WORDS = frozenset({b"X", b"Y", b"Z", b"E", b"F"})
_ARC_WORDS = _MOVE_WORDS | {b"I", b"J", b"R"}
_AXES = b"XYZE"
#: The largest coordinate, arc offset or radius (mm) a program may name: far beyond any machine, and small enough
#: that everything computed from it (squares, times) stays a finite float.
MAX_MM = 1e9
#: The slowest feed a program may ask for: anything slower is a typo, and would plan a move of years.
MIN_FEED_MM_S = 0.01
#: Nested M808 loops, as Marlin allows.
MAX_LOOP_NESTING = 10
#: The most times an M808 loop may run its body (Marlin counts in 16 bits).
MAX_LOOP_COUNT = 65535

#: Modal states after an M201/M203/M204 kept, at most.
LIMIT_STATES = 64
#: The commands ``_execute`` runs; any other is unsupported.
HANDLED = frozenset({b"G0", b"G1", b"G2", b"G3", b"G4", b"G20", b"G21", b"G28", b"G90", b"G91", b"G92", b"M73",
                     b"M82", b"M83", b"M112", b"M201", b"M203", b"M204", b"M220", b"M221", b"M400", b"M808"})
#: Reads the program again from a line's byte offset and number (the start of a loop's body).
Reread = Callable[[int, int], Iterable[tuple[int, int, bytes]]]


#: What the hot path reads of a modal state: unit scale, absolute, E relative, flow, machine position of logical
#: zero (x, y, z, e), feed factor.
Frame = tuple[float, bool, bool, float, list[float], float]
#: Segments as arrays: end (n, 4), feed, line, offset, command, modal number.
Piece = tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]


@dataclass(frozen=True)
class Limits:
    """Per-axis speed and acceleration maxima (X, Y, Z, E) and the M204 accelerations, all within the machine's
    configured maxima."""

    max_speed_mm_s: tuple[float, float, float, float]
    max_accel_mm_s2: tuple[float, float, float, float]
    print_accel_mm_s2: float
    travel_accel_mm_s2: float
    retract_accel_mm_s2: float


@dataclass(frozen=True)
class Loop:
    """An M808 loop being run: where its body starts (byte offset, line number) and how many more times it runs."""

    offset: int
    line: int
    remaining: int


@dataclass(frozen=True)
class Modal:
    """Everything a G-code program can set that later lines depend on (the position aside)."""

    absolute: bool = True  # G90 / G91
    e_relative: bool = False  # M83 / M82
    inches: bool = False  # G20 / G21
    # G92: physical = logical + offset; for E, physical = flow * logical + offset, so that M221 scales E's steps
    offset: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    feed_percent: float = 100.0  # M220
    flow_percent: float = 100.0  # M221
    limits: Limits | None = None
    loops: tuple[Loop, ...] = ()  # M808, innermost last


@dataclass(frozen=True)
class Event:
    kind: EventKind
    line: int
    offset: int
    value: float = 0.0  # dwell seconds, or M73 percent


@dataclass
class Batch:
    """Segments from ``start`` through each row of ``end`` (x, y, z, e in mm, machine frame) at ``feed_mm_s``
    (already scaled by M220), from the G-code ``line`` at byte ``offset``; ``command`` numbers the motion
    commands so that an arc's chords share one number."""

    modals: dict[int, Modal]  # modal number -> state, for the numbers this batch uses
    modal_id: FloatArray  # per segment
    start: FloatArray
    end: FloatArray
    feed_mm_s: FloatArray
    line: FloatArray
    offset: FloatArray
    command: FloatArray
    event: Event | None = None

    def __len__(self) -> int:
        return len(self.end)


@dataclass
class ProgramStats:
    """What a program did, counted as it runs (the preflight report)."""

    moves: int = 0
    path_length_mm: float = 0.0
    extrude_length_mm: float = 0.0
    unsupported: Counter[str] = field(default_factory=Counter)
    errors: list[GcodeError] = field(default_factory=list)
    notes: list[tuple[int, str]] = field(default_factory=list)  # (line, message): clamped limits and the like


@dataclass(frozen=True)
class InterpreterOptions:
    origin_mm: tuple[float, float, float]  # machine position of G-code (0, 0, 0)
    home_mm: tuple[float, float, float]  # machine position G28 goes to
    limits: Limits  # the machine's maxima; M201/M203/M204 may only lower them
    default_feed_mm_s: float
    home_feed_mm_s: float
    arc_tolerance_mm: float
    on_error: ErrorPolicy = "stop"
    unsupported: UnsupportedPolicy = "warn"


class Interpreter:
    """Runs lines through the modal state. ``position`` is physical x, y, z, e (mm, machine frame); ``feed_mm_s``
    is the last F (it changes too often to be part of the batch's modal state)."""

    def __init__(self, options: InterpreterOptions, position: FloatArray, modal: Modal | None = None,
                 feed_mm_s: float | None = None, stats: ProgramStats | None = None,
                 batch_segments: int = BATCH_SEGMENTS) -> None:
        self.options = options
        self.batch_segments = batch_segments
        self.modal = Modal(limits=options.limits)
        self.modal_id = 0
        self._frames: dict[int, tuple[Modal, Frame]] = {}
        self._set_frame(modal or self.modal)
        self.feed_mm_s = options.default_feed_mm_s if feed_mm_s is None else feed_mm_s
        self.position: list[float] = [float(v) for v in position]
        self.stats = stats or ProgramStats()
        self.command_count = 0
        self.last_line = 0
        self._warned: set[str] = set()
        self._limit_states: dict[tuple[Modal, bytes, tuple[tuple[bytes, float], ...]], Modal] = {}
        # The same, by the identity of the state (kept beside it): hashing a Modal costs more than the rest of
        # an M204 that a slicer alternates with another.
        self._recent_limits: dict[tuple[int, bytes, tuple[tuple[bytes, float], ...]], tuple[Modal, Modal]] = {}
        self._reread: Reread | None = None
        self._jump: tuple[int, int] | None = None  # where an M808 sends the reading next
        self._reset()

    # ----- batches ---------------------------------------------------------------------------------------------

    def _set_frame(self, modal: Modal) -> None:
        if modal.limits is None:
            modal = replace(modal, limits=self.options.limits)
        self.modal = modal
        known = self._frames.get(id(modal))
        if known is not None and known[0] is modal:  # a state seen before (slicers alternate a few)
            self._frame = known[1]
            return
        # The hot path reads these: unit scale, modes, flow, and the machine position of logical zero per axis.
        origin = (*self.options.origin_mm, 0.0)
        self._frame = (MM_PER_INCH if modal.inches else 1.0, modal.absolute, modal.e_relative,
                       modal.flow_percent / 100.0, [o + g for o, g in zip(modal.offset, origin, strict=True)],
                       modal.feed_percent / 100.0)
        if len(self._frames) >= LIMIT_STATES:
            self._frames.clear()
        self._frames[id(modal)] = (modal, self._frame)

    def _reset(self) -> None:
        self._start = np.array(self.position)
        self._modals = {self.modal_id: self.modal}
        self._modal_ids: list[int] = []
        self._end: list[list[float]] = []
        self._feed: list[float] = []
        self._line: list[int] = []
        self._offset: list[int] = []
        self._command: list[int] = []
        self._pieces: list[Piece] = []  # runs of segments added as arrays (the fast path), before the lists
        self._count = 0  # segments in the batch, lists and pieces

    def _flush(self, event: Event | None = None) -> Batch | None:
        if not self._count and event is None:
            return None
        if self._pieces:
            self._lists_to_piece()
            end, feed, line, offset, command, modal_id = (np.concatenate(c) for c in zip(*self._pieces, strict=True))
            batch = Batch(self._modals, modal_id, self._start, end, feed, line, offset, command, event)
        else:
            batch = Batch(self._modals, np.array(self._modal_ids, dtype=float), self._start,
                          np.array(self._end, dtype=float).reshape(-1, 4),
                          np.array(self._feed, dtype=float), np.array(self._line, dtype=float),
                          np.array(self._offset, dtype=float), np.array(self._command, dtype=float), event)
        self._reset()
        return batch

    def _lists_to_piece(self) -> None:
        if self._end:
            self._pieces.append((np.array(self._end, dtype=float), np.array(self._feed, dtype=float),
                                 np.array(self._line, dtype=float), np.array(self._offset, dtype=float),
                                 np.array(self._command, dtype=float), np.array(self._modal_ids, dtype=float)))
            self._end, self._feed, self._line, self._offset, self._command, self._modal_ids = [], [], [], [], [], []

    def _segment(self, end: list[float], feed: float, number: int, offset: int) -> None:
        self._end.append(end)
        self._feed.append(feed)
        self._line.append(number)
        self._offset.append(offset)
        self._command.append(self.command_count)
        self._modal_ids.append(self.modal_id)
        self.position = end
        self._count += 1
        if self._count >= self.batch_segments:
            self._pending.append(self._flush())

    def _extend(self, end: FloatArray, feed: FloatArray, line: FloatArray, offset: FloatArray,
                command: FloatArray, modal_id: FloatArray | None = None) -> None:
        """Segments as arrays, under the modal state in force (or the given ``modal_id`` column), split into
        batches as ``_segment`` would."""
        self._lists_to_piece()
        done, total = 0, len(end)
        while done < total:
            take = min(self.batch_segments - self._count, total - done)
            part = slice(done, done + take)
            self._pieces.append((end[part], feed[part], line[part], offset[part], command[part],
                                 np.full(take, float(self.modal_id)) if modal_id is None else modal_id[part]))
            self._count += take
            done += take
            if self._count >= self.batch_segments:
                self.position = end[done - 1].tolist()
                self._pending.append(self._flush())
        if total:
            self.position = end[-1].tolist()

    def _set_modal(self, modal: Modal) -> None:
        """A modal change (other than the feed, carried per segment) gets the next modal number."""
        if modal is not self.modal and modal != self.modal:
            self._set_frame(modal)
            self.modal_id += 1
            self._modals[self.modal_id] = self.modal

    # ----- the loop --------------------------------------------------------------------------------------------

    def run(self, lines: Iterable[tuple[int, int, bytes]], reread: Reread | None = None) -> Iterator[Batch]:
        """Batches as the lines are read. Raises GcodeError at the first bad line when ``on_error`` is stop.
        ``reread`` reads the program again from a line (M808 loops need it)."""
        return self._run(lines, reread, self._read_line)

    def _run(self, source: Iterable[tuple[int, int, bytes]] | None, reread: Reread | None,
             step: Callable[[int, int, bytes], None]) -> Iterator[Batch]:
        """Batches from ``source``, read one unit (a line, or a block of lines) at a time by ``step``."""
        self._pending: list[Batch | None] = []
        self._reread = reread
        while source is not None:
            self._jump = None
            for number, offset, text in source:
                try:
                    step(number, offset, text)
                except GcodeError:
                    yield from self._drain()
                    raise
                if self._pending:
                    yield from self._drain()
                if self._jump is not None:
                    break
            source = None if self._jump is None or reread is None else reread(*self._jump)
        self._pending.append(self._flush())
        yield from self._drain()

    def _read_line(self, number: int, offset: int, text: bytes, command: Command = None) -> None:
        """One line (``command``, when already parsed). A GcodeError, with ``on_error`` stop, is raised once
        everything before the line is flushed: nothing after it runs."""
        self.last_line = number
        try:
            command = command or parse_line(text, number)
            if command is not None:
                self._execute(command[0], command[1], number, offset, text)
        except GcodeError as exc:
            self._failed(exc)

    def _failed(self, exc: GcodeError) -> None:
        """A line's error: with ``on_error`` stop, raised once everything before it is flushed; else counted."""
        if self.options.on_error == "stop":
            self._pending.append(self._flush())
            raise exc
        self.stats.errors.append(exc)

    def _drain(self) -> Iterator[Batch]:
        pending, self._pending = self._pending, []
        for batch in pending:
            if batch is not None:
                yield batch

    def _execute(self, code: bytes, params: Params, number: int, offset: int, text: bytes) -> None:
        if code in (b"G1", b"G0"):
            self._move(params, number, offset, text)
        elif code in (b"G2", b"G3"):
            self._arc(params, number, offset, text, clockwise=code == b"G2")
        elif code == b"G92":
            self._set_position(params, number, text)
        elif code in _SIMPLE_MODES:
            self._set_modal(_SIMPLE_MODES[code](self.modal))
        elif code == b"G4":
            seconds = params.get(b"S", 0.0) + params.get(b"P", 0.0) / 1000.0
            if not math.isfinite(seconds) or seconds < 0:
                raise GcodeError("G4 needs P (ms) or S (s) as a non-negative number", number, 1, text)
            self._event("dwell", number, offset, seconds)
        elif code == b"G28":
            self._home(params, number, offset, text)
        elif code == b"M400":
            self._event("sync", number, offset)
        elif code == b"M112":
            self._event("estop", number, offset)
        elif code == b"M73":
            if b"P" in params:
                self._event("progress", number, offset, self._number(params, b"P", number, text))
        elif code in (b"M220", b"M221"):
            self._percent(code, params, number, text)
        elif code in (b"M201", b"M203", b"M204"):
            self._limits(code, params, number, text)
        elif code == b"M808":
            self._loop(params, number, offset, text)
        else:
            self._unsupported(code.decode(), number, text)

    # ----- commands --------------------------------------------------------------------------------------------

    def _number(self, params: Params, letter: bytes, number: int, text: bytes) -> float:
        value = params[letter]
        if value is BARE or math.isnan(value):
            raise GcodeError(f"{letter.decode()} needs a number", number, _column(text, letter), text)
        return value

    def _bad_words(self, params: Params, allowed: frozenset[bytes], number: int, text: bytes) -> GcodeError:
        letter = next(letter for letter in params if letter not in allowed)
        return GcodeError(f"unknown axis word {letter.decode()!r} for this command", number, _column(text, letter),
                          text)

    def _targets(self, params: Params, allowed: frozenset[bytes], number: int, text: bytes) -> list[float]:
        """The end point (physical x, y, z, e, machine frame) of a motion command; sets the feed from F."""
        if not params.keys() <= allowed:
            raise self._bad_words(params, allowed, number, text)
        scale, absolute, e_relative, flow, base, _ = self._frame
        end = self.position.copy()
        value = params.get(b"X")
        if value is not None:
            end[0] = value * scale + base[0] if absolute else end[0] + value * scale
        value = params.get(b"Y")
        if value is not None:
            end[1] = value * scale + base[1] if absolute else end[1] + value * scale
        value = params.get(b"Z")
        if value is not None:
            end[2] = value * scale + base[2] if absolute else end[2] + value * scale
        value = params.get(b"E")
        if value is not None:
            value *= scale * flow
            end[3] = end[3] + value if e_relative or not absolute else value + base[3]
        feed = params.get(b"F")
        if feed is not None:
            feed = feed * scale / 60.0
            if not feed > 0.0:  # also catches a bare F (NaN)
                raise GcodeError("F must be a positive number", number, _column(text, b"F"), text)
            if feed < MIN_FEED_MM_S:
                raise GcodeError(f"F{params[b'F']:g} is too slow (at least {MIN_FEED_MM_S * 60 / scale:g} a minute)",
                                 number, _column(text, b"F"), text)
            self.feed_mm_s = feed
        if not abs(end[0]) + abs(end[1]) + abs(end[2]) + abs(end[3]) <= MAX_MM:  # cheap: each is within
            self._check_range(end, params, number, text)
        return end

    def _check_range(self, end: list[float], params: Params, number: int, text: bytes) -> None:
        """A letter without a number (NaN), or an axis beyond ``MAX_MM``, is an error naming the letter."""
        if math.isnan(end[0] + end[1] + end[2] + end[3]):
            letter = next(k for k, v in params.items() if math.isnan(v))
            raise GcodeError(f"{letter.decode()} needs a number", number, _column(text, letter), text)
        for axis in range(4):
            if abs(end[axis]) > MAX_MM:
                letter = _AXES[axis:axis + 1]
                raise GcodeError(f"{letter.decode()} would put the {'extruder' if axis == 3 else 'nozzle'} at "
                                 f"{end[axis]:g} mm, beyond the ±{MAX_MM:g} mm any machine can reach", number,
                                 _column(text, letter), text)

    def _move(self, params: Params, number: int, offset: int, text: bytes) -> None:
        end = self._targets(params, _MOVE_WORDS, number, text)
        start = self.position
        dx, dy, dz, de = end[0] - start[0], end[1] - start[1], end[2] - start[2], end[3] - start[3]
        if dx == 0.0 and dy == 0.0 and dz == 0.0 and de == 0.0:
            return
        self.command_count += 1
        self._count_move(math.sqrt(dx * dx + dy * dy + dz * dz), de)
        self._segment(end, self.feed_mm_s * self._frame[5], number, offset)

    def _count_move(self, length: float, de: float) -> None:
        stats = self.stats
        stats.moves += 1
        stats.path_length_mm += length
        if de > 0.0 and length > 0.0:
            stats.extrude_length_mm += length

    def _arc(self, params: Params, number: int, offset: int, text: bytes, *, clockwise: bool) -> None:
        has_ij = b"I" in params or b"J" in params
        if has_ij == (b"R" in params):
            raise GcodeError("an arc needs either I/J or R", number, 1, text)
        start = np.array(self.position)
        end = np.array(self._targets(params, _ARC_WORDS, number, text))
        try:
            if has_ij:
                ij = (self._length(params, b"I", number, text) if b"I" in params else 0.0,
                      self._length(params, b"J", number, text) if b"J" in params else 0.0)
                center = arc_center((start[0], start[1]), (end[0], end[1]), clockwise, offset=ij)
            else:
                radius = self._length(params, b"R", number, text)
                center = arc_center((start[0], start[1]), (end[0], end[1]), clockwise, radius=radius)
            sweep = arc_sweep((start[0], start[1]), (end[0], end[1]), center, clockwise)
            points = arc_points(start, end, center, sweep, self.options.arc_tolerance_mm)
        except ArcError as exc:
            raise GcodeError(str(exc), number, 1, text) from None
        radius = math.hypot(start[0] - center[0], start[1] - center[1])
        self.command_count += 1
        self._count_move(arc_length(radius, sweep, end[2] - start[2]), end[3] - start[3])
        feed = self.feed_mm_s * self._frame[5]
        for point in points.tolist():
            self._segment(point, feed, number, offset)

    def _length(self, params: Params, letter: bytes, number: int, text: bytes) -> float:
        """A length word (an arc's I, J, R; a G92 value) in mm: a number within ``MAX_MM``."""
        value = self._number(params, letter, number, text) * (MM_PER_INCH if self.modal.inches else 1.0)
        if abs(value) > MAX_MM:
            raise GcodeError(f"{letter.decode()} {value:g} mm is beyond the ±{MAX_MM:g} mm any machine can reach",
                             number, _column(text, letter), text)
        return value

    def _set_position(self, params: Params, number: int, text: bytes) -> None:
        """G92: the current physical position now reads as the given logical values (E's through the flow)."""
        origin = (*self.options.origin_mm, 0.0)
        scale = (1.0, 1.0, 1.0, self.modal.flow_percent / 100.0)
        shift = list(self.modal.offset)
        given = [i for i in range(4) if _AXES[i:i + 1] in params] or list(range(4))
        for i in given:
            letter = _AXES[i:i + 1]
            logical = self._length(params, letter, number, text) if letter in params else 0.0
            shift[i] = self.position[i] - origin[i] - logical * scale[i]
        self._set_modal(replace(self.modal, offset=(shift[0], shift[1], shift[2], shift[3])))

    def _home(self, params: Params, number: int, offset: int, text: bytes) -> None:
        """G28: move to the configured home (only the named axes, when some are named) and clear their G92
        offsets."""
        for letter in params:
            if letter not in (b"X", b"Y", b"Z"):
                raise GcodeError(f"G28 takes X, Y and Z, not {letter.decode()!r}", number, _column(text, letter), text)
        named = [i for i in range(3) if _AXES[i:i + 1] in params] or [0, 1, 2]
        end = self.position.copy()
        shift = list(self.modal.offset)
        for i in named:
            end[i] = self.options.home_mm[i]
            shift[i] = 0.0
        if end != self.position:
            self.command_count += 1
            self._count_move(math.dist(end[:3], self.position[:3]), 0.0)
            self._segment(end, self.options.home_feed_mm_s, number, offset)
        self._set_modal(replace(self.modal, offset=(shift[0], shift[1], shift[2], shift[3])))

    def _event(self, kind: EventKind, number: int, offset: int, value: float = 0.0) -> None:
        self._pending.append(self._flush(Event(kind, number, offset, value)))

    def _percent(self, code: bytes, params: Params, number: int, text: bytes) -> None:
        if b"S" not in params:
            return  # M220/M221 without S reports the value on a printer; nothing to do here
        percent = self._number(params, b"S", number, text)
        if not 1.0 <= percent <= 1000.0:
            raise GcodeError(f"{code.decode()} S must be within 1 to 1000 percent", number, _column(text, b"S"), text)
        if code == b"M220":
            self._set_modal(replace(self.modal, feed_percent=percent))
        else:
            # E's offset moves with the flow so that the logical E in force now stays where it is: flow scales the
            # steps from here on (as a firmware's M221 does), never the absolute coordinate of M82.
            x, y, z, e_offset = self.modal.offset
            logical = (self.position[3] - e_offset) / (self.modal.flow_percent / 100.0)
            e_offset = self.position[3] - logical * percent / 100.0
            self._set_modal(replace(self.modal, flow_percent=percent, offset=(x, y, z, e_offset)))

    def _limits(self, code: bytes, params: Params, number: int, text: bytes) -> None:
        """M201 (axis accelerations), M203 (axis speeds, mm/s), M204 (P print, R retract, T travel, S = P and T):
        values above the machine's configured maxima are clamped, with a note. Slicers alternate a few of these
        thousands of times (M204 P800, M204 P1000): each new state from a given one is kept, once it needed no
        note."""
        words = tuple(params.items())
        source = self.modal
        recent = self._recent_limits.get((id(source), code, words))
        if recent is not None and recent[0] is source:
            self._set_modal(recent[1])
            return
        key = (source, code, words)
        known = self._limit_states.get(key)
        if known is None:
            notes = len(self.stats.notes)
            self._set_limits(code, params, number, text)
            if len(self.stats.notes) != notes:
                return
            known = self.modal
            if len(self._limit_states) >= LIMIT_STATES:
                self._limit_states.clear()
            self._limit_states[key] = known
        else:
            self._set_modal(known)
        if len(self._recent_limits) >= LIMIT_STATES:
            self._recent_limits.clear()
        self._recent_limits[(id(source), code, words)] = (source, known)

    def _set_limits(self, code: bytes, params: Params, number: int, text: bytes) -> None:
        current = self.modal.limits
        maxima = self.options.limits
        assert current is not None
        scale = MM_PER_INCH if self.modal.inches else 1.0

        def clamp(letter: bytes, value: float, ceiling: float) -> float:
            if value <= 0:
                raise GcodeError(f"{code.decode()} {letter.decode()} must be positive", number,
                                 _column(text, letter), text)
            if value > ceiling:
                self.stats.notes.append((number, f"{code.decode()} {letter.decode()}{value:g} is above the machine's "
                                                 f"maximum {ceiling:g}; using {ceiling:g}"))
            return min(value, ceiling)

        def word(letter: bytes, value: float, ceiling: float) -> float:
            return clamp(letter, self._number(params, letter, number, text) * scale, ceiling) \
                if letter in params else value

        if code in (b"M201", b"M203"):
            accel = code == b"M201"
            now = current.max_accel_mm_s2 if accel else current.max_speed_mm_s
            top = maxima.max_accel_mm_s2 if accel else maxima.max_speed_mm_s
            x, y, z, e = (word(_AXES[i:i + 1], now[i], top[i]) for i in range(4))
            new = (replace(current, max_accel_mm_s2=(x, y, z, e)) if accel
                   else replace(current, max_speed_mm_s=(x, y, z, e)))
        else:
            both = word(b"S", current.print_accel_mm_s2, maxima.print_accel_mm_s2) if b"S" in params else None
            print_accel = word(b"P", both or current.print_accel_mm_s2, maxima.print_accel_mm_s2)
            travel = word(b"T", both or current.travel_accel_mm_s2, maxima.travel_accel_mm_s2)
            retract = word(b"R", current.retract_accel_mm_s2, maxima.retract_accel_mm_s2)
            new = replace(current, print_accel_mm_s2=print_accel, travel_accel_mm_s2=travel,
                          retract_accel_mm_s2=retract)
        self._set_modal(replace(self.modal, limits=new))

    def _loop(self, params: Params, number: int, offset: int, text: bytes) -> None:
        """M808 L<count> starts a block that runs ``count`` times in all; M808 alone ends it (Marlin's repeat
        markers). The loops in progress are modal state, so the journal resumes inside one."""
        loops = self.modal.loops
        if b"L" in params:
            count = params[b"L"]
            if count is BARE or math.isnan(count) or count == 0:
                raise GcodeError("M808 L0 repeats forever; tether runs only loops of a given count", number,
                                 _column(text, b"L"), text)
            if count != int(count) or not 1 <= count <= MAX_LOOP_COUNT:
                raise GcodeError(f"M808 L must be a whole number of times from 1 to {MAX_LOOP_COUNT}", number,
                                 _column(text, b"L"), text)
            if len(loops) >= MAX_LOOP_NESTING:
                raise GcodeError(f"M808 loops nest at most {MAX_LOOP_NESTING} deep", number, 1, text)
            body = Loop(offset + len(text) + 1, number + 1, int(count) - 1)
            self._set_modal(replace(self.modal, loops=(*loops, body)))
            return
        if not loops:
            raise GcodeError("M808 ends a loop, but no M808 L<count> started one", number, 1, text)
        inner = loops[-1]
        if inner.remaining == 0:
            self._set_modal(replace(self.modal, loops=loops[:-1]))
        elif self._reread is None:
            raise GcodeError("M808 loops need the program as a file that can be read again", number, 1, text)
        else:
            self._set_modal(replace(self.modal, loops=(*loops[:-1], replace(inner, remaining=inner.remaining - 1))))
            self._jump = (inner.offset, inner.line)

    def _unsupported(self, code: str, number: int, text: bytes) -> None:
        policy = self.options.unsupported
        extended = not code[:1].isalpha() or not code[1:].isdigit()
        what = (f"{code} is an extended (Klipper) command, which tether does not run" if extended
                else f"unsupported command {code}")
        if policy == "error":
            raise GcodeError(what, number, 1, text)
        if policy == "warn":
            self.stats.unsupported[code] += 1
            if code not in self._warned:
                self._warned.add(code)
                log.warning("line %d: %s; ignoring it (reported once per code)", number,
                            what if extended else f"{code} is not supported")


_SIMPLE_MODES: dict[bytes, Callable[[Modal], Modal]] = {
    b"G90": lambda m: replace(m, absolute=True), b"G91": lambda m: replace(m, absolute=False),
    b"M82": lambda m: replace(m, e_relative=False), b"M83": lambda m: replace(m, e_relative=True),
    b"G20": lambda m: replace(m, inches=True), b"G21": lambda m: replace(m, inches=False),
}


def _column(text: bytes, letter: bytes) -> int:
    index = text.upper().find(letter)
    return index + 1 if index >= 0 else 1
