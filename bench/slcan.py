"""Benchmark: python-can buses over SLCAN (how ``tetherd --sim`` reaches the simulator process, and how a CANable
is reached) against python-can's virtual bus, in the same run.

    .venv/bin/python -m bench.slcan [--ticks N] [--frames N]

Send: one tick's 9 ready Set_Input_Pos frames, timed tick by tick at a 250 Hz pace, to printer9-can's nodes in the
simulator process through its SLCAN bridge (tether's ``SlcanBus``, then python-can's ``slcan`` bus, on the same
adapter), and to the same nodes on an in-process virtual bus. Receive: CPU of the reading thread per frame, lines
fed into a pty by another thread, read by ``SlcanBus`` and by python-can's ``slcan`` (each with the notifier it is
used with). Nothing reads the nodes' frames while sending: the adapter logs how many it dropped.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import termios
import threading
import time
import tty
from collections.abc import Callable
from pathlib import Path

import can
import numpy as np

from bench.common import percentiles, run_uvloop
from tests.can_util import cable_axes
from tether.daemon.settings import load_settings
from tether.daemon.sim.odrive_can import OdriveCanSimulator
from tether.daemon.simulator_process import SimulatorProcess
from tether.daemon.transports import cansimple as cs
from tether.daemon.transports.odrive_can import OdriveCanOptions, _Notifier
from tether.daemon.transports.slcan import SlcanBus

PRINTER9_CAN = Path(__file__).resolve().parent.parent / "examples" / "printer9-can.toml"
AXES = 9
FRAMES = [can.Message(arbitration_id=cs.can_id(node, cs.Cmd.SET_INPUT_POS), data=bytes(8), is_extended_id=False)
          for node in range(AXES)]


async def send_ticks(bus: can.BusABC, ticks: int) -> np.ndarray:
    samples = np.empty(ticks, dtype=np.int64)
    for k in range(ticks):
        t0 = time.perf_counter_ns()
        for msg in FRAMES:
            bus.send(msg)
        samples[k] = time.perf_counter_ns() - t0
        await asyncio.sleep(0.004)  # the nodes and the bridge read at a print's pace
    return samples


async def over_slcan(ticks: int) -> dict[str, np.ndarray]:
    simulators = SimulatorProcess()
    prepared = await simulators.prepare(load_settings(PRINTER9_CAN))
    await simulators.commit(prepared)
    path = prepared.settings.transports["winches"].options["channel"]
    rows = {}
    try:
        for name, make in (("tether SlcanBus", SlcanBus), ("python-can slcan", None)):
            bus = (SlcanBus(path, bitrate=1_000_000, sleep_after_open=0.0) if make else
                   can.Bus(interface="slcan", channel=path, bitrate=1_000_000, sleep_after_open=0.0))
            rows[f"{name}, to the simulator process"] = await send_ticks(bus, ticks)
            bus.shutdown()
    finally:
        await simulators.stop()
    return rows


async def over_virtual(ticks: int) -> np.ndarray:
    simulator = OdriveCanSimulator("bench", OdriveCanOptions(bitrate=1_000_000), cable_axes(list(range(AXES))))
    options = await simulator.start()
    bus = can.Bus(interface="virtual", channel=options.channel)
    try:
        return await send_ticks(bus, ticks)
    finally:
        bus.shutdown()
        await simulator.stop()


async def receive_cpu_us(frames: int, make: Callable[[str], can.BusABC], notifier: type[can.Notifier]) -> float:
    """CPU of the reading (event loop) thread per frame read."""
    master, slave = os.openpty()
    tty.setraw(slave, termios.TCSANOW)
    bus = make(os.ttyname(slave))
    got = 0

    def count(msg: can.Message) -> None:
        nonlocal got
        got += 1

    def feed() -> None:
        line = b"t00980011223344556677\r"
        for _ in range(frames):
            rest = line
            while rest:
                rest = rest[os.write(master, rest):]

    reading = notifier(bus, [count], loop=asyncio.get_running_loop())
    cpu = time.thread_time()
    feeder = threading.Thread(target=feed)
    feeder.start()
    while got < frames:
        await asyncio.sleep(0.005)
    used = time.thread_time() - cpu
    feeder.join()
    reading.stop()
    bus.shutdown()
    os.close(master)
    return used / frames * 1e6


async def main(ticks: int, frames: int) -> None:
    rows = {**await over_slcan(ticks), "python-can virtual, in-process": await over_virtual(ticks)}
    print(f"{'send: 9 Set_Input_Pos a tick':<46}{'p50':>9}{'p99':>10}{'max':>11}{'per frame':>11}"
          f"{'vs virtual':>11}")
    base = percentiles(rows["python-can virtual, in-process"])[0]
    for name, samples in rows.items():
        p50, p99, worst = percentiles(samples)
        print(f"  {name:<44}{p50:>7.1f}us{p99:>8.1f}us{worst:>9.1f}us{p50 / AXES:>9.1f}us{p50 / base:>10.2f}x")
    ours = await receive_cpu_us(frames, lambda path: SlcanBus(path, bitrate=1_000_000, sleep_after_open=0.0),
                                _Notifier)
    theirs = await receive_cpu_us(frames, lambda path: can.Bus(interface="slcan", channel=path, bitrate=1_000_000,
                                                               sleep_after_open=0.0), can.Notifier)
    print("receive: CPU of the reading thread per frame")
    print(f"  {'tether SlcanBus':<44}{ours:>7.1f}us{'':>33}{1.0:>10.2f}x")
    print(f"  {'python-can slcan':<44}{theirs:>7.1f}us{'':>33}{theirs / ours:>10.2f}x")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--ticks", type=int, default=2000)
    parser.add_argument("--frames", type=int, default=5000)
    args = parser.parse_args()
    run_uvloop(lambda: main(args.ticks, args.frames))
