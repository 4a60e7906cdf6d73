"""ODrive CAN test helpers: a transport and its node simulator on one virtual bus, and a probe on the same bus
that records every frame and decodes it with cantools and the vendor's DBC (the independent oracle)."""

from __future__ import annotations

import asyncio
import re
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from dataclasses import dataclass
from typing import Any

import can
import cantools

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


@dataclass
class Rig:
    transport: OdriveCanTransport
    simulator: OdriveCanSimulator
    probe: Probe
    bus: can.BusABC  # the probe's own bus: a test may send frames as another node would

    async def settle(self, seconds: float) -> None:
        await asyncio.sleep(seconds)


@asynccontextmanager
async def rig(nodes: list[int] | None = None, open_transport: bool = True, **options: Any) -> AsyncIterator[Rig]:
    axes = cable_axes(nodes if nodes is not None else [0, 1, 2])
    simulator = OdriveCanSimulator("winches", OdriveCanOptions(**options), axes)
    sim_options = await simulator.start()
    bus = can.Bus(interface="virtual", channel=simulator.channel)
    probe = Probe()
    notifier = can.Notifier(bus, [probe], timeout=0.05, loop=asyncio.get_running_loop())
    transport = OdriveCanTransport("winches", sim_options, axes)
    try:
        if open_transport:
            await transport.open()
        yield Rig(transport, simulator, probe, bus)
    finally:
        await transport.close()
        notifier.stop(timeout=0.2)
        bus.shutdown()
        await simulator.stop()
