"""G-code preflight throughput and memory.

End to end, as ``tetherctl plan`` runs it: parse, interpret, plan with look-ahead, and the 9-cable kinematics
sampled at printer9's loop rate, on the real PrusaSlicer Benchy; beside the ``gcodeparser`` package parsing the
same file (parse only) in the same run, rounds interleaved so both see the same noise. Then the peak RSS of a
child process planning the file once and a 50x concatenation of it: memory must not grow with the file.

``python -m bench.gcode [--rounds 3] [--copies 50]``
"""

from __future__ import annotations

import argparse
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
    parser.add_argument("--child", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args.child)
        return
    logging.disable(logging.WARNING)
    lines = sum(1 for _ in BENCHY.open("rb"))
    ours, theirs, full = [], [], []
    for _ in range(args.rounds):
        ours.append(plan_once(BENCHY, tension=False)[0])
        theirs.append(gcodeparser_once(BENCHY))
        full.append(plan_once(BENCHY, tension=True)[0])
    best_ours, best_theirs, best_full = min(ours), min(theirs), min(full)
    print(f"G-code preflight on {BENCHY.name} ({lines:,} lines), best of {args.rounds} interleaved rounds")
    print(f"  tether plan (parse, plan, 9 cables at 250 Hz): {lines / best_ours:>10,.0f} lines/s  ({best_ours:.2f} s)")
    print(f"  gcodeparser, parse only:                       {lines / best_theirs:>10,.0f} lines/s  "
          f"({best_theirs:.2f} s)")
    print(f"  ratio, tether end to end / gcodeparser parse:  {best_theirs / best_ours:>10.2f}x  (target >= 2x)")
    print(f"  with the tension check too (all of `plan`):    {lines / best_full:>10,.0f} lines/s  ({best_full:.2f} s)")
    with tempfile.TemporaryDirectory() as folder:
        big = Path(folder) / f"benchy_x{args.copies}.gcode"
        data = BENCHY.read_bytes()
        with big.open("wb") as f:
            for _ in range(args.copies):
                f.write(data)
        one, many = peak_rss(BENCHY), peak_rss(big)
    growth = (many["rss_kib"] - one["rss_kib"]) / 1024
    print(f"  peak RSS, 1x: {one['rss_kib'] / 1024:.1f} MiB; {args.copies}x ({many['lines']:,} lines, "
          f"{many['seconds']:.0f} s): {many['rss_kib'] / 1024:.1f} MiB; growth {growth:+.1f} MiB (target <= 20)")


if __name__ == "__main__":
    main()
