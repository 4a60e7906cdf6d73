"""The fuzz run: tetherd on the simulated printer9, a job always running, a fuzzing client on the socket.

Job after job runs to its end, and each must end where its program ends, with no fault and no e-stop. The
fuzzing client (tests/fuzz/sender.py, a child process) sends during every other job and is stopped (SIGSTOP)
during the others, which are the baseline: the loop's overruns (late + skipped ticks) per tick with and without
the fuzzer, measured interleaved in the same run.

Then: the daemon still runs and answers, every complete frame got exactly one reply (the sender checks), and the
overrun share while fuzzing is at most the baseline's plus OVERRUN_MARGIN.
"""

from __future__ import annotations

import argparse
import grp
import os
import shutil
import signal
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tests.e2e_util import HOME_HIGH, HOME_LOW, DaemonFactory, printer9_sweep_text, rpc_sync, sweep_program
from tests.fuzz.frames import MAX_FRAME_BYTES
from tests.fuzz.sender import fuzz
from tests.peer_util import NOBODY, Child, shared_socket_dir

#: Overruns during the fuzz may exceed the baseline's by this share of ticks: the fuzzing client shares the
#: machine's two cores with the daemon, as a busy UI on the same host would, and most overruns are late wake-ups
#: (a millisecond late) that any busy process brings; a loop the fuzz stalled overruns most of its ticks.
OVERRUN_MARGIN = 0.05
#: How far a job's last setpoint may be from its program's last waypoint (mm).
SETPOINT_TOLERANCE_MM = 1e-6
JOB_TIMEOUT_S = 60.0

SERVER = f"""
[server]
max_frame_bytes = {MAX_FRAME_BYTES}
max_requests_per_s = 1000000.0
request_burst = 1000000
max_work_ms_per_s = 1000.0
work_burst_ms = 60000.0
"""


OUT = {"cable1": HOME_LOW + 200.0, "cable7": HOME_HIGH - 100.0}
HOME = {"cable1": HOME_LOW, "cable7": HOME_HIGH}
#: Two jobs of three moves each (about 3.5 s at speed_fraction 0.25), each ending where the other starts and
#: somewhere else than where it began, so that a job that did not run cannot pass.
JOBS = [("swing-out", [OUT, HOME, OUT]), ("swing-back", [HOME, OUT, HOME])]


@dataclass
class LoopWindow:
    ticks: int = 0
    overruns: int = 0

    def add(self, before: dict[str, Any], after: dict[str, Any]) -> None:
        self.ticks += after["ticks"] - before["ticks"]
        self.overruns += (after["late_ticks"] - before["late_ticks"]) + (after["skipped_ticks"]
                                                                          - before["skipped_ticks"])

    def add_window(self, other: LoopWindow) -> None:
        self.ticks += other.ticks
        self.overruns += other.overruns

    @property
    def share(self) -> float:
        return self.overruns / self.ticks if self.ticks else 0.0


@dataclass
class FuzzReport:
    frames: int
    seconds: float
    replies: dict[str, int]
    jobs: int
    baseline: LoopWindow
    during: LoopWindow
    as_user: str
    problems: list[str] = field(default_factory=list)

    def lines(self) -> list[str]:
        return [
            f"{self.frames} frames in {self.seconds:.1f} s ({self.frames / max(self.seconds, 1e-9):.0f}/s) "
            f"as {self.as_user}",
            "replies: " + ", ".join(f"{k} {v}" for k, v in sorted(self.replies.items())),
            f"jobs run to their end, each where its program ends: {self.jobs}",
            f"loop overruns (late + skipped ticks): fuzzer stopped {self.baseline.overruns}/{self.baseline.ticks} "
            f"({self.baseline.share:.2%}), fuzzing {self.during.overruns}/{self.during.ticks} "
            f"({self.during.share:.2%}), allowed {self.baseline.share + OVERRUN_MARGIN:.2%}",
            *self.problems,
        ]


