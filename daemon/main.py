"""``tetherd [--config FILE] [--socket PATH] [--sim]``: the daemon's command line."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import os
import socket
from pathlib import Path

from tether.daemon.access import group_id
from tether.daemon.activation import ActivationError, passed_socket
from tether.daemon.corelink import CoreGone, EarlyLaunch, spawn_core
from tether.daemon.logs import setup_logging
from tether.daemon.server import SocketGroupRefused, SocketInUse, bind_unix_socket, lock_socket_path
from tether.daemon.service import Service
from tether.daemon.settings import Settings, SettingsError, load_settings
from tether.daemon.simulator_process import SimulatorProcess
from tether.daemon.transports.base import TransportError
from tether.protocol.client import default_socket_path

log = logging.getLogger("tether.daemon")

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
    listener = setup_logging("INFO")
    try:
        return _run(args)
    finally:
        listener.stop()


def _run(args: argparse.Namespace) -> int:
    try:
        settings = load_settings(Path(args.config))
    except SettingsError as exc:
        log.error("invalid settings: %s", exc)
        return 2
    logging.getLogger("tether").setLevel(settings.logging.level)
    if args.realtime is not None:
        settings = settings.model_copy(update={"loop": settings.loop.model_copy(
            update={"realtime_priority": args.realtime})})
    try:
        sock = passed_socket()
    except ActivationError as exc:
        log.error("socket activation: %s", exc)
        return 2
    path, lock = None, None
    if sock is not None:  # the socket file belongs to tetherd.socket: it stays for the next start
        log.info("serving the socket systemd passed: %s", sock.getsockname() or "(unnamed)")
    else:
        path = args.socket or default_socket_path()
        group = group_id(settings.server.socket_group) if settings.server.socket_group else None
        try:
            lock = lock_socket_path(path)
            sock = bind_unix_socket(path, 0o660, group)
        except SocketInUse as exc:
            log.error("%s", exc)
            return 1
        except SocketGroupRefused as exc:  # a setting, which a restart cannot fix
            log.error("server.socket_group: %s", exc)
            return 2
    try:
        if settings.loop.uvloop:
            import uvloop

            asyncio.set_event_loop_policy(uvloop.EventLoopPolicy())
        asyncio.run(_serve(settings, args.config, sock, args.sim))
    except SettingsError as exc:  # a simulator that would not start
        log.error("%s", exc)
        return 2
    except (TransportError, CoreGone) as exc:  # a device or the core that cannot start: say why, no traceback
        log.error("cannot start: %s", exc)
        return 1
    finally:
        sock.close()
        if path is not None and lock is not None:
            # The socket goes; the lock file stays (removing it would race a daemon starting right now).
            with contextlib.suppress(FileNotFoundError):
                os.unlink(path)
            os.close(lock)
    log.info("tetherd stopped")
    return 0


async def _serve(settings: Settings, source: str, sock: socket.socket, sim: bool) -> None:
    # The core's process starts now, so its imports run while the simulators start; it waits for its settings.
    early_core = EarlyLaunch(await spawn_core(settings))
    simulators = SimulatorProcess() if sim else None  # the simulated devices run in a process of their own
    try:
        if simulators is not None:
            prepared = await simulators.prepare(settings, source)
            await simulators.commit(prepared)
            settings = prepared.settings
        await Service(settings, source, simulators=simulators, launch_core=early_core).run(sock)
    finally:
        await early_core.discard()
        if simulators is not None:  # after the service closed its transports: the devices were left idle
            await simulators.stop()


if __name__ == "__main__":
    raise SystemExit(main())
