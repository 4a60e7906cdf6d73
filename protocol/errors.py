"""JSON-RPC 2.0 error codes: the standard ones and tether's own (-32000 .. -32099, the server range)."""

from __future__ import annotations

from enum import IntEnum
from typing import Any


class ErrorCode(IntEnum):
    PARSE_ERROR = -32700
    INVALID_REQUEST = -32600
    METHOD_NOT_FOUND = -32601
    INVALID_PARAMS = -32602
    INTERNAL_ERROR = -32603
    ILLEGAL_TRANSITION = -32001
    BUSY = -32002
    FAULT = -32003
    NOT_FOUND = -32004
    FORBIDDEN = -32005
    INVALID_SETTINGS = -32006
    JOB_ERROR = -32007


class RpcError(Exception):
    """An error reply: raised by handlers, serialised by the server, re-raised by the client."""

    def __init__(self, code: int, message: str, data: Any = None) -> None:
        super().__init__(message)
        self.code = code
        self.message = message
        self.data = data

    def to_json(self) -> dict[str, Any]:
        error: dict[str, Any] = {"code": int(self.code), "message": self.message}
        if self.data is not None:
            error["data"] = self.data
        return error

    def __str__(self) -> str:
        try:
            name = ErrorCode(self.code).name.lower().replace("_", " ")
        except ValueError:
            name = f"error {self.code}"
        return f"{name}: {self.message}"
