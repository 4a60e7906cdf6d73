"""Shared pieces of the benchmarks: a simulated machine with N axes running a sweep, and percentiles."""

from __future__ import annotations

import asyncio
import os
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from tether.daemon.machine import Machine
from tether.daemon.settings import Settings, parse_settings
from tether.daemon.state import Event
from tether.planners.base import JobSource


def machine_settings(axes: int, rate_hz: float = 1000.0) -> Settings:
    table = {f"cable{i + 1}": {"kind": "linear", "min_mm": 0.0, "max_mm": 5000.0, "home_mm": 2000.0,
                               "max_speed_mm_s": 400.0, "max_accel_mm_s2": 3000.0} for i in range(axes)}
    return parse_settings({"loop": {"rate_hz": rate_hz}, "axes": table})


async def running_machine(axes: int, rate_hz: float = 1000.0) -> Machine:
    """A machine with sim transports, running a long sweep over every axis (so each tick does real work)."""
    machine = Machine(machine_settings(axes, rate_hz))
    await machine.open()
    rows = "".join("[[waypoints]]\n" + "".join(f"cable{i + 1} = {2000.0 + offset}\n" for i in range(axes))
                   for offset in (300.0, -300.0))
    machine.begin(machine.planner.prepare(JobSource(name="bench", text=f"repeat = 10000\n{rows}")))
    machine.fire(Event.START)
    return machine


def percentiles(values_ns: np.ndarray) -> tuple[float, float, float]:
    """p50, p99, max in microseconds."""
    return (float(np.percentile(values_ns, 50)) / 1e3, float(np.percentile(values_ns, 99)) / 1e3,
            float(np.max(values_ns)) / 1e3)


class CpuMeter:
    """Process CPU time over wall time, as a share of one core."""

    def __enter__(self) -> CpuMeter:
        self.cpu, self.wall = time.process_time(), time.perf_counter()
        return self

    def __exit__(self, *exc: object) -> None:
        self.share = (time.process_time() - self.cpu) / (time.perf_counter() - self.wall)


def run_uvloop(main: Callable[[], object]) -> None:
    import uvloop

    asyncio.set_event_loop_policy(uvloop.EventLoopPolicy())
    asyncio.run(main())  # type: ignore[arg-type]


def tree_cpu_s(pid: int, without: str | None = None) -> float:
    """CPU seconds used so far by ``pid`` and every process below it (tetherd's core, worker, simulators), leaving
    out the subtree of any process whose command line holds ``without`` (a module name)."""
    children: dict[int, list[int]] = {}
    used: dict[int, float] = {}
    skipped: set[int] = set()
    tick = os.sysconf("SC_CLK_TCK")
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            argv = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        children.setdefault(int(fields[1]), []).append(int(entry.name))
        used[int(entry.name)] = (int(fields[11]) + int(fields[12])) / tick
        if without is not None and without.encode() in argv:
            skipped.add(int(entry.name))
    total, todo = 0.0, [pid]
    while todo:
        current = todo.pop()
        if current in skipped:
            continue
        total += used.get(current, 0.0)
        todo += children.get(current, [])
    return total
