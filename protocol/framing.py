"""NDJSON framing: one JSON object per line, with a size limit that yields an error, never a crash."""

from __future__ import annotations

import json
from typing import TYPE_CHECKING, Any

from tether.protocol.errors import ErrorCode, RpcError

if TYPE_CHECKING:
    import asyncio

DEFAULT_MAX_FRAME_BYTES = 1 << 20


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


def encode(message: dict[str, Any]) -> bytes:
    return json.dumps(message, separators=(",", ":"), allow_nan=False).encode() + b"\n"


def _reject_constant(name: str) -> Any:
    raise ValueError(f"{name} is not JSON")


def decode(frame: bytes) -> Any:
    try:
        return json.loads(frame, parse_constant=_reject_constant)
    except (UnicodeDecodeError, ValueError) as exc:  # JSONDecodeError is a ValueError
        raise RpcError(ErrorCode.PARSE_ERROR, f"not valid JSON: {exc}") from None
    except RecursionError:
        raise RpcError(ErrorCode.PARSE_ERROR, "not valid JSON: nested too deeply") from None
