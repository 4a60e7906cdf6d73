"""NDJSON framing: one JSON text per line, UTF-8, with a size limit that yields an error, never a crash."""

from __future__ import annotations

import codecs
import json
from typing import TYPE_CHECKING, Any

from tether.protocol.errors import ErrorCode, RpcError

if TYPE_CHECKING:
    import asyncio

DEFAULT_MAX_FRAME_BYTES = 1 << 20
#: UTF-32's before UTF-16's: the little-endian UTF-32 mark begins with UTF-16's.
_BOMS = ((codecs.BOM_UTF8, "UTF-8"), (codecs.BOM_UTF32_LE, "UTF-32"), (codecs.BOM_UTF32_BE, "UTF-32"),
         (codecs.BOM_UTF16_LE, "UTF-16"), (codecs.BOM_UTF16_BE, "UTF-16"))


class FrameTooLarge(Exception):
    def __init__(self, limit: int) -> None:
        super().__init__(f"frame exceeds {limit} bytes")
        self.limit = limit


async def read_frame(reader: asyncio.StreamReader, limit: int) -> bytes | None:
    """The next line without its newline; None at end of stream.

    A line over ``limit`` bytes is discarded up to its newline and reported as FrameTooLarge, so the connection
    stays usable. The reader must have been created with a buffer limit of at least ``limit`` + 1.
    """
    import asyncio  # here, not at the top: the blocking client (tetherctl's one-call commands) never loads it

    try:
        line = await reader.readuntil(b"\n")
    except asyncio.IncompleteReadError as exc:
        return exc.partial.rstrip(b"\r") or None
    except asyncio.LimitOverrunError:
        await _discard_line(reader)
        raise FrameTooLarge(limit) from None
    if len(line) - 1 > limit:
        raise FrameTooLarge(limit)
    return line[:-1].rstrip(b"\r")


async def _discard_line(reader: asyncio.StreamReader) -> None:
    import asyncio

    while True:
        try:
            await reader.readuntil(b"\n")
            return
        except asyncio.LimitOverrunError as exc:
            await reader.readexactly(exc.consumed)
        except asyncio.IncompleteReadError:
            return


def encode(message: Any) -> bytes:
    return json.dumps(message, separators=(",", ":"), allow_nan=False).encode() + b"\n"


def _reject_constant(name: str) -> Any:
    raise ValueError(f"{name} is not JSON")


def _not_utf8(why: str) -> RpcError:
    return RpcError(ErrorCode.PARSE_ERROR, f"not valid JSON text: {why}; a frame must be UTF-8 (RFC 8259)")


def decode(frame: bytes) -> Any:
    """The JSON value of one frame. UTF-8 only, as RFC 8259 requires between systems: a byte-order mark, UTF-16
    and UTF-32 (which Python's json would guess and accept) are refused, as is any byte sequence that is not
    UTF-8. A number beyond the float range decodes to an infinity, which the server refuses by field name."""
    for bom, encoding in _BOMS:
        if frame.startswith(bom):
            raise _not_utf8(f"it starts with a {encoding} byte-order mark")
    if b"\x00" in frame:
        raise _not_utf8("it holds NUL bytes (UTF-16 or UTF-32?)")
    try:
        text = frame.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise _not_utf8(f"byte {exc.start} is not UTF-8 ({exc.reason})") from None
    try:
        return json.loads(text, parse_constant=_reject_constant)
    except ValueError as exc:  # JSONDecodeError is a ValueError
        raise RpcError(ErrorCode.PARSE_ERROR, f"not valid JSON: {exc}") from None
    except RecursionError:
        raise RpcError(ErrorCode.PARSE_ERROR, "not valid JSON: nested too deeply") from None
