"""tetherd once its command line is read and its first children started (tether.daemon.main): settings, the socket,
the simulators, the service."""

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
from tether.daemon.corelink import CoreGone, EarlyLaunch
from tether.daemon.server import SocketGroupRefused, SocketInUse, bind_unix_socket, lock_socket_path
from tether.daemon.service import Service
from tether.daemon.settings import Settings, SettingsError, load_settings
from tether.daemon.simulator_process import SimulatorProcess
from tether.daemon.spawn import EarlyChildren
from tether.daemon.transports.base import TransportError
from tether.daemon.worker import PreflightWorker
from tether.protocol.client import default_socket_path

log = logging.getLogger("tether.daemon")


def run(args: argparse.Namespace, early: EarlyChildren) -> int:
    try:
        return _run(args, early)
    finally:
        early.discard()


def _run(args: argparse.Namespace, early: EarlyChildren) -> int:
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
        asyncio.run(_serve(settings, args.config, sock, early))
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


async def _serve(settings: Settings, source: str, sock: socket.socket, early: EarlyChildren) -> None:
    core = EarlyLaunch(early.take_core())
    simulated = early.take_simulators()
    # The simulated devices run in a process of their own.
    simulators = SimulatorProcess(simulated) if simulated is not None else None
    try:
        if simulators is not None:
            prepared = await simulators.prepare(settings, source)
            await simulators.commit(prepared)
            settings = prepared.settings
        await Service(settings, source, simulators=simulators, launch_core=core,
                      preflight=PreflightWorker(early.take_worker())).run(sock)
    finally:
        core.discard()
        if simulators is not None:  # after the service closed its transports: the devices were left idle
            await simulators.stop()
