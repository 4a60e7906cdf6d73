"""A USB-CAN adapter that speaks SLCAN (Lawicel ASCII, as CANable adapters do) on a pty, bridged to a python-can
virtual bus. A virtual bus exists inside one process only: this is how a simulated bus in the simulator process
is reached from tetherd's transports in another one, exactly as a CANable on /dev/ttyACM0 is
(``interface = "slcan"``, ``channel`` = the pty's path).

The adapter answers every command it takes with CR and one it refuses with BEL, as CANable firmware does (frames
included); ``V`` and ``N`` answer a version and a serial number. Frames pass only while the channel is open at
the bus's bitrate: at another bitrate nothing on the bus decodes, as on a real bus. SLCAN carries no error frames,
so a frame the bus garbles never reaches the host: it is lost. What the host does not read in time is kept, in
whole lines, up to ``HOST_BUFFER_BYTES``; past that new frames are dropped whole, as an adapter's full FIFO does.
"""

from __future__ import annotations

import asyncio
import logging
import os
import shutil
import string
import tempfile
import time
from pathlib import Path

import can

from tether.daemon.sim.pty import PtyPort

log = logging.getLogger(__name__)

#: The ``S`` command's bitrate codes (Lawicel), as python-can's slcan interface sends them.
BITRATES = {"0": 10_000, "1": 20_000, "2": 50_000, "3": 100_000, "4": 125_000, "5": 250_000, "6": 500_000,
            "7": 750_000, "8": 1_000_000, "9": 83_300}
OK, REFUSED = b"\r", b"\a"
VERSION, SERIAL_NUMBER = b"V1010\r", b"NTSIM\r"
#: The longest classic command is an extended data frame: T, 8 id digits, the length, 16 data digits.
MAX_LINE = 26
#: Lines to the host that wait for it to read: about 1 s of a 9-node bus's cyclic frames.
HOST_BUFFER_BYTES = 24_000
_HEX = frozenset(string.hexdigits)


def encode_frame(msg: can.Message) -> bytes:
    """The line an adapter sends the host for a frame it received from the bus."""
    kind = "r" if msg.is_remote_frame else "t"
    if msg.is_extended_id:
        kind, ident = kind.upper(), f"{msg.arbitration_id:08X}"
    else:
        ident = f"{msg.arbitration_id:03X}"
    data = "" if msg.is_remote_frame else bytes(msg.data).hex().upper()
    return f"{kind}{ident}{msg.dlc}{data}\r".encode("ascii")


def decode_frame(line: str) -> can.Message:
    """The frame a ``t``/``T``/``r``/``R`` command asks the adapter to send; ValueError names what is wrong."""
    extended, remote = line[0] in "TR", line[0] in "rR"
    width = 8 if extended else 3
    head, length, data = line[1:1 + width], line[1 + width:2 + width], line[2 + width:]
    if len(head) != width or not _HEX.issuperset(head):
        raise ValueError(f"{line!r}: the id is {width} hex digits")
    ident = int(head, 16)
    if ident > (0x1FFFFFFF if extended else 0x7FF):
        raise ValueError(f"{line!r}: id 0x{ident:X} is out of range")
    if len(length) != 1 or length not in "012345678":
        raise ValueError(f"{line!r}: the length is one digit 0..8")
    dlc = int(length)
    if remote:
        if data:
            raise ValueError(f"{line!r}: a remote frame carries no data")
        return can.Message(arbitration_id=ident, is_extended_id=extended, is_remote_frame=True, dlc=dlc)
    if len(data) != 2 * dlc or not _HEX.issuperset(data):
        raise ValueError(f"{line!r}: {dlc} data bytes are {2 * dlc} hex digits")
    return can.Message(arbitration_id=ident, is_extended_id=extended, data=bytes.fromhex(data))


