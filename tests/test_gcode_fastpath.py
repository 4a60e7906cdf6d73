"""The preflight's fast path (whole blocks, ``fastpath.py`` and ``fastlex.py``) against the exact path (line by
line): the same batches, statistics and errors to the last bit, on random mixes of lines and on the real slicer
files."""

from __future__ import annotations

import io
import logging
import math
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.machine_util import printer9
from tests.shared import GCODE
from tether.planners.gcode.fastpath import BlockInterpreter
from tether.planners.gcode.interpreter import Batch, InterpreterOptions, Limits
from tether.planners.gcode.lexer import GcodeError, parse_line, read_blocks, read_lines
from tether.planners.gcode.options import GcodeOptions
from tether.planners.gcode.stream import ProgramReader, start_point

LIMITS = Limits((300.0, 300.0, 50.0, 100.0), (3000.0, 3000.0, 500.0, 10000.0), 1500.0, 3000.0, 3000.0)


def options(**changes: Any) -> InterpreterOptions:
    base: dict[str, Any] = dict(origin_mm=(-125.0, -105.0, 300.0), home_mm=(0.0, 0.0, 100.0), limits=LIMITS,
                                default_feed_mm_s=25.0, home_feed_mm_s=50.0, arc_tolerance_mm=0.05)
    return InterpreterOptions(**{**base, **changes})


# ----- random programs ------------------------------------------------------------------------------------------

def _number(draw: st.DrawFn) -> str:
    kind = draw(st.integers(0, 9))
    if kind == 0:
        return draw(st.sampled_from(["0", "-0", "1.", ".5", "-.25", "+3", "007", "-0.000", "1e3", "1.2.3", "", "--1",
                                     "nan", "9" * 20, "12345678901234.5", "1" * 400]))
    value = draw(st.floats(-400, 400, allow_nan=False))
    decimals = draw(st.integers(0, 6))
    text = f"{value:.{decimals}f}"
    if draw(st.booleans()) and text.lstrip("-").startswith("0."):
        text = text.replace("0.", ".", 1)  # as PrusaSlicer writes them
    return text


@st.composite
def move(draw: st.DrawFn) -> str:
    words = draw(st.lists(st.sampled_from("XYZEF"), unique=True, max_size=5))
    if draw(st.integers(0, 9)) == 0:
        words += draw(st.lists(st.sampled_from("XYZEFIJRS"), max_size=2))  # a word twice, or one a move lacks
    parts = []
    for letter in words:
        number = _number(draw)
        if letter == "F" and draw(st.integers(0, 4)):
            number = str(draw(st.sampled_from([60, 600, 1200.5, 7200, 9000, 0.3, 0])))
        parts.append(letter + draw(st.sampled_from(["", "", "", " ", "\t"])) + number)
    head = draw(st.sampled_from(["G1", "G1", "G1", "G0", "G01", "G00", "g1", "G10"]))
    sep = draw(st.sampled_from([" ", " ", " ", "  ", "", "\t"]))
    line = head + "".join(sep + part for part in parts)
    tail = draw(st.sampled_from(["", "", "", " ", "\r", " ; comment", ";X10", " (note) ", "*"]))
    return line.lower() if draw(st.integers(0, 19)) == 0 else line + tail


@st.composite
def plain_move(draw: st.DrawFn) -> str:
    """A move as slicers write them (the fast path's own), now and then with a word out of the usual order."""
    words = draw(st.lists(st.sampled_from("XYZEF"), unique=True, min_size=1, max_size=5))
    if draw(st.integers(0, 3)):
        words = sorted(words, key="XYZEF".index)
    parts = [letter + (f"{draw(st.sampled_from([60, 720, 1200, 3600, 7200]))}" if letter == "F" else
                       f"{draw(st.floats(-300, 300, allow_nan=False)):.{draw(st.integers(0, 5))}f}")
             for letter in words]
    return draw(st.sampled_from(["G1 ", "G1 ", "G0 "])) + " ".join(parts)


