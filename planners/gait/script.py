"""Gait scripts as jobs: the prepared script and the clock that runs through its steps (forward, or backward on
reverse) into live control when the script says so."""

from __future__ import annotations

import bisect
from dataclasses import dataclass
from typing import Any

from tether.planners.base import Job
from tether.planners.gait import commands as c


@dataclass(frozen=True)
class GaitJob(Job):
    name: str
    duration_s: float
    steps: tuple[c.ScriptStep, ...]
    starts: tuple[float, ...]  # script time at which each step begins
    live: bool

    def summary(self) -> dict[str, Any]:
        return {"steps": len(self.steps), "live": self.live}


@dataclass
class Clock:
    tau_s: float = 0.0  # script time
    step_index: int = -1  # the step last applied; -1 applies the current one again
    live_s: float = 0.0  # time under live control after the script

    def live(self, job: GaitJob) -> bool:
        """Under live control: the script is done and said ``live = true``."""
        return job.live and self.tau_s >= job.duration_s

    def advance(self, job: GaitJob, dt_s: float, sign: float) -> tuple[c.ScriptStep | None, bool]:
        """Run the clock for ``dt_s`` in direction ``sign``: (the step that becomes current, if any; whether the
        command in force drives the body, which it does not once the script has run out)."""
        if self.live(job):
            self.live_s += dt_s
            return None, True
        self.tau_s = min(max(self.tau_s + sign * dt_s, 0.0), job.duration_s)
        index = bisect.bisect_right(job.starts, self.tau_s) - 1
        at_end = self.tau_s >= job.duration_s if sign > 0 else self.tau_s <= 0.0
        if at_end and not self.live(job):
            return None, False
        if index != self.step_index and 0 <= index < len(job.steps):
            self.step_index = index
            return job.steps[index], True
        return None, True
