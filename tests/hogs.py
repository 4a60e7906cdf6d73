"""``python -m tests.hogs [-n N] -- COMMAND...``: run COMMAND while N CPU-bound processes (nice 0) keep every core
busy, as a controller that is never quiet would; exit with COMMAND's status. ``make test-loaded`` runs the
end-to-end and hardware-in-loop tests this way."""

from __future__ import annotations

import argparse
import subprocess
import sys

HOG = "while True: pass"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tests.hogs", description=__doc__)
    parser.add_argument("-n", "--hogs", type=int, default=2, help="CPU-bound processes to run (default 2)")
    parser.add_argument("command", nargs=argparse.REMAINDER, help="the command, after --")
    args = parser.parse_args(argv)
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command:
        parser.error("give the command to run after --")
    hogs = [subprocess.Popen([sys.executable, "-c", HOG]) for _ in range(args.hogs)]
    try:
        return subprocess.call(command)
    finally:
        for hog in hogs:
            hog.kill()
            hog.wait()


if __name__ == "__main__":
    raise SystemExit(main())
