"""Benchmark: what one tick's setpoints cost each transport to encode and send, and what they take on the wire.

    .venv/bin/python -m bench.wire [--ticks N] [--smoke]

Each transport contributes a case (``CASES``): its own encode-and-send per tick for 9 axes, as a share of a
1 kHz tick, beside peers measured in the same run on the same link, tick by tick in turn (so that all see the
same load), and its frames or bytes per tick beside the minimal payload (what the setpoints are worth in bits).

ODrive CAN is measured on both of its paths. socketcan is what a machine runs: the setpoint frames written to the
bus's raw socket. This host has no AF_CAN (no vcan), so the socket is the stand-in of tests/can_util.py, a
datagram socket pair: the same system calls, a frame each, without the kernel's CAN layer behind them; the peer is
cantools encoding the frames and python-can's own ``SocketcanBus.send`` writing them to that socket. The virtual
bus is what ``tetherd --sim`` and the tests run, where python-can deep-copies every frame for every receiver.
``--smoke`` runs every case at a tiny size, in a few seconds, to show the benchmark still works.
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import socket
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass

import can
import cantools
import numpy as np

from bench.common import percentiles
from tests.can_util import RawSocketBus, RawSocketTransport, cable_axes
from tests.shared import ODRIVE_DBC
from tether.daemon.sim.odrive_can import OdriveCanSimulator
from tether.daemon.transports import cansimple as cs
from tether.daemon.transports.odrive_can import OdriveCanOptions, OdriveCanTransport

AXES = 9
TICK_US = 1000.0
#: The issue's target for CAN encode and send, 9 axes: a share of a 1 kHz tick.
TARGET_SHARE = 0.03


@dataclass
class Row:
    name: str
    samples_ns: np.ndarray  # per tick


@dataclass
class Case:
    transport: str
    ours: Row
    peers: list[Row]
    wire: str  # frames or bytes per tick beside the minimal payload


def setpoints(k: int) -> tuple[np.ndarray, np.ndarray]:
    phase = k * 0.001
    return 1800.0 + 100.0 * np.sin(phase + np.arange(AXES)), 100.0 * np.cos(phase + np.arange(AXES))


async def interleaved(ticks: int, steps: dict[str, Callable[[int], None]], between: Callable[[], None]) -> list[Row]:
    """Each step timed once a tick, in turn; ``between`` and the event loop run after each tick, untimed."""
    samples = {name: np.empty(ticks, dtype=np.int64) for name in steps}
    clock = time.perf_counter_ns
    gc.collect()
    gc.disable()
    try:
        for k in range(ticks):
            for name, step in steps.items():
                start = clock()
                step(k)
                samples[name][k] = clock() - start
            between()
            await asyncio.sleep(0)  # the slack after a tick: the flushes scheduled by write() go out here
    finally:
        gc.enable()
    return [Row(name, s) for name, s in samples.items()]


def vendor_encode(message: cantools.database.Message, pos: float, vel: float) -> bytes:
    """The vendor's DBC encoding one Set_Input_Pos (its int16 feed-forward clamped, as the transport does)."""
    data: bytes = message.encode({"Input_Pos": pos, "Vel_FF": max(-32.767, min(32.767, vel)), "Torque_FF": 0.0})
    return data


def python_can_socketcan_send(sock: socket.socket) -> Callable[[can.Message], None]:
    """python-can's own ``SocketcanBus.send`` on ``sock``: its constructor opens an AF_CAN socket, which this host
    lacks, so the bus is made without it and handed the stand-in's socket (all that send() uses)."""
    from can.interfaces.socketcan import SocketcanBus

    bus = SocketcanBus.__new__(SocketcanBus)
    bus.socket, bus.channel = sock, "can0"
    return bus.send