class SlcanAdapter:
    """The adapter's command interpreter, without I/O: bytes from the host in, frames for the bus and the reply
    bytes out; frames from the bus in, the line for the host out."""

    def __init__(self, bus_bitrate: int) -> None:
        self.bus_bitrate = bus_bitrate
        self.bitrate: int | None = None
        self.mode = "closed"  # closed, open (sends and receives) or listen (receives only)
        self.line = bytearray()

    @property
    def passing(self) -> bool:
        """Whether frames pass between the host and the bus: the channel open at the bus's bitrate."""
        return self.mode != "closed" and self.bitrate == self.bus_bitrate

    def from_host(self, data: bytes, stamp: float) -> tuple[list[can.Message], bytes]:
        self.line += data
        *commands, rest = self.line.split(b"\r")
        self.line = rest
        replies = bytearray()
        if len(self.line) > MAX_LINE:  # no command is this long: noise on the line
            self.line.clear()
            replies += REFUSED
        frames: list[can.Message] = []
        for command in commands:
            reply, frame = self._command(command)
            replies += reply
            if frame is not None and self.passing:
                frame.timestamp = stamp
                frames.append(frame)
        return frames, bytes(replies)

    def _command(self, raw: bytes | bytearray) -> tuple[bytes, can.Message | None]:
        try:
            text = raw.decode("ascii")
        except UnicodeDecodeError:
            return REFUSED, None
        if not text:
            return OK, None
        head = text[0]
        if head in "tTrR":
            if self.mode != "open":
                return REFUSED, None
            try:
                return OK, decode_frame(text)
            except ValueError:
                return REFUSED, None
        if text in ("O", "L"):
            if self.bitrate is None:
                return REFUSED, None  # no bitrate set yet: the channel cannot open
            self.mode = "open" if text == "O" else "listen"
            return OK, None
        if text == "C":
            self.mode = "closed"
            return OK, None
        if head == "S" and len(text) == 2 and text[1] in BITRATES and self.mode == "closed":
            self.bitrate = BITRATES[text[1]]
            return OK, None
        if text == "V":
            return VERSION, None
        if text == "N":
            return SERIAL_NUMBER, None
        return REFUSED, None  # CAN FD, bit timing registers, time stamps, filters: not this adapter

    def to_host(self, msg: can.Message) -> bytes | None:
        if not self.passing or msg.is_error_frame or msg.is_fd:
            return None
        return encode_frame(msg)


class SlcanBridge:
    """The adapter on a pty (a stable symlink to it, as udev's /dev/serial/by-id links are), on the python-can
    virtual bus ``channel`` of this process."""

    def __init__(self, channel: str, bitrate: int) -> None:
        self.channel = channel
        self.adapter = SlcanAdapter(bitrate)
        self.folder = Path(tempfile.mkdtemp(prefix="tether-can-"))
        self.port = PtyPort(self._from_host, str(self.folder / "ttyCAN"))
        self.bus: can.BusABC | None = None
        self._notifier: can.Notifier | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self.pending = bytearray()  # lines for the host the pty has not taken yet
        self._waiting = False  # for the pty to take more
        self.frames_to_host = 0  # frames from the bus handed to the host
        self.frames_dropped = 0  # and those lost because it did not read them in time

    async def start(self) -> str:
        """Serve the adapter; returns the path the host opens."""
        self._loop = asyncio.get_running_loop()
        self.bus = can.Bus(interface="virtual", channel=self.channel)
        self.port.open()
        self._notifier = can.Notifier(self.bus, [self._from_bus], timeout=0.05, loop=self._loop)
        log.info("SLCAN adapter for virtual CAN channel %s on %s", self.channel, self.port.path)
        return self.port.path

    async def stop(self) -> None:
        if self.frames_dropped:
            log.warning("SLCAN adapter on %s: %d frames for the host were lost: it did not read them in time",
                        self.port.path, self.frames_dropped)
        if self._notifier is not None:  # a bridge is started and stopped once
            self._notifier.stop(timeout=0.2)
        if self.bus is not None:
            self.bus.shutdown()
        if self._waiting and self._loop is not None and self.port.master is not None:
            self._loop.remove_writer(self.port.master)
        self.port.close()
        shutil.rmtree(self.folder, ignore_errors=True)

    def _from_host(self, data: bytes) -> None:
        frames, reply = self.adapter.from_host(data, time.time())
        for frame in frames:
            assert self.bus is not None  # the pty is read only while the bridge runs
            self.bus.send(frame)
        self._to_host(reply)

    def _from_bus(self, msg: can.Message) -> None:
        line = self.adapter.to_host(msg)
        if line is None:
            return
        if len(self.pending) + len(line) > HOST_BUFFER_BYTES:
            self.frames_dropped += 1
            return
        self.frames_to_host += 1
        self._to_host(line)

    def _to_host(self, data: bytes) -> None:
        self.pending += data
        self._write_pending()

    def _write_pending(self) -> None:
        """Write what the pty takes; the rest waits, in order, until it takes more."""
        master = self.port.master
        if master is None or self._loop is None:
            self.pending.clear()
            return
        try:
            written = os.write(master, self.pending) if self.pending else 0
        except (BlockingIOError, InterruptedError):
            written = 0
        except OSError:  # the pty is gone: what the adapter sends is lost
            written = len(self.pending)
        del self.pending[:written]
        if bool(self.pending) != self._waiting:
            self._waiting = bool(self.pending)
            if self._waiting:
                self._loop.add_writer(master, self._write_pending)
            else:
                self._loop.remove_writer(master)
