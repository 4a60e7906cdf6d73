"""Benchmark: ``tetherd --sim`` on printer9 from exec to READY=1, and what that time is made of.

    .venv/bin/python -m bench.startup [--rounds N] [--smoke]

Round after round (so that all see the same load): a fresh tetherd with NOTIFY_SOCKET set, timed from its exec to
the READY=1 datagram (systemd's own readiness signal), and beside it, as peers in the same run, the import of each
of tetherd's processes alone (``python -c "import MODULE"``: the soft side, the core, the simulators, the preflight
worker) and a bare ``python -c pass``. tetherd starts its children before it imports the rest of itself, so its
floor is about the longest of those imports plus opening the devices, not their sum; the printout shows both.
Medians of wall time. ``--smoke`` runs one round.
"""

from __future__ import annotations

import argparse
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
TARGET_S = 1.0
MODULES = {
    "tetherd (soft side)": "tether.daemon.tetherd",
    "core": "tether.daemon.core",
    "simulators": "tether.daemon.simulator_process",
    "preflight worker": "tether.daemon.worker",
}


def time_to_ready(folder: Path) -> float:
    notify = folder / "notify"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as listener:
        listener.bind(str(notify))
        listener.settimeout(60.0)
        env = {**os.environ, "NOTIFY_SOCKET": str(notify), "STATE_DIRECTORY": str(folder)}
        started = time.monotonic()
        with (folder / "tetherd.log").open("wb") as log:
            daemon = subprocess.Popen([sys.executable, "-m", "tether.daemon.main", "--sim", "--config",
                                       str(REPO / "examples" / "printer9.toml"), "--socket", str(folder / "s.sock")],
                                      stdout=log, stderr=log, env=env)
        try:
            while b"READY=1" not in listener.recv(4096):
                pass
            return time.monotonic() - started
        finally:
            daemon.terminate()
            daemon.wait(30)
            notify.unlink()


def time_of(argv: list[str]) -> float:
    started = time.monotonic()
    subprocess.run(argv, check=True)
    return time.monotonic() - started


def main(rounds: int) -> None:
    ready: list[float] = []
    imports: dict[str, list[float]] = {name: [] for name in MODULES}
    bare: list[float] = []
    for _ in range(rounds):
        with tempfile.TemporaryDirectory(prefix="tb") as folder:
            ready.append(time_to_ready(Path(folder)))
        for name, module in MODULES.items():
            imports[name].append(time_of([sys.executable, "-c", f"import {module}"]))
        bare.append(time_of([sys.executable, "-c", "pass"]))
    median = {name: statistics.median(values) for name, values in imports.items()}
    longest, total = max(median.values()), sum(median.values())
    ready_s = statistics.median(ready)
    print(f"tetherd --sim printer9, exec to READY=1, median of {rounds}: {ready_s:.3f} s (target <= {TARGET_S:g} s "
          f"quiet)")
    for name, value in median.items():
        print(f"  import of the {name + ':':<22} {value:.3f} s")
    print(f"  python -c pass:                      {statistics.median(bare):.3f} s")
    print(f"  READY / the longest import: {ready_s / longest:.2f}x; the imports one after another would take "
          f"{total:.3f} s ({ready_s / total:.2f}x of READY)")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--smoke", action="store_true", help="one round, to check that the benchmark works")
    args = parser.parse_args()
    main(1 if args.smoke else args.rounds)
