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
from tether.planners.gcode.interpreter import BATCH_SEGMENTS, Batch, Modal, ProgramStats
from tether.planners.gcode.lexer import GcodeError, read_blocks, read_lines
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
    a time (``fastpath``), and the batches between progress marks built together: the same segments and marks,
    faster, but a block takes milliseconds (not between two ticks)."""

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
        batches = run(lines, reread)
        if not self._fast:
            for batch in batches:
                yield self.builder.build(batch)
            return
        # Slicers write a progress mark (M73) every few hundred moves, each ending a batch, and a build costs its
        # numpy calls whatever its size: runs of those batches are built as one, then handed out as they came.
        held: list[Batch] = []
        try:
            for batch in batches:
                if batch.event is not None and batch.event.kind == "progress":
                    held.append(batch)
                    if sum(len(b) for b in held) < self.interpreter.batch_segments:
                        continue
                yield from self._build_together(held)
                held = []
                if batch.event is None or batch.event.kind != "progress":
                    yield self.builder.build(batch)
        except GcodeError:  # what came before the error is still checked
            yield from self._build_together(held)
            raise
        yield from self._build_together(held)

    def _build_together(self, held: list[Batch]) -> Iterator[tuple[Segments, list[Mark]]]:
        """The batches ``held`` (each ending in a progress mark), built as one: the same segments and marks as
        built one by one (every column is computed row by row, and the junction between two batches is planned
        like any other)."""
        if len(held) <= 1:
            yield from (self.builder.build(batch) for batch in held)
            return
        first = self.builder.count
        sizes = np.cumsum([len(b) for b in held])
        modals = {number: modal for b in held for number, modal in b.modals.items()}

        def joined(name: str) -> FloatArray:
            column: FloatArray = np.concatenate([getattr(b, name) for b in held])
            return column

        merged = Batch(modals, joined("modal_id"), held[0].start, joined("end"), joined("feed_mm_s"), joined("line"),
                       joined("offset"), joined("command"))
        segments, _ = self.builder.build(merged)
        done = 0
        for batch, size in zip(held, sizes.tolist(), strict=True):
            event = batch.event
            assert event is not None
            yield segments.take(slice(done, size)), [Mark(first + size, event.kind, event.value, event.line)]
            done = size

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
