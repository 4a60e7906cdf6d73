"""Benchmark: the motion loop's timing against a bare asyncio.sleep loop, and tick cost against machine size.

    .venv/bin/python -m bench.loop [--seconds S]

For each rate, the tether loop drives the simulated 9-axis machine running a job, with the default (auto) spin
before each deadline and without; in the same run a bare loop that awaits ``asyncio.sleep`` to absolute deadlines
does nothing at the same rate. Lateness is reported as a fraction of the period (p50/p99/max), with overruns (late
and skipped ticks), drift and CPU use. Then the tick alone is timed with 9, 26 and 100 axes.
"""

from __future__ import annotations

import argparse
import asyncio
import time

import numpy as np

from bench.common import CpuMeter, percentiles, run_uvloop, running_machine
from tether.daemon.loop import MotionLoop, TickInfo


async def tether_loop(rate_hz: float, seconds: float, spin_us: float | None) -> dict[str, float]:
    machine = await running_machine(9, rate_hz)
    loop = MotionLoop(rate_hz, machine.tick, spin_us=spin_us)
    task = asyncio.get_running_loop().create_task(loop.run())
    await asyncio.sleep(0.5)  # warm-up, not measured
    loop.reset_stats()
    start = time.monotonic_ns()
    with CpuMeter() as cpu:
        await asyncio.sleep(seconds)
        stats = loop.stats()
    elapsed_periods = (time.monotonic_ns() - start) * rate_hz / 1e9
    loop.stop()
    await task
    await machine.close()
    period = 1e6 / rate_hz
    return {"p50": stats.lateness_p50_us / period, "p99": stats.lateness_p99_us / period,
            "max": stats.lateness_max_us / period, "late": stats.late_ticks, "skipped": stats.skipped_ticks,
            "drift": stats.ticks + stats.skipped_ticks - elapsed_periods, "cpu": cpu.share,
            "work_p99_us": stats.work_p99_us, "spin_us": stats.spin_us}


async def bare_loop(rate_hz: float, seconds: float) -> dict[str, float]:
    period_ns = int(1e9 / rate_hz)
    lateness: list[int] = []
    late = skipped = 0
    start = time.monotonic_ns()
    deadline = start + period_ns
    end = start + int(seconds * 1e9)
    with CpuMeter() as cpu:
        while deadline < end:
            await asyncio.sleep(max(0.0, (deadline - time.monotonic_ns()) / 1e9))
            now = time.monotonic_ns()
            # asyncio rounds its timers to the millisecond and may wake early: early is as wrong as late.
            lateness.append(abs(now - deadline))
            behind = max(0, (now - deadline) // period_ns)
            late += (now - deadline) >= period_ns // 4
            skipped += behind
            deadline += (behind + 1) * period_ns
    p50, p99, peak = percentiles(np.array(lateness))
    period = 1e6 / rate_hz
    return {"p50": p50 / period, "p99": p99 / period, "max": peak / period, "late": late, "skipped": skipped,
            "drift": 0.0, "cpu": cpu.share, "work_p99_us": 0.0, "spin_us": 0.0}


async def tick_cost(axes: int, ticks: int = 5000) -> np.ndarray:
    machine = await running_machine(axes)
    samples = np.empty(ticks, dtype=np.int64)
    for i in range(ticks):
        info = TickInfo(index=i, deadline_ns=0, started_ns=0, dt_s=0.001, skipped=0)
        t0 = time.perf_counter_ns()
        machine.tick(info)
        samples[i] = time.perf_counter_ns() - t0
    await machine.close()
    return samples


async def main(seconds: float) -> None:
    print(f"{'loop':<16}{'rate':>6}{'p50':>8}{'p99':>8}{'max':>8}{'late':>6}{'skip':>6}{'drift':>7}{'cpu':>6}"
          "   (lateness as % of the period; cpu as % of one core)")
    for rate in (250.0, 500.0, 1000.0):
        rows = {"tether auto": await tether_loop(rate, seconds, None),
                "tether spin 0": await tether_loop(rate, seconds, 0.0),
                "asyncio.sleep": await bare_loop(rate, seconds)}
        for name, r in rows.items():
            print(f"{name:<16}{rate:>6.0f}{r['p50']:>8.1%}{r['p99']:>8.1%}{r['max']:>8.1%}{r['late']:>6.0f}"
                  f"{r['skipped']:>6.0f}{r['drift']:>7.1f}{r['cpu']:>6.0%}")
        bare, ours = rows["asyncio.sleep"]["p99"], rows["tether auto"]["p99"]
        print(f"{'':<22}p99: asyncio.sleep / tether = {bare / ours:.1f}x; auto spin settled at "
              f"{rows['tether auto']['spin_us']:.0f} us")
    print(f"\n{'axes':>5}{'tick p50':>10}{'p99':>9}{'per axis':>10}{'of 1 kHz':>10}  (simulated transport, sweep job)")
    base = None
    for axes in (9, 26, 100):
        p50, p99, _ = percentiles(await tick_cost(axes))
        base = base or p50
        print(f"{axes:>5}{p50:>8.1f}us{p99:>7.1f}us{p50 / axes:>8.2f}us{p50 / 1000:>10.1%}"
              f"   ({p50 / base:.2f}x the 9-axis tick)")


if __name__ == "__main__":
    parser = argparse.ArgumentParser()
    parser.add_argument("--seconds", type=float, default=5.0, help="measured time per loop and rate")
    args = parser.parse_args()
    run_uvloop(lambda: main(args.seconds))
