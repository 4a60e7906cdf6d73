"""``tetherd [--config FILE] [--socket PATH] [--sim]``: the daemon's command line.

The real-time core's process (and under ``--sim`` the simulators') starts before anything else is imported, so
that its imports run beside tetherd's own: start-up to READY takes the longest of them, not their sum.
"""

from __future__ import annotations

import argparse

from tether.daemon.logs import setup_logging
from tether.daemon.spawn import EarlyChildren

DEFAULT_CONFIG = "/etc/tether/tether.toml"


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="tetherd", description="tether motion-control daemon")
    parser.add_argument("--config", default=DEFAULT_CONFIG, help=f"settings file (default {DEFAULT_CONFIG})")
    parser.add_argument("--socket", help="Unix socket to serve (default: $TETHER_SOCKET, then /run/tether/"
                        "tether.sock, or $XDG_RUNTIME_DIR/tether.sock when not root)")
    parser.add_argument("--sim", action="store_true", help="drive simulated devices instead of real ones: each "
                        "transport's protocol simulator where it has one, else the in-process sim transport")
    parser.add_argument("--realtime", type=int, metavar="PRIORITY", help="run the real-time core SCHED_FIFO at "
                        "PRIORITY (1-99) with its memory locked, overriding loop.realtime_priority; needs "
                        "CAP_SYS_NICE or an RLIMIT_RTPRIO that allows it (systemd/realtime.conf)")
    args = parser.parse_args(argv)
    if args.realtime is not None and not 1 <= args.realtime <= 99:
        parser.error(f"--realtime takes a priority from 1 to 99, not {args.realtime}")
    return args



def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    early = EarlyChildren.start(sim=args.sim)
    listener = setup_logging("INFO")
    try:
        # Imported after the children started (the settings models, the service, numpy: most of a second).
        from tether.daemon.tetherd import run

        return run(args, early)
    finally:
        listener.stop()


if __name__ == "__main__":
    raise SystemExit(main())