async def can_case(ticks: int, raw_socket: bool) -> Case:
    axes = cable_axes(list(range(AXES)))
    # A loaded host may take a while to bring the 9 simulated nodes up: that is not what is measured here.
    simulator = OdriveCanSimulator("bench", OdriveCanOptions(bitrate=1_000_000, startup_timeout_s=30.0), axes)
    options = await simulator.start()
    transport = (RawSocketTransport if raw_socket else OdriveCanTransport)("bench", options, axes)
    await transport.open()
    bus = transport.bus
    assert bus is not None
    message = cantools.database.load_file(str(ODRIVE_DBC)).get_message_by_name("Set_Input_Pos")
    ids = [cs.can_id(node, cs.Cmd.SET_INPUT_POS) for node in range(AXES)]
    inputs = [setpoints(k) for k in range(ticks)]
    turns = [tuple(x.tolist() for x in transport.turns.to_turns(p, v)) for p, v in inputs]
    prebuilt = [can.Message(arbitration_id=ident, data=bytes(8), is_extended_id=False) for ident in ids]

    def drain() -> None:
        """On the stand-in, the bench reads and drops what was written (as a controller takes its frames)."""

    if isinstance(bus, RawSocketBus):
        bus.pause()  # the nodes are up; from here the frames written are the bench's to drop, untimed
        send = python_can_socketcan_send(bus.socket)
        peer, path = "python-can socketcan send", "socketcan (raw socket stand-in)"

        def drain() -> None:
            try:
                while bus.peer.recv(64):
                    pass
            except BlockingIOError:
                pass
    else:
        send = bus.send
        peer, path = "python-can send", "virtual bus"

    def ours(k: int) -> None:  # the tick's write, then the flush the event loop runs right after it
        transport.write(*inputs[k], 0.001)
        transport._flush()

    def with_cantools(k: int) -> None:  # the vendor database encodes the same frames, python-can sends them
        pos, vel = turns[k]
        for i, ident in enumerate(ids):
            send(can.Message(arbitration_id=ident, data=vendor_encode(message, pos[i], vel[i]), is_extended_id=False))

    def bare_send(k: int) -> None:  # nothing encoded: python-can sending 9 ready frames
        for msg in prebuilt:
            send(msg)

    def in_tick(k: int) -> None:  # what the tick itself pays: pack in place and queue the flush
        transport.write(*inputs[k], 0.001)

    rows = await interleaved(ticks, {"tether encode + send": ours, f"cantools encode + {peer}": with_cantools,
                                     f"{peer} only (9 ready frames)": bare_send, "tether in the tick": in_tick},
                             drain)
    faulted = transport.reason
    if isinstance(bus, RawSocketBus):
        bus.resume()
    await transport.close()
    await simulator.stop()
    if faulted:
        raise RuntimeError(f"the link faulted during the benchmark: {faulted}")
    bits = AXES * cs.SETPOINT_FRAME_BITS
    minimal = AXES * 6  # f32 position and i16 velocity feed-forward per axis
    empty = cs.max_rate_hz(1_000_000, AXES, 0.0)
    busy = cs.max_rate_hz(1_000_000, AXES, AXES * cs.cyclic_frames_per_s(0.1, 0.01))
    wire = (f"{AXES} frames a tick, {AXES * 8} data bytes, {bits} bits at worst ({bits / 8:.0f} bytes) for a "
            f"minimal payload of {minimal} bytes (f32 + i16 per axis): {bits / 8 / minimal:.2f}x; {bits} us of bus "
            f"time at 1 Mbit/s: {empty:.0f} Hz at most on an empty bus, {busy:.0f} Hz beside the default feedback")
    return Case(f"odrive_can, {path}", rows[0], rows[1:], wire)


async def socketcan(ticks: int) -> Case:
    return await can_case(ticks, raw_socket=True)


async def virtual(ticks: int) -> Case:
    return await can_case(ticks, raw_socket=False)


#: case -> its builder. Other transports add theirs here.
CASES: dict[str, Callable[[int], Awaitable[Case]]] = {"odrive_can socketcan": socketcan,
                                                      "odrive_can virtual": virtual}


async def main(ticks: int) -> None:
    print(f"{'case (9 axes, per tick)':<50}{'p50':>10}{'p99':>10}{'p50 of 1 kHz':>14}{'vs ours':>9}")
    for build in CASES.values():
        case = await build(ticks)
        base = percentiles(case.ours.samples_ns)[0]
        print(f"[{case.transport}]")
        for row in (case.ours, *case.peers):
            p50, p99, _ = percentiles(row.samples_ns)
            print(f"  {row.name:<48}{p50:>8.1f}us{p99:>8.1f}us{p50 / TICK_US:>14.1%}{p50 / base:>8.2f}x")
        verdict = "within" if base / TICK_US <= TARGET_SHARE else "over"
        print(f"  tether encode + send: {base / TICK_US:.1%} of a 1 kHz tick, {verdict} the {TARGET_SHARE:.0%} target")
        print(f"  wire: {case.wire}")


def every_transport(ticks: int, smoke: bool) -> None:
    """ODrive CAN here; the Arduino relay and servo serial cases live beside it (bench/wire_relay.py,
    bench/wire_servo.py) and print in the same run."""
    from bench import wire_relay, wire_servo

    asyncio.run(main(ticks))
    print("[arduino_uart]")
    print(wire_relay.report(wire_relay.measure(300 if smoke else 20000)))
    print("[servo_serial]")
    wire_servo.print_rows(wire_servo.rows(100 if smoke else wire_servo.TICKS))


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ticks", type=int, default=5000)
    parser.add_argument("--smoke", action="store_true", help="every case at a tiny size (a few seconds)")
    args = parser.parse_args()
    every_transport(200 if args.smoke else args.ticks, args.smoke)
