"""Servo serial on the wire: encode-and-send cost per tick for the spider's 12 servos, per protocol, against a
1 kHz tick; bytes per tick beside the minimal payload; and a peer building the same packet in the same run
(the Dynamixel SDK's GroupSyncWrite where installed, else a plain bytes build).

``rows()`` returns the figures for bench/wire.py; ``python -m bench.wire_servo`` prints them.
"""

from __future__ import annotations

import os
import struct
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bench.common import percentiles
from tether.daemon.settings import load_settings
from tether.daemon.transports.base import bound_axes
from tether.daemon.transports.servo import maestro
from tether.daemon.transports.servo.options import ServoSerialOptions
from tether.daemon.transports.servo_serial import ServoSerialTransport, wire_budget

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
TICKS = 4000
#: The positions alone at each protocol's own width: a pulse needs 2 bytes, a Goal Position register is 4.
PAYLOAD_BYTES = {"ssc32": 2, "maestro": 2, "dynamixel": 4}


@dataclass(frozen=True)
class Row:
    protocol: str
    bytes_per_tick: int
    payload_bytes: int
    tether_p50_us: float
    tether_p99_us: float
    peer: str
    peer_p50_us: float
    max_rate_hz: float
    baud: int

    @property
    def share_of_1khz(self) -> float:
        return self.tether_p50_us / 1000.0

    @property
    def ratio(self) -> float:
        return self.tether_p50_us / self.peer_p50_us


class Drain:
    """A pty whose far end a thread reads and throws away, so that writes cost what a serial write costs."""

    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.thread = threading.Thread(target=self._drain, daemon=True)
        self.thread.start()

    def _drain(self) -> None:
        try:
            while os.read(self.master, 1 << 16):
                pass
        except OSError:
            pass

    def close(self) -> None:
        os.close(self.slave)
        os.close(self.master)


def _time(step: Callable[[int], None], ticks: int) -> np.ndarray:
    samples = np.empty(ticks, dtype=np.int64)
    for k in range(ticks):
        start = time.perf_counter_ns()
        step(k)
        samples[k] = time.perf_counter_ns() - start
    return samples


def _peer(protocol: str, transport: ServoSerialTransport, fd: int) -> tuple[str, Callable[[np.ndarray], None]]:
    """The same packet from the same angles, built by someone else."""
    m = transport.map
    addresses = [c.address for c in m.channels]
    neutral, gain = m.neutral.tolist(), m.gain.tolist()
    if protocol == "dynamixel":
        try:
            import dynamixel_sdk as sdk
        except ImportError:
            pass
        else:
            class Port:  # the SDK's PortHandler, writing to the drained pty
                is_using = False

                def clearPort(self) -> None:  # the SDK's method names
                    pass

                def writePort(self, packet: list[int]) -> int:
                    return os.write(fd, bytes(packet))

            port = Port()
            group = sdk.GroupSyncWrite(port, sdk.PacketHandler(2.0), 116, 4)
            for a in addresses:
                group.addParam(a, [0, 0, 0, 0])

            def sdk_step(angles: np.ndarray) -> None:
                for a, n, g, x in zip(addresses, neutral, gain, angles.tolist(), strict=True):
                    group.changeParam(a, list(struct.pack("<i", round(n + g * x))))
                group.txPacket()
                port.is_using = False

            return "Dynamixel SDK GroupSyncWrite", sdk_step

    def plain(angles: np.ndarray) -> None:
        values = [round(n + g * x) for n, g, x in zip(neutral, gain, angles.tolist(), strict=True)]
        if protocol == "ssc32":
            data = b"".join(b"#%dP%d" % (a, v) for a, v in zip(addresses, values, strict=True)) + b"T1\r"
        elif protocol == "maestro":
            data = bytes((maestro.SET_MULTIPLE_TARGETS, len(values), addresses[0]))
            data += b"".join(bytes((4 * v & 0x7F, 4 * v >> 7)) for v in values)
            data += bytes((maestro.crc7(data),))
        else:
            from tether.daemon.transports.servo import dynamixel

            data = dynamixel.sync_write(116, 4, {a: struct.pack("<i", v) for a, v in zip(addresses, values,
                                                                                            strict=True)})
        os.write(fd, data)

    return "plain bytes build", plain


def measure(protocol: str, ticks: int = TICKS) -> Row:
    settings = load_settings(EXAMPLES / f"spider-{protocol}.toml")
    axes = [b for _, b in bound_axes(settings.axes, "servos")]
    options = ServoSerialOptions.model_validate(settings.transports["servos"].options)
    transport = ServoSerialTransport("servos", options, axes)
    session = transport.session
    drain = Drain()
    try:
        rng = np.random.default_rng(1)
        angles = rng.uniform(-0.3, 0.3, size=(ticks, len(axes)))
        bytes_per_tick = len(session.command(transport.map.to_device(angles[0]), 0.001))

        def tether_step(k: int) -> None:  # what write() does each tick: map, encode, send
            os.write(drain.slave, session.command(transport.map.to_device(angles[k]), 0.001))

        peer_name, peer = _peer(protocol, transport, drain.slave)
        tether_ns, peer_ns = [], []
        for _ in range(3):  # interleaved, so that both see the same machine load
            tether_ns.append(_time(tether_step, ticks))
            peer_ns.append(_time(lambda k: peer(angles[k]), ticks))
        t50, t99, _ = percentiles(np.concatenate(tether_ns))
        p50, _, _ = percentiles(np.concatenate(peer_ns))
        budget = wire_budget(session, options.root.baud, options.root.poll_hz)
        return Row(protocol, bytes_per_tick, PAYLOAD_BYTES[protocol] * len(axes), t50, t99, peer_name, p50,
                   budget.max_rate_hz, options.root.baud)
    finally:
        drain.close()


def rows(ticks: int = TICKS) -> list[Row]:
    return [measure(protocol, ticks) for protocol in ("ssc32", "maestro", "dynamixel")]


def print_rows(results: list[Row]) -> None:
    print("servo serial, 12 servos  bytes/tick  payload  overhead   p50      p99   of 1 kHz   peer p50  ratio  "
          "max rate (baud)")
    for r in results:
        overhead = r.bytes_per_tick / r.payload_bytes - 1
        print(f"{r.protocol:<24} {r.bytes_per_tick:>10} {r.payload_bytes:>8} {overhead:>8.0%}"
              f" {r.tether_p50_us:>6.1f}us {r.tether_p99_us:>6.1f}us {r.share_of_1khz:>8.1%} {r.peer_p50_us:>8.1f}us"
              f" {r.ratio:>5.2f}x  {r.max_rate_hz:.0f} Hz ({r.baud})   peer: {r.peer}")


def main() -> None:
    print_rows(rows())


if __name__ == "__main__":
    main()
