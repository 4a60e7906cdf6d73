"""Benchmark: ``tetherctl status`` from process start to printed reply, against a minimal Python client.

    .venv/bin/python -m bench.cli [--rounds N] [--smoke]

Starts ``tetherd --sim`` on examples/printer9.toml, then times, as separate processes of the same interpreter, in
turn round after round (so that both see the same load): ``tetherctl status`` (the installed script) and a minimal
client (``import socket, json``: connect, send the status request, print the reply), and ``tetherctl --help``
beside ``python -c pass``. Prints the medians of wall time and of the CPU time each process used (the steadier
figure on a loaded machine), their ratios (target: tetherctl status <= 2x the minimal client in wall time),
and what tetherctl status imports that the minimal client does not, with ``python -X importtime``'s figures.
Bytecode caching is on for them whatever the environment says (an installed tetherctl has its modules
compiled), and each command runs once before the timing. ``--smoke`` runs 3 rounds, to show the benchmark still
works.
"""

from __future__ import annotations

import argparse
import os
import resource
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
TETHERCTL = str(Path(sys.executable).parent / "tetherctl")
TARGET_RATIO = 2.0
#: The clients' environment: as a user's, with compiled modules cached (PYTHONDONTWRITEBYTECODE would make every
#: tetherctl run compile tether's sources again).
ENV = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}

MINIMAL_CLIENT = """\
import socket, json, sys
sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
sock.connect(sys.argv[1])
sock.sendall(json.dumps({"jsonrpc": "2.0", "id": 1, "method": "status", "params": {}}).encode() + b"\\n")
data = b""
while not data.endswith(b"\\n"):
    data += sock.recv(65536)
print(json.dumps(json.loads(data)["result"], indent=2))
"""


def start_daemon(folder: Path) -> tuple[subprocess.Popen[bytes], str]:
    path = str(folder / "tether.sock")
    log = (folder / "tetherd.log").open("wb")
    daemon = subprocess.Popen([sys.executable, "-m", "tether.daemon.main", "--sim", "--config",
                               str(REPO / "examples" / "printer9.toml"), "--socket", path],
                              stdout=log, stderr=log, env={**os.environ, "STATE_DIRECTORY": str(folder)})
    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline:
        if daemon.poll() is not None:
            raise SystemExit(f"tetherd exited with {daemon.returncode}; see {folder / 'tetherd.log'}")
        try:
            with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as probe:
                probe.connect(path)
            return daemon, path
        except OSError:
            time.sleep(0.1)
    daemon.kill()
    raise SystemExit("tetherd did not come up within 30 s")


def cpu_s() -> float:
    used = resource.getrusage(resource.RUSAGE_CHILDREN)
    return used.ru_utime + used.ru_stime


def timed_ms(command: list[str]) -> tuple[float, float]:
    """(wall, CPU) milliseconds of one run of ``command``, from process start to exit."""
    cpu, start = cpu_s(), time.perf_counter()
    subprocess.run(command, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=ENV)
    return (time.perf_counter() - start) * 1e3, (cpu_s() - cpu) * 1e3


def extra_imports(socket_path: str, top: int = 10) -> list[tuple[str, int, int]]:
    """The modules tetherctl status imports that the minimal client does not, costliest first: (name, self us,
    cumulative us) of ``-X importtime``, the best of 5 runs."""

    def imports(command: list[str]) -> dict[str, tuple[int, int]]:
        done = subprocess.run([sys.executable, "-X", "importtime", *command], check=True, capture_output=True,
                              text=True, env=ENV)
        found: dict[str, tuple[int, int]] = {}
        for line in done.stderr.splitlines():
            if line.startswith("import time:") and "cumulative" not in line:
                own, cumulative, name = line.removeprefix("import time:").split("|")
                found[name.strip()] = (int(own), int(cumulative))
        return found

    runs = [imports([TETHERCTL, "--socket", socket_path, "status"]) for _ in range(5)]
    theirs = imports(["-c", MINIMAL_CLIENT, socket_path])
    best = {name: (min(r[name][0] for r in runs), min(r[name][1] for r in runs)) for name in runs[0]
            if name not in theirs and all(name in r for r in runs)}
    return sorted(((name, *us) for name, us in best.items()), key=lambda row: -row[1])[:top]


def main(rounds: int) -> None:
    with tempfile.TemporaryDirectory(prefix="tether-bench-cli-") as folder:
        daemon, path = start_daemon(Path(folder))
        try:
            commands = {
                "minimal client (socket, json)": [sys.executable, "-c", MINIMAL_CLIENT, path],
                "tetherctl status": [TETHERCTL, "--socket", path, "status"],
                "python -c pass": [sys.executable, "-c", "pass"],
                "tetherctl --help": [TETHERCTL, "--help"],
            }
            times: dict[str, list[tuple[float, float]]] = {name: [] for name in commands}
            for command in commands.values():
                timed_ms(command)  # compiles and caches what is not yet
            for k in range(rounds):
                order = list(commands.items())
                for name, command in order if k % 2 == 0 else reversed(order):
                    times[name].append(timed_ms(command))
            extra = extra_imports(path)
        finally:
            daemon.terminate()
            daemon.wait(30)
    wall = {name: statistics.median(w for w, _ in values) for name, values in times.items()}
    cpu = {name: statistics.median(c for _, c in values) for name, values in times.items()}
    print(f"process start to exit, {rounds} rounds in turn   wall p50   wall min    CPU p50")
    for name, values in times.items():
        print(f"  {name:<32}{wall[name]:>8.1f} ms{min(w for w, _ in values):>8.1f} ms{cpu[name]:>8.1f} ms")

    def ratios(ours: str, peer: str) -> str:
        return f"{wall[ours] / wall[peer]:.2f}x wall, {cpu[ours] / cpu[peer]:.2f}x CPU"

    verdict = "within" if wall["tetherctl status"] <= TARGET_RATIO * wall["minimal client (socket, json)"] else "over"
    print(f"  tetherctl status / minimal client: {ratios('tetherctl status', 'minimal client (socket, json)')} "
          f"({verdict} the {TARGET_RATIO:g}x target)")
    print(f"  tetherctl --help / python -c pass: {ratios('tetherctl --help', 'python -c pass')}")
    print("what tetherctl status imports beyond the minimal client (python -X importtime, best of 5):")
    print(f"  {'module':<36}{'self':>9}{'cumulative':>13}")
    for name, own, cumulative in extra:
        print(f"  {name:<36}{own / 1e3:>6.1f} ms{cumulative / 1e3:>10.1f} ms")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=30)
    parser.add_argument("--smoke", action="store_true", help="3 rounds, to check that the benchmark works")
    args = parser.parse_args()
    main(3 if args.smoke else args.rounds)
