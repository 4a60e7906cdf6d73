"""The lidar's ray casting and the drone and lidar ticks, each beside a peer measured in the same run.

    python -m bench.planners

Ray casting: the example room (9 objects, two of them meshes) hit by a whole fan of beams in one vectorized call,
against the same beams cast one at a time (as a per-beam trace would). Ticks: a whole machine tick (planner,
limits, sim transport) on the lidar and drone examples and on the printer printing the Benchy from G-code, against
the sweep tick on the 9-cable printer. The planner reads ahead and plans its next window after each tick, as in
the daemon; the tick's own time is what is measured.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path

import numpy as np

from bench.common import percentiles
from tests.e2e_util import HOME_HIGH, HOME_LOW, sweep_program
from tests.machine_util import printer9, printer9_sweep
from tests.shared import BENCHY
from tether.daemon.loop import TickInfo
from tether.daemon.machine import Machine
from tether.daemon.settings import Settings, load_settings, parse_settings
from tether.daemon.state import Event
from tether.planners.base import JobSource
from tether.planners.lidar import LidarOptions
from tether.planners.scene import Scene, directions_in_plane
from tether.planners.scene_settings import build_scene

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def _example(name: str, **options: object) -> Settings:
    """An example machine with its mesh paths made absolute and some planner options changed."""
    data = load_settings(EXAMPLES / name).model_dump()
    data["planner"]["options"].update(options)
    for obj in data["planner"]["options"].get("scene", []):
        if obj["kind"] == "mesh":
            obj["path"] = str(EXAMPLES.parent / obj["path"])
    return parse_settings(data)


def _best_of(run: Callable[[], object], repeats: int) -> float:
    """The fastest of ``repeats`` runs, in seconds (the least disturbed by the shared machine)."""
    best = math.inf
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        best = min(best, time.perf_counter() - start)
    return best


def _one_at_a_time(scene: Scene, origins: np.ndarray, directions: np.ndarray, range_mm: float) -> None:
    for i in range(len(origins)):
        scene.cast(origins[i:i + 1], directions[i:i + 1], range_mm)


def bench_cast() -> None:
    options = LidarOptions.model_validate(_example("lidar.toml").planner.options)
    scene = build_scene(options.scene)
    print("beams   fan (one call)   one at a time   per beam (fan)   ratio   (example room, 9 objects)")
    for beams in (1, 12, 120, 3600):
        angles = np.linspace(0.0, 2 * math.pi, beams, endpoint=False)
        origins = np.tile(np.array(options.origin_mm), (beams, 1))
        directions = directions_in_plane(angles)
        fan = _best_of(partial(scene.cast, origins, directions, options.range_mm), 20)
        one_by_one = partial(_one_at_a_time, scene, origins, directions, options.range_mm)
        single = _best_of(one_by_one, 3 if beams > 1000 else 10)
        print(f"{beams:5d} {fan * 1e6:12.0f} us {single * 1e6:12.0f} us {fan / beams * 1e6:12.2f} us "
              f"{single / fan:8.1f}x")


def _ticks(settings: Settings, program: str | Path, ticks: int) -> np.ndarray:
    async def run() -> np.ndarray:
        machine = Machine(settings)
        await machine.open()
        job = JobSource(name="bench", path=str(program)) if isinstance(program, Path) else \
            JobSource(name="bench", text=program)
        machine.begin(machine.planner.prepare(job))
        machine.fire(Event.START)
        period = 1.0 / settings.loop.rate_hz
        times = np.zeros(ticks)
        for i in range(ticks):
            info = TickInfo(index=i, deadline_ns=0, started_ns=0, dt_s=period, skipped=0)
            start = time.perf_counter_ns()
            machine.tick(info)
            times[i] = time.perf_counter_ns() - start
            await asyncio.sleep(0)  # the slack: what the tick scheduled (reading and planning ahead) runs here
        assert machine.state.state.value in ("running", "idle"), machine.state.reason
        return times

    return asyncio.run(run())


def bench_ticks() -> None:
    swing = [{"cable1": HOME_LOW + 200.0, "cable7": HOME_HIGH - 100.0}, {"cable1": HOME_LOW, "cable7": HOME_HIGH}]
    cases = [
        ("printer9 sweep", printer9_sweep(), sweep_program(swing, repeat=1000)),
        ("lidar 3°/beam", _example("lidar.toml"), "revolutions = 100"),
        ("lidar 0.1°/beam", _example("lidar.toml", beam_step_deg=0.1), "revolutions = 100"),
        ("drone flight", _example("drone.toml"), "cruise_s = 600"),
        ("printer9 G-code", printer9(), BENCHY),
    ]
    print("\ntick            p50      p99       max   vs sweep p50   (whole machine tick: planner, limits, sim "
          "transport)")
    base = None
    for name, settings, program in cases:
        p50, p99, worst = percentiles(_ticks(settings, program, 20000 if isinstance(program, Path) else 4000))
        base = base or p50
        print(f"{name:15s} {p50:5.1f}us {p99:6.1f}us {worst:7.1f}us {p50 / base:8.2f}x")


def main() -> None:
    logging.disable(logging.WARNING)  # the Benchy's unsupported M-codes, once each per load
    bench_cast()
    bench_ticks()


if __name__ == "__main__":
    main()
