"""The interpreter's fast path: whole blocks of lines, the plain moves of each block computed at once.

A block is read by ``fastlex.lex_block``; its other lines are parsed one by one. Between two lines that change
the frame (units, absolute/relative, G92, flow, feed percent, loops) or the position (arcs, homing, a move the
block lexer left to the exact path), the frame is fixed, so the end points of all the plain moves of that
stretch are computed in one go: an absolute coordinate is the last one given (carried forward), a relative one a
cumulative sum from the position, the feed the last F given. The lines between that change nothing of that
(M204 and the other limits, events such as M73 or M400, unsupported commands, a G92 of E alone while E is
relative) run through the exact path in their place among the moves; the limits lines do not even cut the
stretch while the batch has room: the modal number of each segment is then a column. Each floating-point
operation is the one the exact path does, in the same order, so both give the same segments to the last bit
(``tests/test_gcode_fastpath.py`` holds them to it); a stretch with anything the exact path would refuse or
warn about (a bad feed, a coordinate out of range) is run through the exact path line by line instead.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from typing import Any

import numpy as np
import numpy.typing as npt

from tether.planners.base import FloatArray
from tether.planners.gcode.fastlex import MOVE, OTHER, FastLines, lex_block
from tether.planners.gcode.interpreter import HANDLED, MAX_MM, MIN_FEED_MM_S, Batch, Interpreter, Reread
from tether.planners.gcode.lexer import Command, GcodeError, parse_line

#: Commands after which the frame or the position is not what the stretch before them computed.
#: The limits commands: they change the modal state alone, nothing the moves' end points are computed from.
LIMITS = frozenset({b"M201", b"M203", b"M204"})
BREAKING = frozenset({b"G0", b"G1", b"G2", b"G3", b"G28", b"G92", b"G90", b"G91", b"G20", b"G21", b"M82", b"M83",
                      b"M220", b"M221", b"M808"})


#: Lines other than plain moves kept parsed, by their text (a slicer repeats a few hundred: M204 P1000, G92 E0).
PARSED_LINES = 4096
_UNSEEN: Command = (b"", {})


class BlockInterpreter(Interpreter):
    """An Interpreter that also reads whole blocks of lines (``lexer.read_blocks``), the same to the last bit."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        # A line's command depends on its text alone (its number only names it in an error, and errors are not
        # kept); nothing changes a command's words once parsed.
        self._parsed: dict[bytes, Command] = {}

    def run_blocks(self, blocks: Iterable[tuple[int, int, bytes]], reread: Reread | None = None) -> Iterator[Batch]:
        """Batches from blocks of lines, as ``run`` gives them from the lines; ``reread`` gives blocks."""
        return self._run(blocks, reread, self._read_block)

    def _read_block(self, number: int, offset: int, block: bytes) -> None:
        lexed = lex_block(block)
        start, end = lexed.start, lexed.end
        first = 0  # the block's line where the present stretch starts
        neutral: list[tuple[int, Command]] = []
        parsed = self._parsed
        for i in np.flatnonzero(lexed.kind == OTHER).tolist():
            text = block[start[i]:end[i]]
            command = parsed.get(text, _UNSEEN)
            if command is _UNSEEN:
                try:
                    command = parse_line(text, number + i)
                except GcodeError:
                    command = (b"", {})  # read again by the exact path, which reports it
                else:
                    if len(parsed) >= PARSED_LINES:
                        parsed.clear()
                    parsed[text] = command
            if command is None:
                continue
            if command[0] and (command[0] not in BREAKING or self._sets_e_alone(command)):
                neutral.append((i, command))
                continue
            self._stretch(lexed, block, number, offset, first, i, neutral)
            neutral = []
            self._read_line(number + i, offset + int(start[i]), text)
            first = i + 1
            if self._jump is not None:
                return
        self._stretch(lexed, block, number, offset, first, len(start), neutral)

    def _stretch(self, lexed: FastLines, block: bytes, number: int, offset: int, lo: int, hi: int,
                 neutral: list[tuple[int, Command]]) -> None:
        """Lines ``lo`` to ``hi`` of the block: plain moves, blank lines and the ``neutral`` lines among them."""
        if hi <= lo:
            return
        rows = lo + np.flatnonzero(lexed.kind[lo:hi] == MOVE)
        moves = self._moves(lexed.values[rows]) if len(rows) else None
        start = lexed.start
        if moves is None:  # no plain move, or one the exact path must read: every line through it
            for i in range(lo, hi):
                if lexed.kind[i] != 0:
                    self._read_line(number + i, offset + int(start[i]), block[start[i]:lexed.end[i]])
            self.last_line = number + hi - 1
            return
        ends, feeds, moving, lengths, extruding = moves
        segment_rows = rows[moving]
        seg_end = ends[moving]
        seg_feed = feeds[moving] * self._frame[5]
        seg_line = (number + segment_rows).astype(float)
        seg_offset = (offset + start[segment_rows]).astype(float)
        seg_command = np.arange(self.command_count + 1, self.command_count + len(seg_end) + 1, dtype=float)
        # At each neutral line (and the stretch's end): the segments before it, and the state after them, read
        # out of the arrays at once (one conversion per stretch, not per line).
        cut_rows = np.searchsorted(rows, [i for i, _ in neutral] + [hi])
        before = np.concatenate(([0], np.cumsum(moving)))[cut_rows]
        last = np.maximum(cut_rows - 1, 0)
        path = np.cumsum(np.concatenate(([self.stats.path_length_mm], lengths)))[before]
        extruded = np.cumsum(np.concatenate(([self.stats.extrude_length_mm],
                                             np.where(extruding, lengths, 0.0))))[before]
        states = zip(cut_rows.tolist(), before.tolist(), ends[last].tolist(), feeds[last].tolist(), path.tolist(),
                     extruded.tolist(), strict=True)
        moves0, commands0 = self.stats.moves, self.command_count
        done_rows = done_segments = 0
        # A limits line (M204 and the like) only changes the modal state the segments after it are made under:
        # while the segments before it still fit in the batch (it runs before the batch is full, as on the exact
        # path) that is a column of modal numbers, not a cut. Changes: how many segments come before each, and
        # the modal number after it.
        changes = [(0, self.modal_id)]
        for (i, command), (cut, segments, position, feed, path_mm, extruded_mm) in zip([*neutral, (hi, None)], states,
                                                                                      strict=True):
            failed: GcodeError | None = None
            if (command is not None and command[0] in LIMITS
                    and self._count + segments - done_segments < self.batch_segments):
                before_id = self.modal_id
                self.last_line = number + i
                try:
                    self._execute(command[0], command[1], number + i, offset + int(start[i]),
                                  block[start[i]:lexed.end[i]])
                except GcodeError as exc:
                    failed = exc
                else:
                    if self.modal_id != before_id:
                        changes.append((segments, self.modal_id))
                    continue
            quiet = command is not None and command[0] not in HANDLED and self.options.unsupported != "error"
            if cut > done_rows and not quiet:
                # The moves before this line are done before it runs (it may flush a batch, change the modal
                # state the segments are made under, or stop the reading).
                part = slice(done_segments, segments)
                self.command_count = commands0 + segments
                self._extend(seg_end[part], seg_feed[part], seg_line[part], seg_offset[part], seg_command[part],
                             _modal_column(changes, done_segments, segments) if len(changes) > 1 else None)
                self.position = position
                self.feed_mm_s = feed
                self.stats.moves = moves0 + segments
                self.stats.path_length_mm = path_mm
                self.stats.extrude_length_mm = extruded_mm
                done_rows, done_segments = cut, segments
                changes = changes[-1:]
            if failed is not None:
                self._failed(failed)
            elif command is not None:
                self._read_line(number + i, offset + int(start[i]), block[start[i]:lexed.end[i]], command)
                if not quiet:  # done: the modal state after it (a G92 E0 is a new one) for the segments after it
                    changes = [(done_segments, self.modal_id)]
        self.last_line = number + hi - 1

    def _sets_e_alone(self, command: Command) -> bool:
        """A G92 of E alone while E is relative (``G92 E0`` after each layer, as slicers write it): its new offset
        changes nothing the moves around it are computed from, so it does not end the stretch."""
        assert command is not None
        code, params = command
        return code == b"G92" and len(params) == 1 and b"E" in params and (self.modal.e_relative
                                                                          or not self.modal.absolute)

    def _moves(self, words: FloatArray) -> tuple[FloatArray, FloatArray, npt.NDArray[np.bool_], FloatArray,
                                                npt.NDArray[np.bool_]] | None:
        """For plain moves (X, Y, Z, E, F as written, NaN where absent) under the frame in force: end points,
        feeds, which move at all, their XYZ lengths and which of those extrude; None when a move is one the exact
        path would refuse (it then reads them)."""
        scale, absolute, e_relative, flow, base, _ = self._frame
        given = ~np.isnan(words)
        here = self.position
        ends = np.empty((len(words), 4))
        for axis in range(3):
            if absolute:
                ends[:, axis] = _carried(words[:, axis] * scale + base[axis], given[:, axis], here[axis])
            else:
                ends[:, axis] = _summed(words[:, axis] * scale, given[:, axis], here[axis])
        e = words[:, 3] * (scale * flow)
        if e_relative or not absolute:
            ends[:, 3] = _summed(e, given[:, 3], here[3])
        else:
            ends[:, 3] = _carried(e + base[3], given[:, 3], here[3])
        feed = words[:, 4] * scale / 60.0
        if not np.all(feed[given[:, 4]] >= MIN_FEED_MM_S):
            return None
        if not np.all(np.abs(ends[:, 0]) + np.abs(ends[:, 1]) + np.abs(ends[:, 2]) + np.abs(ends[:, 3]) <= MAX_MM):
            return None
        feeds = _carried(feed, given[:, 4], self.feed_mm_s)
        delta = ends - np.vstack((np.array(here)[None, :], ends[:-1]))
        moving = (delta[:, 0] != 0.0) | (delta[:, 1] != 0.0) | (delta[:, 2] != 0.0) | (delta[:, 3] != 0.0)
        d = delta[moving]
        lengths = np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2])
        return ends, feeds, moving, lengths, (d[:, 3] > 0.0) & (lengths > 0.0)


def _modal_column(changes: list[tuple[int, int]], lo: int, hi: int) -> FloatArray:
    """The modal numbers of the stretch's segments ``lo`` to ``hi``: each the number after the last change with
    at most that many segments before it (the first of ``changes`` is the one in force at ``lo``)."""
    cuts = np.array([c for c, _ in changes])
    ids = np.array([m for _, m in changes], dtype=float)
    index = np.searchsorted(cuts, np.arange(lo, hi), side="right") - 1
    column: FloatArray = ids[index]
    return column


def _carried(values: FloatArray, given: npt.NDArray[np.bool_], initial: float) -> FloatArray:
    """Each row's value, or the last one given before it, or ``initial``."""
    last = np.where(given, np.arange(len(values)), -1)
    np.maximum.accumulate(last, out=last)
    carried: FloatArray = np.where(last >= 0, values[np.maximum(last, 0)], initial)
    return carried


def _summed(steps: FloatArray, given: npt.NDArray[np.bool_], initial: float) -> FloatArray:
    """``initial`` plus the steps given so far, added one at a time (as the exact path adds them)."""
    summed: FloatArray = np.cumsum(np.concatenate(([initial], np.where(given, steps, 0.0))))[1:]
    return summed
