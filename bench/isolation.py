"""Benchmark: does the motion loop keep time whatever else the host does?

    .venv/bin/python -m bench.isolation [--seconds S] [--smoke]

For each stressor in turn, a fresh tetherd --sim prints on the simulated printer9 at 250 Hz while the stressor
runs; root's e-stop ends the phase. The peer, in the same run and under the same stressor, is a bare loop: an
asyncio.sleep loop at 250 Hz in a process of its own, timed against the same absolute deadlines. For both: ticks
missed (deadlines skipped, or for the bare loop more than a period late), late ticks (a quarter period or more),
p99 and max lateness as a share of the period. For tetherd also how many of its missed ticks came while the core
was off the CPU (not scheduled: its own work did not make it late), the hypervisor's steal time over the phase
(the VM's CPUs wanted to run and the host ran another guest), link faults and the e-stop's latency in ticks, from
connecting to the drives cut (the core's own stamp) and to the reply read, over the period.

Stressors: (a) load and preflight of the Benchy (89k lines), then print it; (b) one client pipelining 2,000
status requests, again and again; (c) 20 clients flooding requests; (d) 256 idle connections from a read-only
peer (uid 65534), then root's e-stop; (e) a 10 GB sparse file loaded; (f) 8 tether-web pages; (g) two
CPU-bound processes at nice 0, with and without the realtime option. Then the idle line: the CPU of tetherd's
own processes and, apart, of the simulators, idle and printing.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import re
import subprocess
import sys
import tempfile
import textwrap
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bench.common import tree_cpu_s
from tests.shared import BENCHY
from tether.protocol.client import Client, ConnectError

ROOT = Path(__file__).resolve().parents[1]
RATE_HZ = 250.0
PERIOD_S = 1.0 / RATE_HZ
READ_ONLY_UID = 65534

BARE_LOOP = textwrap.dedent("""
    import asyncio, json, sys, time
    import uvloop
    period, seconds = 1e9 / float(sys.argv[1]), float(sys.argv[2])
    async def main():
        lateness, skipped, n = [], 0, 0
        origin = time.monotonic_ns()
        while (now := time.monotonic_ns()) - origin < seconds * 1e9:
            n += 1
            deadline = origin + n * period
            if now > deadline:  # woke past the next deadline: it is missed, rejoin the grid
                missed = int((now - deadline) // period) + 1
                skipped += missed
                n += missed
                deadline = origin + n * period
            await asyncio.sleep(max(deadline - time.monotonic_ns(), 0) / 1e9)
            lateness.append(time.monotonic_ns() - deadline)
        lateness.sort()
        print(json.dumps({"ticks": len(lateness), "skipped": skipped,
                          "late": sum(x >= period / 4 for x in lateness),
                          "p99_us": lateness[int(len(lateness) * 0.99)] / 1e3, "max_us": lateness[-1] / 1e3}))
    uvloop.run(main())
""")

HOG = "while True: pass"


@dataclass
class Phase:
    name: str
    program: str  # "vase" or "benchy"
    stress: Callable[[Rig], Awaitable[None]]
    realtime: bool = False


class Rig:
    """One tetherd on printer9 (--sim), its folder, and its socket."""

    def __init__(self, folder: Path, seconds: float, realtime: bool, programs: Path) -> None:
        self.folder = folder
        self.seconds = seconds
        self.path = str(folder / "t.sock")
        text = (ROOT / "examples" / "printer9.toml").read_text()
        if realtime:
            text = text.replace("rate_hz = 250", "rate_hz = 250\nrealtime_priority = 50", 1)
        dirs = ", ".join(f'"{d}"' for d in (folder, programs, BENCHY.parent))
        (folder / "printer.toml").write_text(text + f"\n[server]\nprogram_dirs = [{dirs}]\n")
        self.stderr = (folder / "stderr.log").open("wb")
        self.process = subprocess.Popen(
            [sys.executable, "-m", "tether.daemon.main", "--sim", "--config", str(folder / "printer.toml"),
             "--socket", self.path], stderr=self.stderr, stdout=self.stderr,
            env={**os.environ, "STATE_DIRECTORY": str(folder)})

    async def ready(self) -> Client:
        for _ in range(300):
            with contextlib.suppress(OSError, ConnectError):
                client = await Client.connect(self.path)
                await client.call("status")
                os.chmod(self.path, 0o666)  # the read-only peer of (d) connects as another user
                return client
            await asyncio.sleep(0.1)
        raise SystemExit(f"tetherd did not come up:\n{self.log()}")

    def log(self) -> str:
        self.stderr.flush()
        return (self.folder / "stderr.log").read_text(errors="replace")

    def faults(self) -> int:
        return len(re.findall(r"ERROR tether\.daemon\.machine: fault:", self.log()))

    def close(self) -> None:
        self.process.terminate()
        try:
            self.process.wait(15)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
        self.stderr.close()


# ----- the stressors -----------------------------------------------------------------------------------------


async def nothing(rig: Rig) -> None:
    await asyncio.sleep(rig.seconds)


async def pipelined_status(rig: Rig) -> None:
    reader, writer = await asyncio.open_unix_connection(rig.path, limit=1 << 24)
    frames = b"".join(b'{"jsonrpc":"2.0","id":%d,"method":"status"}\n' % i for i in range(2000))
    end = time.monotonic() + rig.seconds
    while time.monotonic() < end:
        writer.write(frames)
        for _ in range(2000):
            await reader.readline()
    writer.close()


async def flood(rig: Rig) -> None:
    end = time.monotonic() + rig.seconds

    async def one(method: str) -> None:
        async with await Client.connect(rig.path) as client:
            while time.monotonic() < end:
                with contextlib.suppress(Exception):
                    await client.call(method)

    await asyncio.gather(*(one("status" if i % 2 else "ping") for i in range(20)))


def _hold_connections(path: str, count: int, seconds: float) -> None:
    """In a child process, as the read-only uid: open ``count`` connections and hold them idle."""
    import socket

    os.setgid(READ_ONLY_UID)
    os.setuid(READ_ONLY_UID)
    held = []
    for _ in range(count):
        sock = socket.socket(socket.AF_UNIX)
        try:
            sock.connect(path)
        except OSError:
            break
        held.append(sock)
    time.sleep(seconds)


async def idle_connections(rig: Rig) -> None:
    child = os.fork()
    if child == 0:
        try:
            _hold_connections(rig.path, 256, rig.seconds + 5)
        finally:
            os._exit(0)
    await asyncio.sleep(rig.seconds)
    rig.held_by = child  # type: ignore[attr-defined]  # ended after the e-stop, so the e-stop meets them


async def sparse_load(rig: Rig) -> None:
    huge = rig.folder / "huge.gcode"
    with huge.open("wb") as f:
        f.truncate(10 << 30)
    async with await Client.connect(rig.path) as client:
        end = time.monotonic() + rig.seconds
        while time.monotonic() < end:
            with contextlib.suppress(Exception):
                await client.call("load", {"path": str(huge)})
            await asyncio.sleep(0.05)


async def web_pages(rig: Rig) -> None:
    from bench.web import through_web

    url_file = rig.folder / "url"
    web = subprocess.Popen([sys.executable, "-m", "tether.web.main", "--socket", rig.path, "--port", "0",
                            "--url-file", str(url_file)], stderr=subprocess.DEVNULL)
    try:
        while not url_file.exists() or not url_file.read_text().strip():
            await asyncio.sleep(0.1)
        await through_web(url_file.read_text().strip(), 8, rig.seconds)
    finally:
        web.terminate()
        web.wait()


async def cpu_hogs(rig: Rig) -> None:
    hogs = [subprocess.Popen([sys.executable, "-c", HOG]) for _ in range(2)]
    try:
        await asyncio.sleep(rig.seconds)
    finally:
        for hog in hogs:
            hog.kill()
            hog.wait()


PHASES = [
    Phase("quiet", "vase", nothing),
    Phase("(a) load + preflight benchy", "benchy", nothing),
    Phase("(b) 2,000 pipelined status", "vase", pipelined_status),
    Phase("(c) 20 clients flooding", "vase", flood),
    Phase("(d) 256 idle read-only conns", "vase", idle_connections),
    Phase("(e) 10 GB sparse load", "vase", sparse_load),
    Phase("(f) 8 tether-web pages", "vase", web_pages),
    Phase("(g) 2 CPU hogs", "vase", cpu_hogs),
    Phase("(g) 2 CPU hogs, realtime", "vase", cpu_hogs, realtime=True),
]


# ----- one phase ---------------------------------------------------------------------------------------------


def steal_s() -> float:
    """CPU time the hypervisor gave other guests while this VM's CPUs wanted to run (all CPUs, /proc/stat)."""
    with open("/proc/stat") as stat:
        fields = stat.readline().split()
    return int(fields[8]) / os.sysconf("SC_CLK_TCK") if len(fields) > 8 else 0.0


async def run_phase(phase: Phase, seconds: float, vase: Path) -> dict[str, Any]:
    folder = Path(tempfile.mkdtemp(prefix="ti", dir="/tmp"))
    os.chmod(folder, 0o755)
    rig = Rig(folder, seconds, phase.realtime, vase.parent)
    bare = subprocess.Popen([sys.executable, "-c", BARE_LOOP, str(RATE_HZ), str(seconds + 2)],
                            stdout=subprocess.PIPE)
    try:
        client = await rig.ready()
        if (await client.call("status"))["state"] == "fault":  # a link fault before the print: counted, cleared
            await asyncio.sleep(0.5)
            await client.call("clear")
        program = BENCHY if phase.program == "benchy" else vase
        stolen = steal_s()
        stress = asyncio.ensure_future(phase.stress(rig))
        await client.call("load", {"path": str(program)}, timeout=120)
        await client.call("start")
        await stress
        sent = time.monotonic()  # as `tetherctl estop` does: a connection of its own
        async with await Client.connect(rig.path) as root:
            estop = await root.call("estop", {"reason": "bench"}, timeout=10)
            replied = time.monotonic()
        stopped = estop["state"] == "estop"
        status = await client.call("status")
        await client.close()
        held = getattr(rig, "held_by", None)
        if held is not None:
            os.kill(held, 9)
            os.waitpid(held, 0)
        out, _ = bare.communicate(timeout=30)
        peer = json.loads(out)
        loop = status["loop"]
        return {"name": phase.name, "missed": loop["skipped_ticks"], "off_cpu": loop["skipped_off_cpu"],
                "steal_ms": (steal_s() - stolen) * 1e3, "late": loop["late_ticks"],
                "p99": loop["lateness_p99_us"] / (PERIOD_S * 1e4), "max": loop["lateness_max_us"] / (PERIOD_S * 1e4),
                "faults": rig.faults(),
                # From connecting to the drives cut (the core's clock is this host's), and to the reply.
                "estop": (estop["cut_at_s"] - sent) / PERIOD_S if stopped else float("nan"),
                "reply": (replied - sent) / PERIOD_S if stopped else float("nan"),
                "peer": peer}
    finally:
        if bare.poll() is None:
            bare.kill()
        rig.close()


SIMULATORS = "tether.daemon.simulator_process"


async def idle_cpu(vase: Path, seconds: float) -> dict[str, tuple[float, float]]:
    """Share of one core that tetherd's own processes (daemon, core, preflight worker) and, apart, the simulators
    standing for the devices take, idle and printing the vase."""
    folder = Path(tempfile.mkdtemp(prefix="ti", dir="/tmp"))
    rig = Rig(folder, seconds, False, vase.parent)
    try:
        client = await rig.ready()
        await asyncio.sleep(3.0)  # past start-up (the preflight worker's imports), resting
        shares: dict[str, list[float]] = {"tetherd": [], "simulators": []}
        for step in ("idle", "printing"):
            if step == "printing":
                await client.call("load", {"path": str(vase)}, timeout=60)
                await client.call("start")
                await asyncio.sleep(0.5)
            pid = rig.process.pid
            all_before, own_before, t0 = tree_cpu_s(pid), tree_cpu_s(pid, SIMULATORS), time.monotonic()
            await asyncio.sleep(seconds)
            elapsed = time.monotonic() - t0
            own = tree_cpu_s(pid, SIMULATORS) - own_before
            shares["tetherd"].append(own / elapsed)
            shares["simulators"].append((tree_cpu_s(pid) - all_before - own) / elapsed)
        await client.close()
        return {name: (idle, printing) for name, (idle, printing) in shares.items()}
    finally:
        rig.close()


def realtime_allowed() -> bool:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
    except PermissionError:
        return False
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    return True


async def main(seconds: float, smoke: bool) -> None:
    folder = Path(tempfile.mkdtemp(prefix="tv", dir="/tmp"))
    os.chmod(folder, 0o755)
    vase = folder / "vase.gcode"
    subprocess.run([sys.executable, str(ROOT / "examples" / "vase.py"), str(vase), "--height-mm", "80"], check=True)
    phases = [p for p in PHASES if not p.realtime or realtime_allowed()]
    if smoke:
        phases = [PHASES[0], PHASES[2]]
    print(f"printer9 --sim at {RATE_HZ:g} Hz, {seconds:g} s a phase; peer: a bare asyncio.sleep loop in the same run")
    print(f"{'stressor':<32}{'missed':>7}{'off-cpu':>8}{'steal':>8}{'late':>6}{'p99':>7}{'max':>8}{'faults':>7}"
          f"{'e-stop':>8}{'reply':>8}   |"
          f"{'peer missed':>12}{'late':>6}{'p99':>7}{'max':>8}")
    for phase in phases:
        row = await run_phase(phase, seconds, vase)
        peer = row["peer"]
        print(f"{row['name']:<32}{row['missed']:>7}{row['off_cpu']:>8}{row['steal_ms']:>5.0f} ms{row['late']:>6}"
              f"{row['p99']:>6.0f}%{row['max']:>7.0f}%"
              f"{row['faults']:>7}{row['estop']:>6.2f} t{row['reply']:>6.2f} t   |"
              f"{peer['skipped']:>12}{peer['late']:>6}"
              f"{peer['p99_us'] / (PERIOD_S * 1e4):>6.0f}%{peer['max_us'] / (PERIOD_S * 1e4):>7.0f}%")
    cpu = await idle_cpu(vase, 2.0 if smoke else 5.0)
    (idle, printing), (sim_idle, sim_printing) = cpu["tetherd"], cpu["simulators"]
    print(f"tetherd (daemon, core, preflight worker): idle {idle:.1%} of a core, printing {printing:.1%}; "
          f"the simulators standing for the devices: idle {sim_idle:.1%}, printing {sim_printing:.1%}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=8.0, help="how long each stressor runs")
    parser.add_argument("--smoke", action="store_true", help="two short phases: checks the benchmark runs")
    args = parser.parse_args()
    asyncio.run(main(2.0 if args.smoke else args.seconds, args.smoke))
