"""ODrive CAN test helpers: a transport and its node simulator on one virtual bus, and a probe on the same bus
that records every frame and decodes it with cantools and the vendor's DBC (the independent oracle). The transport
runs either on python-can's virtual bus or on a stand-in for socketcan's raw socket (``RawSocketBus``)."""

from __future__ import annotations

import asyncio
import re
import socket
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from dataclasses import dataclass
from typing import Any

import can
import cantools
from can.interfaces.socketcan.socketcan import dissect_can_frame

from tests.shared import DEVICES_MD, ODRIVE_DBC
from tether.daemon.settings import LinearAxis
from tether.daemon.sim.odrive_can import OdriveCanSimulator
from tether.daemon.transports.base import AxisBinding
from tether.daemon.transports.odrive_can import OdriveCanOptions, OdriveCanTransport

DBC = cantools.database.load_file(str(ODRIVE_DBC))


def documented_empty_commands() -> dict[int, str]:
    """Command id -> name of the commands that devices.md's CAN Simple table (the firmware's documented layout)
    gives an empty payload."""
    rows = re.findall(r"^\| (0x[0-9A-Fa-f]+) \| (\w+) \| empty\b", DEVICES_MD.read_text(encoding="utf-8"), re.M)
    return {int(ident, 16): name for ident, name in rows}


#: The commands the vendor's DBC leaves out (Estop, Clear_Errors): checked against devices.md, 0 data bytes.
NOT_IN_DBC = {ident: name for ident, name in documented_empty_commands().items()
              if ident not in {m.frame_id for m in DBC.messages}}


def strict_decode(message: cantools.database.Message, data: bytes) -> dict[str, Any]:
    """The DBC's decoding of exactly ``message.length`` bytes: a payload shorter or longer than the vendor's
    database says is an error, never padded or cut."""
    return dict(message.decode(data, decode_choices=False, allow_truncated=False, allow_excess=False))
TURNS_PER_MM = 1 / 188.5
HOME_MM = 1000.0


def cable_axes(nodes: list[int]) -> list[AxisBinding]:
    return [AxisBinding(f"cable{i + 1}", node,
                        LinearAxis(min_mm=0.0, max_mm=5000.0, home_mm=HOME_MM, max_speed_mm_s=400.0,
                                   max_accel_mm_s2=3000.0, turns_per_mm=TURNS_PER_MM, turns_at_zero=-2.0))
            for i, node in enumerate(nodes)]


@dataclass
class Decoded:
    node: int
    name: str  # the DBC's message name
    signals: dict[str, Any]
    remote: bool


class Probe(can.Listener):
    """Every frame seen on the bus, decoded with the vendor's DBC (id masked with 0x1F, as the DBC notice says);
    a frame whose length is not the DBC's (or devices.md's for the two it leaves out) fails the test."""

    def __init__(self) -> None:
        self.frames: list[can.Message] = []

    def on_message_received(self, msg: can.Message) -> None:
        self.frames.append(msg)

    def decoded(self, name: str | None = None) -> list[Decoded]:
        out = []
        for msg in self.frames:
            if msg.is_error_frame:
                continue
            cmd = msg.arbitration_id & 0x1F
            if cmd in NOT_IN_DBC:
                found, signals = NOT_IN_DBC[cmd], {}
                assert msg.dlc == 0 and not msg.is_remote_frame, f"{found} is empty (devices.md), not {msg}"
            else:
                message = DBC.get_message_by_frame_id(cmd)
                found = message.name
                assert msg.dlc == message.length, f"{found} is {message.length} bytes in the DBC, not {msg}"
                signals = {} if msg.is_remote_frame else strict_decode(message, bytes(msg.data))
            if name is None or found == name:
                out.append(Decoded(msg.arbitration_id >> 5, found, signals, msg.is_remote_frame))
        return out


class RawSocketBus(can.BusABC):
    """python-can's socketcan bus as the transport sees it, on a host without AF_CAN (no vcan here): ``socket`` is
    one end of a datagram socket pair, as ``SocketcanBus.socket`` is the raw CAN socket. What is written to it is
    read back on the event loop as the kernel's struct can_frame (python-can's own ``dissect_can_frame``) and put on
    the virtual channel, where the node simulator and the probe are; frames sent as messages and the frames
    received go over the virtual bus."""

    def __init__(self, channel: str) -> None:
        super().__init__(channel=channel)
        self.virtual = can.Bus(interface="virtual", channel=channel)
        self.socket, self.peer = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.peer.setblocking(False)
        self.written = 0  # frames written to the socket and forwarded
        self._loop = asyncio.get_running_loop()
        self.resume()

    def pause(self) -> None:
        """Stop reading the socket, as a controller whose transmit queue is full stops taking frames."""
        self._loop.remove_reader(self.peer.fileno())

    def resume(self) -> None:
        self._loop.add_reader(self.peer.fileno(), self._forward)

    def _forward(self) -> None:
        while True:
            try:
                frame = self.peer.recv(64)
            except BlockingIOError:
                return
            ident, length, _, data = dissect_can_frame(frame)
            assert len(frame) == 16 and ident <= 0x7FF, f"not a standard struct can_frame: {frame.hex(' ')}"
            self.virtual.send(can.Message(arbitration_id=ident, data=data, dlc=length, is_extended_id=False))
            self.written += 1

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.virtual.send(msg, timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.virtual.recv(timeout), True

    def shutdown(self) -> None:
        self.pause()
        self.socket.close()
        self.peer.close()
        self.virtual.shutdown()
        super().shutdown()


class RawSocketTransport(OdriveCanTransport):
    """The transport on a RawSocketBus: its socketcan path."""

    def _open_bus(self) -> can.BusABC:
        return RawSocketBus(self.opts.channel)


@dataclass
class Rig:
    transport: OdriveCanTransport
    simulator: OdriveCanSimulator
    probe: Probe
    bus: can.BusABC  # the probe's own bus: a test may send frames as another node would

    async def settle(self, seconds: float) -> None:
        await asyncio.sleep(seconds)


@asynccontextmanager
async def rig(nodes: list[int] | None = None, open_transport: bool = True, raw_socket: bool = False,
              **options: Any) -> AsyncIterator[Rig]:
    """``raw_socket``: the transport on the socketcan stand-in (RawSocketBus) instead of the virtual bus."""
    axes = cable_axes(nodes if nodes is not None else [0, 1, 2])
    simulator = OdriveCanSimulator("winches", OdriveCanOptions(**options), axes)
    sim_options = await simulator.start()
    bus = can.Bus(interface="virtual", channel=simulator.channel)
    probe = Probe()
    notifier = can.Notifier(bus, [probe], timeout=0.05, loop=asyncio.get_running_loop())
    transport = (RawSocketTransport if raw_socket else OdriveCanTransport)("winches", sim_options, axes)
    try:
        if open_transport:
            await transport.open()
        yield Rig(transport, simulator, probe, bus)
    finally:
        await transport.close()
        notifier.stop(timeout=0.2)
        bus.shutdown()
        await simulator.stop()
