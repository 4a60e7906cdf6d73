"""A G-code file as a stream of planned segments, in bounded memory.

``program_segments`` reads, interprets and builds segments batch by batch; ``Lookahead`` keeps a window of them,
plans it, and hands out the leading segments whose profile can no longer change (see ``motion.plan``)."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import BinaryIO

import numpy as np

from tether.planners.base import FloatArray
from tether.planners.gcode.fastpath import BlockInterpreter
from tether.planners.gcode.interpreter import BATCH_SEGMENTS, Modal, ProgramStats
from tether.planners.gcode.lexer import read_blocks, read_lines
from tether.planners.gcode.motion import Profile, Segments, plan
from tether.planners.gcode.options import GcodeOptions
from tether.planners.gcode.path import Mark, SegmentBuilder


@dataclass(frozen=True)
class ResumePoint:
    """Where to start reading: the byte offset and number of a line, the modal state and the physical position
    (x, y, z, e, machine frame) in force just before it."""

    offset: int
    line: int
    modal: Modal
    feed_mm_s: float
    position: tuple[float, float, float, float]


class ProgramReader:
    """Reads one program from a start point; ``stats`` fill in as it goes. With ``fast``, whole blocks of lines at
    a time (``fastpath``: the same segments, faster, but a block takes milliseconds: not between two ticks)."""

    def __init__(self, stream: BinaryIO, options: GcodeOptions, start: ResumePoint,
                 batch_segments: int = BATCH_SEGMENTS, keep_modals: bool = False, fast: bool = False) -> None:
        self.options = options
        self.interpreter = BlockInterpreter(options.interpreter(), np.array(start.position), start.modal,
                                            start.feed_mm_s, ProgramStats(), batch_segments)
        self.builder = SegmentBuilder(options.machine_limits(), keep_modals)
        self._stream = stream
        self._start = start
        self._fast = fast

    @property
    def stats(self) -> ProgramStats:
        return self.interpreter.stats

    def __iter__(self) -> Iterator[tuple[Segments, list[Mark]]]:
        read = read_blocks if self._fast else read_lines
        reread = self._reread_blocks if self._fast else self._reread
        run = self.interpreter.run_blocks if self._fast else self.interpreter.run
        lines = read(self._stream, offset=self._start.offset, number=self._start.line,
                     max_line_bytes=self.options.max_line_bytes)
        for batch in run(lines, reread):
            yield self.builder.build(batch)

    def _reread(self, offset: int, number: int) -> Iterator[tuple[int, int, bytes]]:
        return read_lines(self._stream, offset=offset, number=number, max_line_bytes=self.options.max_line_bytes)

    def _reread_blocks(self, offset: int, number: int) -> Iterator[tuple[int, int, bytes]]:
        return read_blocks(self._stream, offset=offset, number=number, max_line_bytes=self.options.max_line_bytes)


def start_point(options: GcodeOptions, position: FloatArray | None = None) -> ResumePoint:
    """The start of a file, with the effector at ``position`` (x, y, z, e; default: home, e = 0)."""
    here = (*options.home_mm, 0.0) if position is None else tuple(float(v) for v in position)
    return ResumePoint(0, 1, Modal(limits=options.gcode_limits()), options.default_feed_mm_s,
                       (here[0], here[1], here[2], here[3]))


class Lookahead:
    """The planning window: push segments in, take final (segments, profile) chunks out."""

    def __init__(self, window: int, speed_factor: float = 1.0) -> None:
        self.window = window
        self.speed_factor = speed_factor
        self._pending: list[Segments] = []
        self._count = 0
        self.v0 = 0.0

    def push(self, segments: Segments) -> Iterator[tuple[Segments, Profile]]:
        if len(segments):
            self._pending.append(segments)
            self._count += len(segments)
        while self._count >= self.window:
            chunk = self._plan(end_at_rest=True)
            if chunk is None:  # every pending segment is within a stop of the window's end: widen it
                self.window *= 2
                break
            yield chunk

    def finish(self) -> Iterator[tuple[Segments, Profile]]:
        if self._count:
            chunk = self._plan(end_at_rest=True, everything=True)
            if chunk is not None:
                yield chunk

    def _plan(self, *, end_at_rest: bool, everything: bool = False) -> tuple[Segments, Profile] | None:
        window = Segments.concat(self._pending) if len(self._pending) > 1 else self._pending[0]
        profile, final = plan(window, self.v0, speed_factor=self.speed_factor, end_at_rest=end_at_rest)
        if everything:
            final = len(window)
        if final == 0:
            return None
        done = window.take(slice(0, final))
        rest = window.take(slice(final, None))
        self._pending = [rest] if len(rest) else []
        self._count = len(rest)
        self.v0 = float(profile.v_exit[final - 1])
        return done, profile.head(final)
