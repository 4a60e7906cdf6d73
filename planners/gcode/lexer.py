"""G-code lines into commands, streaming: the file is read in chunks, never whole.

Every line keeps its number (1-based) and the byte offset of its first byte, so errors name the line and column and
the journal can resume from an exact place. Comments (``;`` to the end of the line, ``( ... )`` inline), ``N..``
line numbers and ``*..`` checksums (checked when present) are handled here; letters may be in either case and
whitespace is loose (``g1x10 y 2`` is ``G1 X10 Y2``).

Speed matters (a 10-hour print is millions of lines), so well-formed lines take a fast path of C-level bytes
operations; anything unusual falls back to a regular expression that also finds the column of an error.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterator
from typing import BinaryIO

import numpy as np

CHUNK_BYTES = 1 << 20
FIRST_CHUNK_BYTES = 1 << 12
#: The longest line read (slicers write under 100 bytes; thumbnails in comments under 100 too).
MAX_LINE_BYTES = 1 << 16

#: A word is a letter and an optional number; anything else that is not whitespace is junk (group 3).
_TOKEN = re.compile(rb"([A-Z])[ \t]*([-+]?(?:[0-9]+\.?[0-9]*|\.[0-9]+))?|(\S)")
_PAREN = re.compile(rb"\([^)]*\)")
#: A number float() would take that is not one (NaN, infinity), after a letter.
_NOT_FINITE = re.compile(rb"[ \t]*[-+]?(?:NAN|INF(?:INITY)?)(?![A-Z0-9_])")
#: A Klipper extended command (GET_POSITION, SET_VELOCITY_LIMIT ACCEL=500, a macro name): a first word of two or
#: more letters or underscores, as Klipper tells them from G, M and T words.
_EXTENDED = re.compile(rb"[ \t]*(?:N[ \t]*[0-9]+[ \t]+)?([A-Z_]{2,}[A-Z0-9_]*)(?=\s|$)")
#: The command word, after an optional N line number.
_HEAD = re.compile(rb"[ \t]*(?:N[ \t]*[0-9]+[ \t]*)?([GMT])[ \t]*([0-9]+)")
_LETTERS = b"ABCDEFGHIJKLMNOPQRSTUVWXYZ"
#: A line shorter than this cannot hold a number too large for a float (that takes 309 digits).
_FINITE_LINE = 300
#: Words a line can hold without one twice: a command and one of each other letter.
_MAX_WORDS = 1 + len(_LETTERS)
#: Commands whose argument is free text (a message or a file name), not words.
TEXT_COMMANDS = frozenset({b"M117", b"M118", b"M23", b"M28", b"M30", b"M32", b"M928"})
#: The longest command number (G/M/T) read as one.
COMMAND_DIGITS = 5
#: The value of a letter given without a number (``G28 X``): only commands that allow it accept it.
BARE = math.nan

Params = dict[bytes, float]
#: (command such as b"G1", its parameters) or None for a line with no command.
Command = tuple[bytes, Params] | None


class GcodeError(Exception):
    """A line that cannot be read, with where: line (1-based), column (1-based) and the line's text (about
    ``EXCERPT_CHARS`` of it around the column when the line is longer)."""

    def __init__(self, message: str, line: int, column: int, text: bytes) -> None:
        self.message = message
        self.line = line
        self.column = column
        self.text = excerpt(text, column)
        super().__init__(f"line {line}, column {column}: {message}: {self.text!r}")


#: How much of a long line an error shows, around the column it names.
EXCERPT_CHARS = 80
#: How much of a word an error message quotes.
WORD_CHARS = 24


def excerpt(text: bytes, column: int) -> str:
    """The line as text, cut to about ``EXCERPT_CHARS`` around ``column`` (with … where it was cut)."""
    if len(text) <= EXCERPT_CHARS:
        return text.decode("utf-8", "replace")
    start = max(0, min(column - 1 - EXCERPT_CHARS // 2, len(text) - EXCERPT_CHARS))
    cut = text[start:start + EXCERPT_CHARS].decode("utf-8", "replace")
    return ("…" if start > 0 else "") + cut + ("…" if start + EXCERPT_CHARS < len(text) else "")


def shown(word: bytes) -> str:
    """A word for a message, cut to ``WORD_CHARS``."""
    text = word.decode("latin-1")
    return text if len(text) <= WORD_CHARS else text[:WORD_CHARS - 1] + "…"


def read_lines(stream: BinaryIO, *, offset: int = 0, number: int = 1,
               max_line_bytes: int = MAX_LINE_BYTES) -> Iterator[tuple[int, int, bytes]]:
    """(line number, byte offset, text without the line ending) of every line from byte ``offset``, which is the
    start of line ``number``. A line longer than ``max_line_bytes`` ends the reading with a GcodeError (see
    ``read_blocks``)."""
    for first, at, block in read_blocks(stream, offset=offset, number=number, max_line_bytes=max_line_bytes):
        for text in block.split(b"\n"):
            yield first, at, text
            at += len(text) + 1
            first += 1


def read_blocks(stream: BinaryIO, *, offset: int = 0, number: int = 1,
                max_line_bytes: int = MAX_LINE_BYTES) -> Iterator[tuple[int, int, bytes]]:
    """(number and byte offset of its first line, block) for blocks of whole lines from byte ``offset``, the start
    of line ``number``; a block is its lines joined by newlines (no final one). The chunks read grow from
    ``FIRST_CHUNK_BYTES`` to ``CHUNK_BYTES``, so that reading a few lines again (a loop's body, M808) costs a few
    kilobytes, not a megabyte. A line longer than ``max_line_bytes`` ends the reading with a GcodeError once the
    lines before it are given: nothing of it is kept past the cap."""
    stream.seek(offset)
    rest = b""
    size = min(FIRST_CHUNK_BYTES, CHUNK_BYTES)
    while chunk := stream.read(size):
        size = min(2 * size, CHUNK_BYTES)
        data = rest + chunk
        cut = data.rfind(b"\n")
        if cut >= 0:
            block, rest = data[:cut], data[cut + 1:]
            if cut > max_line_bytes:
                long = _first_long_line(block, max_line_bytes)
                if long is not None:
                    if long:
                        yield number, offset, block[:long - 1]
                        number += block.count(b"\n", 0, long)
                    raise _too_long(number, block[long:long + max_line_bytes + 1], max_line_bytes)
            yield number, offset, block
            number += block.count(b"\n") + 1
            offset += cut + 1
        else:
            rest = data
        if len(rest) > max_line_bytes:
            raise _too_long(number, rest, max_line_bytes)
    if rest:
        yield number, offset, rest


def _first_long_line(block: bytes, max_line_bytes: int) -> int | None:
    """The start of the first line of ``block`` longer than ``max_line_bytes``, or None."""
    ends = np.flatnonzero(np.frombuffer(block, dtype=np.uint8) == 10)
    starts = np.concatenate(([0], ends + 1))
    lengths = np.concatenate((ends, [len(block)])) - starts
    long = np.flatnonzero(lengths > max_line_bytes)
    return int(starts[long[0]]) if len(long) else None


def _too_long(number: int, text: bytes, max_line_bytes: int) -> GcodeError:
    return GcodeError(f"the line is longer than planner.options.max_line_bytes ({max_line_bytes} bytes)", number,
                      max_line_bytes + 1, text[: max_line_bytes + 1])


def _checked(code: bytes, text: bytes, number: int, star: int) -> bytes:
    """The part before ``*`` once its checksum (XOR of every byte before the ``*``) is verified."""
    digits = code[star + 1:].strip()
    if not digits.isdigit():
        raise GcodeError("checksum is not a number", number, star + 2, text)
    expected = 0
    for byte in code[:star]:
        expected ^= byte
    if int(digits) != expected:
        raise GcodeError(f"bad checksum {int(digits)} (the line's is {expected})", number, star + 2, text)
    return code[:star]


def _strip(text: bytes, number: int) -> bytes:
    """The code of a line: comments and a verified checksum removed, in upper case."""
    code = text
    semicolon = code.find(b";")
    if semicolon >= 0:
        code = code[:semicolon]
    if b"(" in code or b")" in code:
        code = _PAREN.sub(lambda comment: b" " * len(comment[0]), code)  # blanked: the columns stay the text's
        if b"(" in code or b")" in code:
            bad = max(code.find(b"("), code.find(b")"))
            raise GcodeError("unbalanced parenthesis comment", number, bad + 1, text)
    star = code.find(b"*")
    if star >= 0:
        code = _checked(code, text, number, star)
    return code if code.isupper() else code.upper()


def parse_line(text: bytes, number: int) -> Command:
    """The command on one line, or None for a blank or comment-only line. Raises GcodeError."""
    code = _strip(text, number)
    parts = code.split(None, _MAX_WORDS)  # a longer line has a word twice: the slow path finds the first
    if not parts:
        return None
    # Fast path, for nearly every line a slicer writes: a known command word, then words of one letter and a
    # plain number each. The checks after the conversion catch what float() alone would let through (a letter
    # inside a number, as in X1E5 or XNAN, an underscore, or digits too many for a float: inf); anything unusual
    # is read again by _parse_words, which names what is wrong.
    command = _CODES.get(parts[0])
    if command is not None and len(parts) <= _MAX_WORDS:
        try:
            params = {part[:1]: float(part[1:]) for part in parts[1:]}
        except ValueError:  # a bad number, or a letter without one
            pass
        else:
            keys = b"".join(params)
            if (len(params) == len(parts) - 1 and (not keys or keys.isalpha())
                    and len(code) - len(code.translate(None, _LETTERS)) == len(parts)
                    and b"G" not in keys and b"M" not in keys and b"N" not in keys and b"_" not in code
                    and (len(code) < _FINITE_LINE or math.isfinite(sum(params.values())))):
                return command, params
    return _parse_words(code, text, number)


def _parse_words(code: bytes, text: bytes, number: int) -> Command:
    """The slow path: word by word, stopping at the first thing that is wrong (its column is the error's)."""
    head = _HEAD.match(code)
    if head is not None and head[1] + head[2] in TEXT_COMMANDS:
        return head[1] + head[2], {}
    extended = _EXTENDED.match(code)
    if extended is not None:
        return extended[1], {}  # its arguments (NAME=VALUE) mean nothing here: tether does not run it
    tokens = _TOKEN.finditer(code)
    first: re.Match[bytes] | None = next(tokens)
    if first is not None and first[1] == b"N":  # a line number
        first = next(tokens, None)
    if first is None:
        return None
    if first[3]:
        raise GcodeError(f"unexpected {first[3].decode('latin-1')!r}", number, first.start() + 1, text)
    head_letter, head_digits = first[1], first[2] or b""
    if head_letter not in b"GMT" or not head_digits.isdigit() or len(head_digits) > COMMAND_DIGITS:
        raise GcodeError(f"a line must start with a G, M or T command, not {shown(head_letter + head_digits)!r}",
                         number, first.start() + 1, text)
    params: Params = {}
    for token in tokens:
        column = token.start() + 1
        if token[3]:
            raise GcodeError(f"unexpected {token[3].decode('latin-1')!r}", number, column, text)
        letter, digits = token[1], token[2]
        if digits is None and (word := _NOT_FINITE.match(code, token.end())) is not None:
            raise GcodeError(f"{letter.decode()} is not a number: {shown(word[0])!r}", number, column, text)
        if letter in b"GMN":
            raise GcodeError(f"a second command word {shown(letter + (digits or b''))!r} on one line", number,
                             column, text)
        if letter in params:
            raise GcodeError(f"{letter.decode()} given twice", number, column, text)
        params[letter] = _number(letter, digits, text, number, column)
    return head_letter + str(int(head_digits)).encode(), params


def _number(letter: bytes, digits: bytes | None, text: bytes, number: int, column: int) -> float:
    if not digits:
        return BARE
    value = float(digits)
    if not math.isfinite(value):
        raise GcodeError(f"{letter.decode()} {shown(digits)} is too large a number", number, column, text)
    return value


#: Command words as slicers write them, to their canonical form (``G01`` is ``G1``).
_CODES: dict[bytes, bytes] = {
    **{f"{letter}{n}".encode(): f"{letter}{n}".encode() for letter in "GM" for n in range(1000)},
    **{f"G{n:02}".encode(): f"G{n}".encode() for n in range(10)},
    **{f"T{n}".encode(): f"T{n}".encode() for n in range(16)},
}
for _text_command in TEXT_COMMANDS:
    _CODES.pop(_text_command, None)