def _run_job(path: str, index: int) -> tuple[LoopWindow, list[str]]:
    """Load and run one job to its end; the loop window it took, and what went wrong with it."""
    name, waypoints = JOBS[index % len(JOBS)]
    before = rpc_sync(path, "status")["result"]
    rpc_sync(path, "load", {"program": sweep_program(waypoints, name=name), "name": name}, timeout=10)
    started = rpc_sync(path, "start")
    problems = [] if "result" in started else [f"{name}: start refused: {started}"]
    deadline = time.monotonic() + JOB_TIMEOUT_S
    status = before
    while not problems and time.monotonic() < deadline:
        time.sleep(0.05)
        status = rpc_sync(path, "status", timeout=10)["result"]
        if status["state"] != "running":
            break
    window = LoopWindow()
    window.add(before["loop"], status["loop"])
    if status["state"] != "idle" or status["reason"] is not None:
        problems.append(f"{name}: ended {status['state']} ({status['reason']}), not idle")
    last = waypoints[-1]
    held = {axis["name"]: axis["setpoint"] for axis in before["axes"]}  # an axis the program leaves out keeps it
    for axis in status["axes"]:
        want = last.get(axis["name"], held[axis["name"]])
        if abs(axis["setpoint"] - want) > SETPOINT_TOLERANCE_MM:
            problems.append(f"{name}: {axis['name']} ended at {axis['setpoint']} mm, its program ends at {want}")
    return window, problems


def run_fuzz(base: Path, frames: int, *, seed_value: int = 0) -> FuzzReport:
    socket_dir = shared_socket_dir()
    factory = DaemonFactory(base)
    root = os.geteuid() == 0
    try:
        group = f'socket_group = "{grp.getgrgid(NOBODY).gr_name}"\n' if root else ""
        # On this shared VM a stall of tens of ms now and then faults a printer9 job with no client at all (the
        # slew-limited output lags past 0.5 mm); such a fault would say nothing about fuzzing. So the fuzz
        # machine plans at a quarter of each axis' limits and tolerates 2 mm of lag; where each job ends is
        # still checked to 1e-6 mm.
        config = (printer9_sweep_text().replace("speed_fraction = 0.5", "speed_fraction = 0.25")
                  .replace("max_tracking_error_mm = 0.5", "max_tracking_error_mm = 2.0"))
        daemon = factory.start(config_text=config + SERVER + group,
                               socket_path=str(socket_dir / "t.sock"))
        path = daemon.socket_path
        problems: list[str] = []
        baseline, job_problems = _run_job(path, 0)
        problems += job_problems
        # As nobody, the control methods are fuzzed and refused; as ourselves they would move the machine.
        uid, gid = (NOBODY, NOBODY) if root else (os.getuid(), os.getgid())
        child = Child(os.geteuid(), os.getegid(), os.getgroups(),
                      lambda: _niced(fuzz, path, frames, uid=uid, gid=gid, control=root, seed_value=seed_value))
        during = LoopWindow()
        jobs = 1
        # Jobs alternate between the fuzzer sending and the fuzzer stopped (SIGSTOP): the baseline is measured
        # in the same run, interleaved, so a VM that gets slower or faster meanwhile weighs on both alike.
        while not child.done() and not problems:
            fuzzing = jobs % 2 == 1
            os.kill(child.pid, signal.SIGCONT if fuzzing else signal.SIGSTOP)
            window, job_problems = _run_job(path, jobs)
            (during if fuzzing else baseline).add_window(window)
            problems += job_problems
            jobs += 1
        if problems:  # the run has failed: stop the fuzzer instead of waiting for it
            os.kill(child.pid, signal.SIGKILL)
            os.waitpid(child.pid, 0)
            return FuzzReport(0, 0.0, {}, jobs, baseline, during, "-", problems)
        os.kill(child.pid, signal.SIGCONT)
        sent = child.result()
        if not daemon.alive():
            problems.append(f"tetherd died (code {daemon.proc.returncode})")
        elif "result" not in rpc_sync(path, "ping"):
            problems.append("tetherd stopped answering")
        report = FuzzReport(sent["frames"], sent["seconds"], sent["replies"], jobs, baseline, during,
                            "nobody" if root else "the daemon's own user", problems)
        if during.share > baseline.share + OVERRUN_MARGIN:
            report.problems.append("the loop kept worse time during the fuzz than the margin allows")
        return report
    finally:
        report_problems = factory.close()
        shutil.rmtree(socket_dir, ignore_errors=True)
        if report_problems:
            raise AssertionError("\n".join(report_problems))


def _niced(function: Any, *args: Any, **kwargs: Any) -> Any:
    # The fuzzer yields the CPU to the daemon, as a machine's UI yields to its motion daemon.
    os.nice(10)
    return function(*args, **kwargs)


def main() -> int:
    parser = argparse.ArgumentParser(description="fuzz a running tetherd over its socket")
    parser.add_argument("--frames", type=int, default=100_000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    base = Path(tempfile.mkdtemp(prefix="tether-fuzz-"))
    try:
        report = run_fuzz(base, args.frames, seed_value=args.seed)
    finally:
        shutil.rmtree(base, ignore_errors=True)
    print("\n".join(report.lines()))
    return 1 if report.problems else 0


if __name__ == "__main__":
    sys.exit(main())
