"""Reaching tetherd: where its socket is, what can go wrong on a connection, and one blocking call.

``call`` makes one request on a fresh connection and returns its result: what a command that makes one call and
exits needs (``tetherctl status``), without the cost of loading asyncio. The asyncio client
(tether.protocol.client) shares the rest.
"""

from __future__ import annotations

import os
import socket
import time
from typing import Any

from tether.protocol.errors import RpcError
from tether.protocol.framing import DEFAULT_MAX_FRAME_BYTES, decode, encode

SYSTEM_SOCKET = "/run/tether/tether.sock"


def default_socket_path() -> str:
    """The socket to use when none is given: $TETHER_SOCKET, else the system or the per-user socket."""
    if env := os.environ.get("TETHER_SOCKET"):
        return env
    # root talks to the system service; a user's own `tetherd --sim` listens in their runtime directory.
    if os.geteuid() == 0:
        return SYSTEM_SOCKET
    if runtime := os.environ.get("XDG_RUNTIME_DIR"):
        return os.path.join(runtime, "tether.sock")
    return SYSTEM_SOCKET


def client_socket_path() -> str:
    """The socket a client connects to when none is given: as ``default_socket_path``, except that a user whose
    own daemon is not running (no socket in their runtime folder) reaches the system service."""
    path = default_socket_path()
    if os.environ.get("TETHER_SOCKET") or os.path.exists(path):
        return path
    return SYSTEM_SOCKET


class ConnectError(Exception):
    """The daemon's socket could not be reached."""

    def __init__(self, path: str, cause: OSError) -> None:
        self.path = path
        super().__init__(
            f"cannot connect to tetherd at {path}: {cause.strerror or cause}\n"
            "is the daemon running? start it with `tetherd --sim --config FILE` or `systemctl start tetherd`,\n"
            "or give its socket with --socket PATH or TETHER_SOCKET"
        )


class ConnectionLost(Exception):
    """The connection ended before the reply (or the subscription's end) arrived."""


class ProtocolError(Exception):
    """The daemon sent a reply that does not match the protocol."""


def reply_result(message: dict[str, Any]) -> dict[str, Any]:
    """The result of a reply; an error reply raises its RpcError, a malformed one ProtocolError."""
    if "error" in message:
        match message["error"]:
            case {"code": int(code), "message": str(text)} as error:
                raise RpcError(code, text, error.get("data"))
        raise ProtocolError(f"malformed error reply: {message['error']!r:.200}")
    result = message.get("result")
    if not isinstance(result, dict):
        raise ProtocolError(f"result of call {message.get('id')} is not an object: {result!r:.200}")
    return result


def call(path: str, method: str, params: dict[str, Any], *, timeout: float,
         max_frame_bytes: int = DEFAULT_MAX_FRAME_BYTES) -> dict[str, Any]:
    """The result of one call of ``method`` on a fresh, blocking connection; raises ConnectError, RpcError,
    ProtocolError, ConnectionLost, or TimeoutError when ``timeout`` seconds pass in all."""
    deadline = time.monotonic() + timeout
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
        sock.settimeout(timeout)
        try:
            sock.connect(path)
        except TimeoutError:
            raise TimeoutError(f"tetherd at {path} did not accept the connection within {timeout:g} s") from None
        except OSError as exc:
            raise ConnectError(path, exc) from exc
        try:
            sock.sendall(encode({"jsonrpc": "2.0", "id": 1, "method": method, "params": params}))
            return reply_result(_reply(sock, path, deadline, max_frame_bytes))
        except TimeoutError:
            raise TimeoutError(f"tetherd did not answer {method} within {timeout:g} s") from None
        except OSError as exc:
            raise ConnectionLost(f"connection to tetherd at {path} lost: {exc}") from exc


def _reply(sock: socket.socket, path: str, deadline: float, limit: int) -> dict[str, Any]:
    """The reply to request 1, read line by line (anything else on the connection is nobody's and skipped)."""
    buffer = bytearray()
    scanned = 0  # bytes of the buffer known to hold no newline
    while True:
        end = buffer.find(b"\n", scanned)
        if end < 0:
            if len(buffer) > limit:
                raise ConnectionLost(f"tetherd sent a message over the client's {limit}-byte limit")
            scanned = len(buffer)
            sock.settimeout(max(deadline - time.monotonic(), 1e-3))
            chunk = sock.recv(1 << 16)
            if not chunk:
                raise ConnectionLost(f"tetherd closed the connection at {path}")
            buffer += chunk
            continue
        line = bytes(buffer[:end])
        del buffer[:end + 1]
        scanned = 0
        if not line.strip():
            continue
        try:
            message = decode(line)
        except RpcError as exc:
            raise ConnectionLost(f"tetherd sent a malformed message: {exc.message}") from None
        if isinstance(message, dict) and message.get("id") == 1 and "method" not in message:
            return message
