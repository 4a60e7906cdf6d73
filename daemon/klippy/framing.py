"""The API server's framing: each message is one JSON object followed by byte 0x03 (ETX)."""

from __future__ import annotations

import json
from typing import Any

ETX = b"\x03"


class FrameError(ValueError):
    """A frame that is not one JSON object, or is longer than the limit."""


def encode(message: dict[str, Any]) -> bytes:
    """One message as its JSON text and the terminator. JSON text never holds a raw 0x03 (control characters
    are escaped), so the terminator cannot occur inside a message."""
    return json.dumps(message, separators=(",", ":"), allow_nan=False).encode() + ETX


def _no_constants(name: str) -> float:
    raise FrameError(f"{name} is not a JSON number")


def decode(frame: bytes) -> dict[str, Any]:
    """One frame (without its terminator) as a dict; FrameError says what is wrong with it."""
    try:
        value = json.loads(frame, parse_constant=_no_constants)
    except UnicodeDecodeError as exc:
        raise FrameError(f"not UTF-8 text at byte {exc.start}") from None
    except json.JSONDecodeError as exc:
        raise FrameError(f"not JSON: {exc.msg} at character {exc.pos}") from None
    if not isinstance(value, dict):
        raise FrameError(f"a request must be a JSON object, not {type(value).__name__}")
    return value


class Splitter:
    """Bytes as they arrive in, whole frames out. A frame longer than ``max_frame_bytes`` is an error (the
    connection is then closed: its end cannot be found without reading all of it)."""

    def __init__(self, max_frame_bytes: int) -> None:
        self.max_frame_bytes = max_frame_bytes
        self._buffer = bytearray()

    def feed(self, data: bytes) -> list[bytes]:
        self._buffer += data
        *frames, rest = bytes(self._buffer).split(ETX)
        self._buffer = bytearray(rest)
        if len(rest) > self.max_frame_bytes or any(len(f) > self.max_frame_bytes for f in frames):
            raise FrameError(f"a frame is over {self.max_frame_bytes} bytes")
        return [f for f in frames if f.strip()]

