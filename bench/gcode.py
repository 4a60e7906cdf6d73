"""G-code preflight throughput, memory, and the time from ``load`` to ``ready`` in tetherd.

End to end, as ``tetherctl plan`` runs it: parse, interpret, plan with look-ahead, and the 9-cable kinematics
sampled at printer9's loop rate, on the real PrusaSlicer Benchy; beside the ``gcodeparser`` package parsing the
same file (parse only) in the same run, rounds interleaved so both see the same noise. Then the peak RSS of a
child process planning the file once and a 50x concatenation of it: memory must not grow with the file. Then a
tetherd ``--sim`` of printer9 loads the Benchy (its preflight worker hashes, parses, plans and checks it, the core
opens the job): the time from sending ``load`` to its reply (the machine is then ``ready``), quiet and with two
CPU hogs, each beside gcodeparser's parse-only time under the same conditions.

``python -m bench.gcode [--rounds 3] [--copies 50] [--smoke]`` (``--smoke``: the first 5,000 lines, one round,
2 copies, no CPU hogs: that every part still runs, not its figures)
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from tests.shared import BENCHY

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "examples" / "printer9.toml"


def planner():  # type: ignore[no-untyped-def]
    from tether.daemon.machine import axis_spec
    from tether.daemon.settings import load_settings
    from tether.planners.gcode.options import GcodeOptions
    from tether.planners.gcode.planner import GcodePlanner

    settings = load_settings(CONFIG)
    return GcodePlanner(GcodeOptions.model_validate(settings.planner.options), axis_spec(settings)), settings


def plan_once(path: Path, *, tension: bool) -> tuple[float, dict[str, object]]:
    from tether.planners.gcode.preflight import preflight

    p, settings = planner()
    start = time.perf_counter()
    report = preflight(path, p._opts, p._ranges(), settings.loop.rate_hz, tension=tension)
    return time.perf_counter() - start, report.as_dict()


def gcodeparser_once(path: Path) -> float:
    from gcodeparser import parse_gcode_lines

    start = time.perf_counter()
    with open(path, encoding="utf-8", errors="replace") as f:
        for _ in parse_gcode_lines(f.read()):
            pass
    return time.perf_counter() - start


async def load_times(program: Path, rounds: int, hogs: int) -> tuple[float, float]:
    """Best time from ``load`` to its reply in a fresh tetherd, and gcodeparser's best on the same file, rounds
    interleaved, with ``hogs`` CPU-bound processes running."""
    from bench.isolation import HOG, Rig

    folder = Path(tempfile.mkdtemp(prefix="tg", dir="/tmp"))
    rig = Rig(folder, 0.0, False, program.parent)
    busy = [subprocess.Popen([sys.executable, "-c", HOG]) for _ in range(hogs)]
    try:
        client = await rig.ready()
        await asyncio.sleep(1.0)  # past start-up: the worker's imports done (a first load right away waits for them)
        ours, theirs = [], []
        for _ in range(rounds):
            start = time.perf_counter()
            await client.call("load", {"path": str(program.resolve())}, timeout=120)
            ours.append(time.perf_counter() - start)
            theirs.append(gcodeparser_once(program))
        assert (await client.call("status"))["state"] == "ready"
        await client.close()
        return min(ours), min(theirs)
    finally:
        for hog in busy:
            hog.kill()
            hog.wait()
        rig.close()


def child(path: Path) -> None:
    """Plan ``path`` (no tension check: it keeps nothing) and print the peak RSS in KiB."""
    logging.disable(logging.WARNING)
    seconds, report = plan_once(path, tension=False)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    print(json.dumps({"rss_kib": rss, "seconds": seconds, "lines": report["lines"]}))


def peak_rss(path: Path) -> dict[str, float]:
    out = subprocess.run([sys.executable, "-m", "bench.gcode", "--child", str(path)], cwd=ROOT, check=True,
                         capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])  # type: ignore[no-any-return]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--copies", type=int, default=50)
    parser.add_argument("--smoke", action="store_true", help="tiny sizes: that it runs, not its figures")
    parser.add_argument("--child", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args.child)
        return
    logging.disable(logging.WARNING)
    with tempfile.TemporaryDirectory() as folder:
        program = BENCHY
        if args.smoke:
            args.rounds, args.copies = 1, 2
            program = Path(folder) / "benchy_head.gcode"
            program.write_bytes(b"".join(BENCHY.open("rb").readlines()[:5000]))
        throughput(program, args.rounds)
        memory(program, args.copies, Path(folder))
        for hogs in (0,) if args.smoke else (0, 2):  # smoke: one tetherd start, not two
            ours, theirs = asyncio.run(load_times(program, args.rounds, hogs))
            print(f"  load to ready in tetherd, {'quiet' if not hogs else f'{hogs} CPU hogs'}:"
                  f"{' ' * (17 if not hogs else 13)}{ours:>10.3f} s    gcodeparser parse only {theirs:.3f} s: "
                  f"{theirs / ours:.2f}x  (target <= 0.25 s quiet, the same ratio under load)")


def throughput(program: Path, rounds: int) -> None:
    lines = sum(1 for _ in program.open("rb"))
    ours, theirs, full = [], [], []
    for _ in range(rounds):
        ours.append(plan_once(program, tension=False)[0])
        theirs.append(gcodeparser_once(program))
        full.append(plan_once(program, tension=True)[0])
    best_ours, best_theirs, best_full = min(ours), min(theirs), min(full)
    print(f"G-code preflight on {program.name} ({lines:,} lines), best of {rounds} interleaved rounds")
    print(f"  tether plan (parse, plan, 9 cables at 250 Hz): {lines / best_ours:>10,.0f} lines/s  ({best_ours:.3f} s)")
    print(f"  gcodeparser, parse only:                       {lines / best_theirs:>10,.0f} lines/s  "
          f"({best_theirs:.3f} s)")
    print(f"  ratio, tether end to end / gcodeparser parse:  {best_theirs / best_ours:>10.2f}x  (target >= 3x)")
    print(f"  with the tension check too (all of `plan`):    {lines / best_full:>10,.0f} lines/s  ({best_full:.3f} s): "
          f"{best_theirs / best_full:.2f}x  (target >= 1x)")


def memory(program: Path, copies: int, folder: Path) -> None:
    big = folder / f"{program.stem}_x{copies}.gcode"
    data = program.read_bytes()
    with big.open("wb") as f:
        for _ in range(copies):
            f.write(data)
    one, many = peak_rss(program), peak_rss(big)
    growth = (many["rss_kib"] - one["rss_kib"]) / 1024
    print(f"  peak RSS, 1x: {one['rss_kib'] / 1024:.1f} MiB; {copies}x ({many['lines']:,} lines, "
          f"{many['seconds']:.0f} s): {many['rss_kib'] / 1024:.1f} MiB; growth {growth:+.1f} MiB (target <= 20)")


if __name__ == "__main__":
    main()