def _checksummed(text: str) -> str:
    value = 0
    for byte in text.encode():
        value ^= byte
    return f"{text}*{value}"


OTHERS = ["G90", "G91", "M82", "M83", "G20", "G21", "G92 E0", "G92 X1 Y2", "G92", "M220 S50", "M220 S100",
          "M221 S90", "M221 S100", "M204 P800", "M204 P1250 T2500", "M204 S500", "M203 X100", "M201 X1000 Y1000",
          "M204 P800", "M204 P1000", "M204 S0", "M204 P99999", "M204 P", "M204 P99999 T0", "M201 X-5",
          "M73 P10", "M73 P20 R5", "M400", "G4 P10", "G4 S0", "M106 S255", "M104 S200", "M117 hello world", "T0",
          "G28", "G28 Z", "G2 X10 Y0 I5 J0", "G3 X0 Y0 R5", "G2 X1 Y1 I-1 J0 E1", "M808 L2", "M808", "; comment",
          "", "   ", "(only a comment)", ";TYPE:Perimeter", "G1 X1 (inline) Y2", "GET_POSITION",
          "SET_VELOCITY_LIMIT ACCEL=500", "M112", "G1 F0", "G1 Xnan", "N12 G1 X5", "G1 X5 Y 6"]


@st.composite
def program(draw: st.DrawFn) -> str:
    lines = draw(st.lists(st.one_of(plain_move(), plain_move(), plain_move(), move(), st.sampled_from(OTHERS),
                                    st.builds(_checksummed, move())), max_size=60))
    return "\n".join(lines) + draw(st.sampled_from(["", "\n", "\n\n"]))


def _blocks(data: bytes, cuts: list[int]) -> list[tuple[int, int, bytes]]:
    """The program's lines in blocks cut after the given line indices (as read_blocks gives them)."""
    lines = data.split(b"\n") if data else []
    if data.endswith(b"\n"):
        lines.pop()
    if not lines:
        return []
    blocks, number, offset, first = [], 1, 0, 0
    for cut in [*sorted({c % max(len(lines), 1) for c in cuts}), len(lines) - 1]:
        if cut < first:
            continue
        block = b"\n".join(lines[first:cut + 1])
        blocks.append((number, offset, block))
        number += cut + 1 - first
        offset += len(block) + 1
        first = cut + 1
    return blocks


def _run(interpreter: BlockInterpreter, batches: Any) -> tuple[list[Batch], GcodeError | None]:
    out: list[Batch] = []
    try:
        for batch in batches:
            out.append(batch)
    except GcodeError as exc:
        return out, exc
    return out, None


def _same_batches(exact: list[Batch], fast: list[Batch]) -> None:
    assert len(exact) == len(fast)
    for a, b in zip(exact, fast, strict=True):
        for name in ("modal_id", "start", "end", "feed_mm_s", "line", "offset", "command"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), name
        assert a.event == b.event
        assert max(a.modals) == max(b.modals) and a.modals[max(a.modals)] == b.modals[max(b.modals)]
        for i in np.unique(a.modal_id):
            assert a.modals[int(i)] == b.modals[int(i)]


def _error(exc: GcodeError | None) -> tuple[int, int, str, str] | None:
    return None if exc is None else (exc.line, exc.column, exc.message, exc.text)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(program(), st.lists(st.integers(0, 100), max_size=4), st.sampled_from(["stop", "skip"]),
       st.sampled_from(["warn", "error"]), st.one_of(st.integers(1, 9), st.just(4096)))
def test_fast_and_exact_paths_give_the_same_batches(text: str, cuts: list[int], on_error: str, unsupported: str,
                                                   batch: int) -> None:
    _same_on_both_paths(text, cuts, on_error, unsupported, batch)


