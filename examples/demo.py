"""``make demo`` (and ``demo-spider``, ``demo-lidar``, ``demo-drone``): start tetherd on a simulated machine, load
a program, run it with the live progress bar, run any ``--then`` commands (such as ``lidar plot``), and stop the
daemon cleanly. A G-code program is preflighted first (``tetherctl plan``), as a user would. Everything goes
through the real loop, socket protocol and state machine.

``--step "ARGS"`` (repeated) runs those tetherctl commands instead, in order; ``--step "sleep S"`` waits (``make
demo-spider`` drives the walking robot this way). ``--web`` starts tether-web beside the daemon (read-only
unless it can make a control token beside the socket) and prints the page's URL."""

from __future__ import annotations

import argparse
import os
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

BIN = Path(sys.executable).parent


def tetherctl(socket: str, *args: str) -> int:
    return subprocess.run([str(BIN / "tetherctl"), "--socket", socket, *args], check=False).returncode


def wait_for_daemon(socket: str, daemon: subprocess.Popen[bytes], timeout_s: float = 15.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if daemon.poll() is not None:
            raise SystemExit(f"tetherd exited with code {daemon.returncode} before it was ready")
        probe = subprocess.run([str(BIN / "tetherctl"), "--socket", socket, "ping"], capture_output=True, check=False)
        if probe.returncode == 0:
            return
        time.sleep(0.1)
    raise SystemExit(f"tetherd did not answer on {socket} within {timeout_s:g} s")


def start_web(socket: str) -> subprocess.Popen[bytes]:
    """tether-web for the demo's daemon, with a fresh control token beside the socket; prints the page's URL."""
    folder = Path(socket).parent
    url_file = folder / "web-url"
    url_file.unlink(missing_ok=True)
    with (folder / "tether-web.log").open("wb") as log:
        web = subprocess.Popen([str(BIN / "tether-web"), "--socket", socket, "--port", "0", "--url-file",
                                str(url_file), "--control-token-file", str(folder / "web-token"), "--make-token"],
                               stdout=log, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 15.0
    while not (url_file.exists() and url_file.read_text().strip()):
        if web.poll() is not None or time.monotonic() > deadline:
            raise SystemExit(f"tether-web did not start; see {folder / 'tether-web.log'}")
        time.sleep(0.1)
    print(f"\nlive 3D view and panel: {url_file.read_text().strip()}\n")
    return web


def allow_programs(config: Path, copy: Path, steps: list[list[str]]) -> Path:
    """A copy of the settings that lets ``load`` read the programs these steps load (tetherd reads programs only
    from the folders its settings allow; by default, the settings file's own)."""
    folders = {str(config.resolve().parent)}
    folders |= {str(Path(step[1]).resolve().parent) for step in steps if step[0] == "load" and len(step) > 1}
    listed = ", ".join(f'"{folder}"' for folder in sorted(folders))
    copy.write_text(config.read_text(encoding="utf-8") + f"\n[server]\nprogram_dirs = [{listed}]\n",
                    encoding="utf-8")
    return copy


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--config", required=True)
    parser.add_argument("--program", help="load this program and run it (the default steps)")
    parser.add_argument("--step", action="append", default=[], help="a tetherctl command line, or 'sleep S'")
    parser.add_argument("--socket", required=True)
    parser.add_argument("--speed", help="speed factor for the job (as M220); default: the program's own pace")
    parser.add_argument("--then", action="append", default=[], metavar="COMMAND",
                        help="a tetherctl command to run after the job, such as 'lidar plot scan.png' (repeatable)")
    parser.add_argument("--web", action="store_true", help="serve the live 3D view and panel (tether-web) too")
    args = parser.parse_args()
    if args.step:
        steps = [shlex.split(step) for step in args.step]
    elif args.program:
        preflight = [["plan", args.program, "--config", args.config]] if args.program.endswith(".gcode") else []
        speed = [["speed", args.speed]] if args.speed else []
        steps = [*preflight, ["load", args.program], *speed, ["start", "--follow"], ["status"],
                 *(shlex.split(command) for command in args.then)]
    else:
        parser.error("give --program or --step")
    os.makedirs(os.path.dirname(args.socket), exist_ok=True)
    log_path = Path(args.socket).with_name("tetherd.log")
    config = allow_programs(Path(args.config), Path(args.socket).with_name("settings.toml"), steps)
    print(f"starting tetherd --sim --config {config} (from {args.config}; log: {log_path})")
    with log_path.open("wb") as log:
        # The demo's job journal stays beside its socket, not in the user's state directory.
        env = {**os.environ, "STATE_DIRECTORY": os.path.dirname(os.path.abspath(args.socket))}
        daemon = subprocess.Popen([str(BIN / "tetherd"), "--sim", "--config", str(config), "--socket", args.socket],
                                  stdout=log, stderr=subprocess.STDOUT, env=env)
    web: subprocess.Popen[bytes] | None = None
    try:
        wait_for_daemon(args.socket, daemon)
        if args.web:
            web = start_web(args.socket)
        result = 0
        for step in steps:
            if step[0] == "sleep":
                print(f"\n(waiting {step[1]} s)")
                time.sleep(float(step[1]))
                continue
            print(f"\n$ tetherctl {' '.join(step)}")
            result = tetherctl(args.socket, *step)
            if result != 0:
                print(f"tetherctl {step[0]} failed with exit code {result}")
                break
        if web is not None and sys.stdin.isatty():
            input("\nthe page stays live: press Enter to stop the demo ")
    finally:
        if web is not None:
            web.terminate()
            web.wait(timeout=10)
        daemon.send_signal(signal.SIGTERM)
        stopped = daemon.wait(timeout=30)
    print(f"\ntetherd stopped (exit code {stopped})")
    if stopped != 0:
        print(log_path.read_text(errors="replace")[-2000:])
    return result or stopped

if __name__ == "__main__":
    raise SystemExit(main())
