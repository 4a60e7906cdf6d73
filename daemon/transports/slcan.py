"""The host's side of an SLCAN adapter (a CANable on /dev/ttyACM0, or the simulator process's bridge): python-can's
``slcan`` bus, reading and writing its serial port without waiting.

Reading: python-can reads the port a byte per system call (a select and a read for each byte: about 120 us of CPU
per frame on this machine, 20 times this bus, bench/slcan.py) and hands out one line per wake-up. A 9-node
printer's feedback is 990 frames/s: after a stall of the host, python-can drains the backlog slower than the boards
add to it, the frames get their time stamps as they are read, and a node whose heartbeat is still queued looks
quiet. This bus reads what is waiting in one call and returns the next frame among the lines it holds (the
adapter's replies skipped), so the transport's notifier takes them all at each wake-up.

Writing: python-can writes, then waits for the port to drain, and an adapter that stopped reading (hung, or the
simulator process stopped) makes it wait for ever, spinning. This bus writes what the port takes at once and keeps
the rest, in order, for the next write; once MAX_WAITING_BYTES wait, a send fails (a link fault), as a full
socketcan queue does, and never blocks.
"""

from __future__ import annotations

import os
from typing import Any

import serial
from can import Message
from can.exceptions import CanOperationError, error_check
from can.interfaces.slcan import slcanBus

#: Lines that may wait for the port (about 20 ticks of 9 Set_Input_Pos); past that the adapter takes no frames.
MAX_WAITING_BYTES = 4096


class SlcanBus(slcanBus):
    def __init__(self, channel: str, **kwargs: Any) -> None:
        self._waiting = bytearray()  # python-can's constructor already writes (close, bitrate, open)
        super().__init__(channel, **kwargs)

    def _write(self, string: str) -> None:
        line = string.encode("ascii") + self.LINE_TERMINATOR
        self._push()  # what waited goes first
        if len(self._waiting) + len(line) > MAX_WAITING_BYTES:
            raise CanOperationError(f"the adapter takes nothing: {len(self._waiting)} bytes wait for the port")
        self._waiting += line
        self._push()

    def _push(self) -> None:
        if not self._waiting:
            return
        with error_check("Could not write to serial device"):
            try:
                written = os.write(self.serialPortOrig.fileno(), self._waiting)
            except BlockingIOError:
                written = 0
        del self._waiting[:written]

    def shutdown(self) -> None:
        try:
            super().shutdown()  # tells the adapter to close: fails on one that went away
        finally:
            self.serialPortOrig.close()

    def _take_line(self) -> str | None:
        """The next whole line held: ended by CR (a frame, or "done") or BEL (refused)."""
        buffer: bytearray = self._buffer
        ends = [i for i in (buffer.find(b"\r"), buffer.find(b"\a")) if i >= 0]
        if not ends:
            return None
        end = min(ends) + 1
        line = buffer[:end].decode("ascii")
        del buffer[:end]
        return line

    def _read(self, timeout: float | None) -> str | None:
        port = self.serialPortOrig
        deadline = serial.Timeout(timeout)
        with error_check("Could not read from serial device"):
            while (line := self._take_line()) is None:
                waiting = port.in_waiting
                if waiting:
                    self._buffer += port.read(waiting)
                elif deadline.expired():
                    return None
                else:  # nothing yet: wait for a byte, at most the port's own timeout (1 ms)
                    self._buffer += port.read(1)
            return line

    def _recv_internal(self, timeout: float | None) -> tuple[Message | None, bool]:
        while True:
            msg, filtered = super()._recv_internal(timeout)
            if msg is not None or (b"\r" not in self._buffer and b"\a" not in self._buffer):
                return msg, filtered
