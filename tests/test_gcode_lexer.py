"""The G-code lexer: words, comments, checksums, case and whitespace, and errors that say where."""

from __future__ import annotations

import io
import itertools
import math
from functools import reduce

import pytest
from hypothesis import given
from hypothesis import strategies as st

from tether.planners.gcode.lexer import GcodeError, parse_line, read_lines

LETTERS = "XYZEFIJRSP"
numbers = st.decimals(min_value=-10000, max_value=10000, places=4, allow_nan=False, allow_infinity=False)


def checksum(text: str) -> int:
    return reduce(lambda a, b: a ^ b, text.encode(), 0)


@st.composite
def lines(draw: st.DrawFn) -> tuple[str, str, dict[str, float]]:
    code = draw(st.sampled_from(["G0", "G1", "G2", "G3", "G92", "M204", "M220"]))
    letters = draw(st.lists(st.sampled_from(LETTERS), unique=True, max_size=6))
    values = {letter: draw(numbers) for letter in letters}
    space = st.sampled_from(["", " ", "  ", "\t"])
    parts = [draw(st.sampled_from([code, code.lower(), code[0] + "0" + code[1:]]))]
    for letter, value in values.items():
        name = draw(st.sampled_from([letter, letter.lower()]))
        parts.append(draw(space) + name + draw(st.sampled_from(["", " "])) + f"{value}")
    text = " ".join(parts) if draw(st.booleans()) else "".join(parts)
    if draw(st.booleans()):
        text = f"N{draw(st.integers(0, 99999))} {text}"
        text = f"{text}*{checksum(text)}"
    if draw(st.booleans()):
        text += draw(st.sampled_from([" ; a comment", ";", " (inline)"]))
    return text, code, {k: float(v) for k, v in values.items()}


@given(lines())
def test_well_formed_lines_parse_to_their_words(case: tuple[str, str, dict[str, float]]) -> None:
    text, code, values = case
    parsed = parse_line(text.encode(), 7)
    assert parsed is not None
    assert parsed[0].decode() == code
    assert {k.decode(): v for k, v in parsed[1].items()} == pytest.approx(values)


@given(st.text(alphabet="GXYZEFgx0123456789.-+ ;()*N\t%#", max_size=40))
def test_any_text_parses_or_names_where_it_is_wrong(text: str) -> None:
    try:
        parse_line(text.encode(), 3)
    except GcodeError as exc:
        assert exc.line == 3
        assert 1 <= exc.column <= max(len(text), 1) + 1
        assert exc.text == text
        assert "line 3, column" in str(exc)


@pytest.mark.parametrize(("text", "column", "message"), [
    ("G1 X1.2.3", 8, "unexpected '.'"),  # the second point: "X1.2" is a word
    ("G1 X10 Y2%", 10, "unexpected '%'"),
    ("G1 X1 X2", 7, "X given twice"),
    ("G1 X1 G0", 7, "second command word"),
    ("X10 Y10", 1, "must start with a G, M or T command"),
    ("N10 G1 X1*99", 11, "bad checksum 99"),
    ("N10 G1 X1*", 11, "checksum is not a number"),
    ("G1 X1 (open comment", 7, "unbalanced parenthesis"),
    ("G1 X" + "9" * 400, 4, "X 99999999999999999999999… is too large a number"),
    ("G1 Xnan", 4, "X is not a number: 'NAN'"),
    ("G1 Y2 X -inf", 7, "X is not a number: '-INF'"),
    ("G1 X1 (a comment) X2", 19, "X given twice"),  # the comment is blanked, not shortened: columns stay
])
def test_malformed_lines_give_the_column_and_the_reason(text: str, column: int, message: str) -> None:
    with pytest.raises(GcodeError) as caught:
        parse_line(text.encode(), 12)
    assert caught.value.column == column
    assert message in caught.value.message
    assert caught.value.line == 12


def test_a_correct_checksum_is_accepted_and_the_line_number_dropped() -> None:
    body = "N42 G1 X5 Y-2.5"
    assert parse_line(f"{body}*{checksum(body)}".encode(), 1) == (b"G1", {b"X": 5.0, b"Y": -2.5})


def test_comments_blank_lines_and_text_commands() -> None:
    assert parse_line(b"   ; just a comment", 1) is None
    assert parse_line(b"", 1) is None
    assert parse_line(b"(a whole-line comment)", 1) is None
    assert parse_line(b"M117 Printing 50% done", 1) == (b"M117", {})
    assert parse_line(b"G1 X1 (why) Y2 ; note", 1) == (b"G1", {b"X": 1.0, b"Y": 2.0})
    command = parse_line(b"G28 X Y", 1)
    assert command is not None and math.isnan(command[1][b"X"])  # a bare letter: only G28 accepts it