#: What a slicer writes between its moves, a limits line most often (the fast path carries those as a column of
#: modal numbers), now and then one that is wrong or clamped.
BETWEEN = ["M204 P800", "M204 P1000", "M204 P1000", "M204 S1250", "M204 P1250 T2500", "M204 R900", "M203 X200",
           "M201 X2000 Y2000", "M204 S0", "M204 P", "M204 P99999", "M204 P99999 T0", "M201 Z-1", "M73 P10 R3",
           "M106 S128", ";TYPE:Perimeter", "G92 E0", "G92 E-2.5", "G92 E", "M400",
           "M204 S1250 ; acceleration"]


@st.composite
def sliced(draw: st.DrawFn) -> str:
    # G92 E0 as slicers write it after each layer: no cut while E is relative (M83, G91), a cut while absolute.
    lines = draw(st.lists(st.one_of(plain_move(), plain_move(), st.sampled_from(BETWEEN),
                                    st.sampled_from(["G92 E0", "G92 E1.5"])), max_size=80))
    mode = draw(st.sampled_from(["M83", "M83", "M82", "G91"]))
    return "\n".join([mode, *lines])


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(sliced(), st.lists(st.integers(0, 100), max_size=3), st.sampled_from(["stop", "skip"]),
       st.sampled_from([3, 40, 4096]))
def test_limits_between_moves_give_the_same_batches(text: str, cuts: list[int], on_error: str, batch: int) -> None:
    """Slicer-like programs, the M204s among the moves: the modal number of every segment, the modal states of
    every batch, the notes and errors in order, as the exact path gives them."""
    _same_on_both_paths(text, cuts, on_error, "warn", batch)


def _same_on_both_paths(text: str, cuts: list[int], on_error: str, unsupported: str, batch: int) -> None:
    logging.disable(logging.WARNING)
    data = text.encode()
    opts = options(on_error=on_error, unsupported=unsupported)
    results = []
    for fast in (False, True):
        interpreter = BlockInterpreter(opts, np.array([0.0, 0.0, 100.0, 0.0]), batch_segments=batch)
        stream = io.BytesIO(data)
        if fast:
            run = interpreter.run_blocks(_blocks(data, cuts), lambda o, n, f=stream: read_blocks(f, offset=o, number=n))
        else:
            run = interpreter.run(read_lines(stream), lambda o, n, f=stream: read_lines(f, offset=o, number=n))
        batches, error = _run(interpreter, run)
        s = interpreter.stats
        results.append((batches, _error(error), s.moves, s.path_length_mm, s.extrude_length_mm, dict(s.unsupported),
                        [_error(e) for e in s.errors], s.notes, interpreter.last_line, interpreter.position,
                        interpreter.feed_mm_s, interpreter.modal, interpreter.command_count))
    exact, fast = results
    _same_batches(exact[0], fast[0])
    assert exact[1:] == fast[1:]


def test_plain_moves_take_the_fast_path() -> None:
    """The fast path is what reads a slicer's moves: the exact path would give the same, but slower (this holds
    the benchmark's premise, not the result)."""
    from tether.planners.gcode.fastlex import MOVE, lex_block

    lexed = lex_block(b"G1 X65.079 Y84.259 E.0046\nG1 F7200;_WIPE\nG1 Z.6 F720\n;TYPE:Perimeter\nG0 X-1.5 Y+2.")
    assert lexed.kind.tolist() == [MOVE, MOVE, MOVE, 0, MOVE]
    np.testing.assert_array_equal(lexed.values[0], [65.079, 84.259, math.nan, 0.0046, math.nan])
    np.testing.assert_array_equal(lexed.values[4], [-1.5, 2.0, math.nan, math.nan, math.nan])


def _lexed_as_exact(lines: list[str]) -> int:
    """Every line the block lexer takes for a plain move has the words the exact lexer reads, to the bit (the
    sign of a zero too); returns how many lines it took."""
    from tether.planners.gcode.fastlex import MOVE, WORDS, lex_block

    lexed = lex_block("\n".join(lines).encode())
    moves = np.flatnonzero(lexed.kind == MOVE).tolist()
    for i in moves:
        command = parse_line(lines[i].encode(), i + 1)
        assert command is not None and command[0] in (b"G0", b"G1")
        expected = [command[1].get(bytes([letter]), math.nan) for letter in WORDS]
        got = lexed.values[i].tolist()
        assert np.array_equal(got, expected, equal_nan=True), lines[i]
        assert np.array_equal(np.signbit(got), np.signbit(expected)), lines[i]
    return len(moves)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.one_of(move(), plain_move()), min_size=1, max_size=40))
