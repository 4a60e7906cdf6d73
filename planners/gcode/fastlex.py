"""The lexer's fast path for a whole block of lines at once: numpy over the block's bytes.

Nearly every line a slicer writes is a plain move (``G1 X65.079 Y84.259 E.0046``) or a comment. This finds those
lines in a block and reads their numbers for all of them at once; every other line is marked for the exact
per-line path (``lexer.parse_line``), and so is any plain-looking line this cannot read exactly as that path
would. A number is read as float() reads it: a mantissa of at most 15 digits is exact in a double, and so is its
power of ten, so their quotient is float()'s correctly rounded value.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from tether.planners.base import FloatArray

#: Line kinds.
BLANK, MOVE, OTHER = 0, 1, 2
#: The words a plain move may have, in the column order of ``FastLines.values``.
WORDS = b"XYZEF"
#: Digits a number may have here (15 are always exact in a double); a longer one takes the exact path.
MAX_DIGITS = 15

#: The widest number read here (sign, digits and dot); a wider one takes the exact path.
WIDTH = 10
_POW10 = 10.0 ** np.arange(WIDTH + 1)
#: Which columns of a window hold a right-aligned number of each length (0 to WIDTH).
_INSIDE = np.arange(WIDTH)[None, :] >= (WIDTH - np.arange(WIDTH + 1))[:, None]


def _places() -> FloatArray:
    """The place of each column's digit in the mantissa (the number's digits as one integer), by the column of the
    dot (row WIDTH: no dot): 10 ** (WIDTH - 1 - column) after the dot, one place less before it, 0 at the dot."""
    places = np.tile(10.0 ** np.arange(WIDTH - 1, -1, -1), (WIDTH + 1, 1))
    for dot in range(WIDTH):
        places[dot, :dot] /= 10.0
        places[dot, dot] = 0.0
    return places


_PLACES = _places()
#: A word's letter to its column in ``FastLines.values``.
_COLUMN = np.zeros(256, dtype=np.intp)
for _i, _letter in enumerate(WORDS):
    _COLUMN[_letter] = _i
_ZERO, _DOT, _MINUS, _PLUS = b"0"[0], b"."[0], b"-"[0], b"+"[0]


@dataclass
class FastLines:
    """What the fast path read of a block: per line its kind and its start and end in the block, and for a MOVE
    its words as written (NaN where a word is absent)."""

    kind: npt.NDArray[np.uint8]
    start: npt.NDArray[np.intp]
    end: npt.NDArray[np.intp]
    values: FloatArray  # (lines, 5): X, Y, Z, E, F


def _row_count(mask: npt.NDArray[np.bool_]) -> npt.NDArray[np.uint8]:
    """True values per row (einsum over the bytes: numpy's reductions along short rows are slow)."""
    counted: npt.NDArray[np.uint8] = np.einsum("ij->i", mask.view(np.uint8))
    return counted


def _numbers(a: npt.NDArray[np.uint8]) -> npt.NDArray[np.bool_]:
    """Bytes of a number: + - . and digits (43 to 57 but for ',' and '/')."""
    mask: npt.NDArray[np.bool_] = ((a - np.uint8(_PLUS)) <= np.uint8(b"9"[0] - _PLUS)) & (a != 44) & (a != 47)
    return mask


def _spaces(a: npt.NDArray[np.uint8]) -> npt.NDArray[np.bool_]:
    mask: npt.NDArray[np.bool_] = (a == 32) | (a == 13) | (a == 9)
    return mask


def _words(a: npt.NDArray[np.uint8]) -> npt.NDArray[np.bool_]:
    mask: npt.NDArray[np.bool_] = ((a - np.uint8(b"X"[0])) <= np.uint8(2)) | (a == b"E"[0]) | (a == b"F"[0])
    return mask


def lex_block(block: bytes) -> FastLines:
    """Kinds and words of every line of ``block`` (lines joined by newlines)."""
    # Padded, so that a word's window (below) never runs off either end: a is the block, padded[WIDTH + i] its a[i].
    padded = np.frombuffer(b"\n" * WIDTH + block + b"\n" * (WIDTH + 2), dtype=np.uint8)
    a = padded[WIDTH:]
    size = len(block)
    newlines = np.flatnonzero(a[:size] == 10)
    start = np.concatenate(([0], newlines + 1))
    end = np.concatenate((newlines, [size]))
    # The code of a line ends at its first ';' (a comment).
    code_end = end.copy()
    semicolons = np.flatnonzero(a[:size] == ord(";"))
    if len(semicolons):
        owner = np.searchsorted(start, semicolons, side="right") - 1
        first = np.concatenate(([True], owner[1:] != owner[:-1]))
        code_end[owner[first]] = semicolons[first]
    # Blank: no code at all (a whitespace-only code is read by the exact path, which finds it blank too).
    kind = np.where(code_end == start, BLANK, OTHER).astype(np.uint8)
    values = np.full((len(start), len(WORDS)), np.nan)
    # A move starts "G0" or "G1" at its first byte, then a space, a word or the end of its code.
    body = start + 2
    third = a[np.minimum(body, size)]
    move = ((code_end >= body) & (a[start] == b"G"[0]) & ((a[start + 1] == _ZERO) | (a[start + 1] == _ZERO + 1))
            & ((body == code_end) | _spaces(third) | _words(third)))
    moves = np.flatnonzero(move)
    if not len(moves):
        return FastLines(kind, start, end, values)
    # Nothing but spaces, words and numbers in its body, and no number after a space (one not right after its
    # letter, as in "X 10": the exact path reads those).
    space, number, word = _spaces(a), _numbers(a), _words(a)
    bad_byte = ~(space | number | word)
    bad_byte[1:] |= number[1:] & space[:-1]
    bounds = np.empty(2 * len(moves), dtype=np.intp)
    bounds[0::2], bounds[1::2] = body[moves], code_end[moves]
    bad = np.add.reduceat(bad_byte, bounds, dtype=np.int32)[0::2] > 0
    move[moves[bad & (code_end[moves] > body[moves])]] = False
    # Words: a letter and the number right after it, read from fixed-width windows.
    letters = np.flatnonzero(word[:size])
    line = np.searchsorted(start, letters, side="right") - 1
    mine = move[line] & (letters >= body[line]) & (letters < code_end[line])
    letters, line = letters[mine], line[mine]
    # A full window (too wide) reads as 0: refused.
    length = np.argmin(np.lib.stride_tricks.sliding_window_view(number, WIDTH + 1)[letters + 1], axis=1)
    windows = np.lib.stride_tricks.sliding_window_view(padded, WIDTH + 1)  # windows[WIDTH + i] starts at a[i]
    # Right-aligned, the WIDTH bytes that end with the number's last: column c holds the digit of place
    # 10 ** (WIDTH - 1 - c), but for the dot.
    digits = windows[letters + 1 + length, :WIDTH] - np.uint8(_ZERO)
    inside = np.take(_INSIDE, length, axis=0)  # take: several times faster than comparing or indexing
    is_digit = (digits <= 9) & inside
    is_dot = (digits == np.uint8((_DOT - _ZERO) % 256)) & inside
    signs = ((digits == np.uint8((_MINUS - _ZERO) % 256)) | (digits == np.uint8((_PLUS - _ZERO) % 256))) & inside
    first = np.minimum(WIDTH - length, WIDTH - 1)
    rows = np.arange(len(letters))
    signed = signs[rows, first] & (length > 0)
    good = ((_row_count(is_digit) >= 1) & (_row_count(is_dot) <= 1) & (_row_count(signs) == signed))
    column = _COLUMN[a[letters]]
    seen = np.bincount(line * len(WORDS) + column, minlength=len(start) * len(WORDS))
    move &= ~np.any(seen.reshape(-1, len(WORDS)) > 1, axis=1)
    move[line[~good]] = False
    # The digits at their places: the mantissa, an exact integer below 2**53 whatever the order of the sum.
    dot_column = np.argmax(is_dot, axis=1)
    has_dot = is_dot[rows, dot_column]
    dot_column = np.where(has_dot & good, dot_column, WIDTH)
    mantissa = np.einsum("ij,ij->i", digits * is_digit, np.take(_PLACES, dot_column, axis=0))  # einsum: no BLAS
    value = mantissa / _POW10[np.where(dot_column < WIDTH, WIDTH - 1 - dot_column, 0)]
    values[line, column] = np.where(signed & (digits[rows, first] == np.uint8((_MINUS - _ZERO) % 256)), -value, value)
    kind[move] = MOVE
    values[~move] = np.nan
    return FastLines(kind, start, end, values)
