"""Messages between tetherd's processes: length-prefixed pickles over a Unix stream socket.

Both ends are tether's own processes (tetherd and the core it spawned), so pickle is safe here; nothing that a
client sends ever travels this way unvalidated. Writes never block: they go into the asyncio transport's buffer,
and a sender that must not let a slow reader grow it (the core's snapshots) checks ``backlog`` first.
"""

from __future__ import annotations

import asyncio
import pickle
import socket
import struct
from typing import Any

_HEADER = struct.Struct("!I")
#: A message larger than this is a bug (a job's text travels by path, not inline, above this size).
MAX_MESSAGE_BYTES = 256 * 1024 * 1024


class ChannelClosed(Exception):
    """The process at the other end went away."""


def receive_before_loop(sock: socket.socket) -> Any:
    """The first message, read on the blocking socket before any event loop runs (the core's settings choose
    its event loop); the channel made over ``sock`` afterwards reads on from the next message."""
    def exactly(size: int) -> bytes:
        data = sock.recv(size, socket.MSG_WAITALL)
        if len(data) < size:
            raise ChannelClosed("the other process closed the channel")
        return data

    (size,) = _HEADER.unpack(exactly(_HEADER.size))
    if size > MAX_MESSAGE_BYTES:
        raise ChannelClosed(f"a message of {size} bytes is over the channel's limit")
    return pickle.loads(exactly(size))


class Channel:
    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self._reader = reader
        self._writer = writer

    @classmethod
    async def over(cls, sock: socket.socket) -> Channel:
        reader, writer = await asyncio.open_unix_connection(sock=sock, limit=2**20)
        return cls(reader, writer)

    def send(self, message: Any) -> None:
        data = pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL)
        if self._writer.is_closing():
            raise ChannelClosed("the channel is closed")
        self._writer.write(_HEADER.pack(len(data)) + data)

    @property
    def backlog(self) -> int:
        """Bytes written but not yet taken by the other end's socket."""
        transport = self._writer.transport
        return transport.get_write_buffer_size() if not transport.is_closing() else 0

    async def receive(self) -> Any:
        try:
            (size,) = _HEADER.unpack(await self._reader.readexactly(_HEADER.size))
            if size > MAX_MESSAGE_BYTES:
                raise ChannelClosed(f"a message of {size} bytes is over the channel's limit")
            return pickle.loads(await self._reader.readexactly(size))
        except (asyncio.IncompleteReadError, ConnectionError) as exc:
            raise ChannelClosed("the other process closed the channel") from exc

    async def drain(self) -> None:
        await self._writer.drain()

    def close(self) -> None:
        self._writer.close()