def test_fast_lexer_reads_moves_as_the_exact_lexer(lines: list[str]) -> None:
    _lexed_as_exact(lines)


@settings(max_examples=50, deadline=None)
@given(st.text("0123456789", min_size=11, max_size=11))
def test_fast_lexer_reads_every_layout_of_a_number(digits: str) -> None:
    """Numbers of every width the block lexer reads and one more, the dot in every place and a sign or none:
    read as float() reads them, and all those it can read taken (the wider ones left to the exact lexer)."""
    from tether.planners.gcode.fastlex import WIDTH

    lines = [f"G1 X{sign}{digits[:whole]}{dot}{digits[whole:whole + fraction]}"
             for sign in ("", "-", "+") for dot in (".", "") for whole in range(WIDTH + 2)
             for fraction in range(WIDTH + 2 - whole) if whole + fraction]
    readable = sum(len(line) - len("G1 X") <= WIDTH for line in lines)
    assert _lexed_as_exact(lines) == readable


# ----- built segments, as the preflight reads them -----------------------------------------------------------

def _read(data: bytes, opts: GcodeOptions, fast: bool) -> tuple[list[Any], list[Any], Any, Any, int]:
    """What a ProgramReader gives: segments and marks per batch, the error that ended it, stats, last line."""
    reader = ProgramReader(io.BytesIO(data), opts, start_point(opts), fast=fast)
    segments, marks, error = [], [], None
    try:
        for piece, piece_marks in reader:
            segments.append(piece)
            marks.append(piece_marks)
    except GcodeError as exc:
        error = _error(exc)
    return segments, marks, error, reader.stats, reader.interpreter.last_line


def _same_reading(data: bytes, opts: GcodeOptions) -> None:
    (exact, exact_marks, exact_error, exact_stats, exact_last), (fast, fast_marks, fast_error, fast_stats, fast_last) \
        = (_read(data, opts, fast) for fast in (False, True))
    assert len(exact) == len(fast) and exact_last == fast_last
    assert exact_marks == fast_marks and exact_error == fast_error
    for a, b in zip(exact, fast, strict=True):
        for field in a.__dataclass_fields__:
            assert np.array_equal(getattr(a, field), getattr(b, field)), field
    assert (exact_stats.moves, exact_stats.path_length_mm, exact_stats.extrude_length_mm) == \
        (fast_stats.moves, fast_stats.path_length_mm, fast_stats.extrude_length_mm)
    assert exact_stats.unsupported == fast_stats.unsupported and exact_stats.notes == fast_stats.notes


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.one_of(sliced(), st.sampled_from(["M73 P50", "M73 P60 R1", "M73 P70", "G4 P5", "M400", "G1 X1 Y",
                                                      "M73 P80\nG1 X1 Y"])),
                max_size=12), st.sampled_from(["stop", "skip"]))
def test_progress_runs_built_together_give_the_same_segments(parts: list[str], on_error: str) -> None:
    """The fast reader builds the batches that end in progress marks (M73) together: the same segments, the same
    marks at the same indices, and the batches before an error that stops the reading still given."""
    logging.disable(logging.WARNING)
    opts = GcodeOptions.model_validate({**printer9().planner.options, "on_error": on_error})
    _same_reading("\n".join(parts).encode(), opts)


# ----- the real slicer files ------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["benchy_prusaslicer.gcode", "benchy_arcs.gcode"])
def test_fast_and_exact_paths_plan_the_slicer_files_alike(name: str) -> None:
    logging.disable(logging.WARNING)
    _same_reading((GCODE / name).read_bytes(), GcodeOptions.model_validate(printer9().planner.options))