def test_lines_keep_their_number_and_byte_offset_across_chunks() -> None:
    text = b"G1 X1\r\n; c\n\nG1 X2\nG1 X3"
    rows = list(read_lines(io.BytesIO(text)))
    assert [(n, o) for n, o, _ in rows] == [(1, 0), (2, 7), (3, 11), (4, 12), (5, 18)]
    assert rows[0][2] == b"G1 X1\r"  # the line ending's \r is whitespace to the parser
    assert parse_line(rows[0][2], 1) == (b"G1", {b"X": 1.0})
    # Reading from an offset starts at that line with its number.
    assert [t for _, _, t in read_lines(io.BytesIO(text), offset=12, number=4)] == [b"G1 X2", b"G1 X3"]


def test_chunk_boundaries_do_not_split_lines(monkeypatch: pytest.MonkeyPatch) -> None:
    import tether.planners.gcode.lexer as lexer

    monkeypatch.setattr(lexer, "CHUNK_BYTES", 3)
    text = b"G1 X10\nG1 Y20\nM400\n"
    assert [t for _, _, t in read_lines(io.BytesIO(text))] == [b"G1 X10", b"G1 Y20", b"M400"]


@given(st.lists(st.sampled_from(LETTERS), min_size=2, max_size=12), st.data())
def test_a_repeated_word_is_reported_where_it_first_repeats(letters: list[str], data: st.DataObject) -> None:
    words = [f"{letter}{data.draw(numbers)}" for letter in letters]
    line = "G1 " + " ".join(words)
    repeats = [i for i, letter in enumerate(letters) if letter in letters[:i]]
    try:
        parsed = parse_line(line.encode(), 5)
    except GcodeError as exc:
        assert repeats, "a line without a repeated word is read"
        first = repeats[0]
        assert exc.column == len("G1 " + " ".join(words[:first])) + 2
        assert exc.message == f"{letters[first]} given twice"
    else:
        assert not repeats and parsed is not None and len(parsed[1]) == len(letters)


@given(st.one_of(st.text(alphabet="0123456789", min_size=1, max_size=20),
                 st.integers(300, 600).flatmap(lambda n: st.text(alphabet="123456789", min_size=n, max_size=n))),
       st.sampled_from(["", ".", "-"]))
def test_a_number_is_finite_or_an_error_naming_its_column(digits: str, sign: str) -> None:
    text = f"G1 Y1 X{sign}{digits}"
    try:
        parsed = parse_line(text.encode(), 2)
    except GcodeError as exc:
        assert exc.column == 7 and "too large a number" in exc.message
    else:
        assert parsed is not None and all(math.isfinite(v) for v in parsed[1].values())


def test_a_huge_line_points_at_its_first_repeat_and_quotes_little_of_it() -> None:
    line = b"G1 " + b"X1 " * 4_200_000  # 12.6 MB, every word a repeat of the first
    with pytest.raises(GcodeError) as caught:
        parse_line(line, 9)
    assert caught.value.column == 7  # the second X, not the last of four million
    assert len(str(caught.value)) < 200 and len(caught.value.text) <= 82
    assert caught.value.text.startswith("G1 X1 X1") and caught.value.text.endswith("…")


def test_extended_commands_are_named_as_such() -> None:
    assert parse_line(b"GET_POSITION", 1) == (b"GET_POSITION", {})
    assert parse_line(b"set_velocity_limit ACCEL=500 ; Klipper\r", 1) == (b"SET_VELOCITY_LIMIT", {})
    assert parse_line(b"N7 EXCLUDE_OBJECT_START NAME=part_1", 1) == (b"EXCLUDE_OBJECT_START", {})


@given(st.integers(256, 4096), st.integers(1, 3))
def test_a_line_over_the_cap_is_refused_with_its_number_and_little_of_its_text(cap: int, before: int) -> None:
    program = b"G1 X1\n" * before + b"; " + b"x" * (3 * cap) + b"\nG1 X2\n"
    lines = read_lines(io.BytesIO(program), max_line_bytes=cap)
    assert [number for number, _, _ in itertools.islice(lines, before)] == list(range(1, before + 1))
    with pytest.raises(GcodeError) as caught:
        next(lines)
    assert caught.value.line == before + 1 and caught.value.column == cap + 1
    assert "max_line_bytes" in caught.value.message and len(caught.value.text) <= 82
    # A line at the cap is read.
    assert len(list(read_lines(io.BytesIO(b"x" * cap + b"\n"), max_line_bytes=cap))) == 1
