"""Drive a Machine in-process, tick by tick, without a loop or a socket."""

from __future__ import annotations

import asyncio
import tomllib
from pathlib import Path

from tether.daemon.loop import TickInfo
from tether.daemon.machine import Machine
from tether.daemon.settings import Settings, load_settings, parse_settings, simulated
from tether.planners.base import JobSource

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def two_axis_settings(**loop: object) -> Settings:
    return parse_settings({
        "loop": {"rate_hz": 250, **loop},
        "axes": {
            "x": {"kind": "linear", "min_mm": -100.0, "max_mm": 100.0, "max_speed_mm_s": 50.0,
                  "max_accel_mm_s2": 500.0, "max_tracking_error_mm": 0.5},
            "a": {"kind": "rotary", "min_rad": -1.0, "max_rad": 1.0, "max_speed_rad_s": 2.0,
                  "max_accel_rad_s2": 20.0},
        },
    })


def printer9() -> Settings:
    """The thesis printer as ``tetherd --sim`` runs it (its settings name the Arduino relay)."""
    return simulated(load_settings(EXAMPLES / "printer9.toml"))


def printer9_sweep() -> Settings:
    """printer9 driven by joint-space sweeps (see e2e_util.printer9_sweep_text)."""
    from tests.e2e_util import printer9_sweep_text

    return simulated(parse_settings(tomllib.loads(printer9_sweep_text()), "printer9 (sweep)"))


class Driver:
    """A machine with its sim transports open, and a tick counter."""

    def __init__(self, settings: Settings) -> None:
        self.machine = Machine(settings)
        self.period_s = 1.0 / settings.loop.rate_hz
        self.index = 0
        asyncio.run(self.machine.open())

    def tick(self, n: int = 1) -> None:
        for _ in range(n):
            self.index += 1
            ns = int(self.index * self.period_s * 1e9)
            self.machine.tick(TickInfo(index=self.index, deadline_ns=ns, started_ns=ns, dt_s=self.period_s,
                                       skipped=0))

    def load(self, program: str, name: str = "test") -> None:
        self.machine.begin(self.machine.planner.prepare(JobSource(name=name, text=program)))

    def written(self) -> list[float]:
        """What the sim transports hold as their last setpoint, per axis (what reached the devices)."""
        return self.machine.limiter.position.tolist()


def sweep(*waypoints: dict[str, float], repeat: int = 1, dwell_s: float = 0.0) -> str:
    rows = "\n".join("[[waypoints]]\n" + "\n".join(f'"{k}" = {v}' for k, v in w.items()) for w in waypoints)
    return f"repeat = {repeat}\ndwell_s = {dwell_s}\n{rows}\n"
