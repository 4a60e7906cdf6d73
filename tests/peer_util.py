"""Talk to tetherd as another user: a forked child drops to that uid, gid and groups (the test runs as root), so
the daemon's SO_PEERCRED sees a real other peer. A fork needs no interpreter the other user can execute."""

from __future__ import annotations

import grp
import json
import os
import select
import socket
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from tests.e2e_util import Daemon, StartDaemon, printer9_sweep_text

NOBODY = 65534  # uid nobody and gid nogroup on Debian-like systems
needs_root = pytest.mark.skipif(os.geteuid() != 0, reason="connecting as another user needs root")


class Child:
    """A forked child running ``body`` with other credentials; ``result`` waits for what it returned."""

    def __init__(self, uid: int, gid: int, groups: list[int], body: Callable[[], Any]) -> None:
        self.uid = uid
        read_end, write_end = os.pipe()
        self.pid = os.fork()
        if self.pid == 0:  # the child: never returns into pytest
            status = 0
            try:
                os.close(read_end)
                if os.geteuid() == 0:
                    os.setgroups(groups)
                    os.setgid(gid)
                    os.setuid(uid)
                out = json.dumps({"ok": body()})
            except BaseException as exc:
                out, status = json.dumps({"error": f"{type(exc).__name__}: {exc}"}), 1
            with os.fdopen(write_end, "w") as pipe:
                pipe.write(out)
            os._exit(status)
        os.close(write_end)
        self._pipe = os.fdopen(read_end)

    def done(self) -> bool:
        return select.select([self._pipe], [], [], 0)[0] != []

    def result(self) -> Any:
        """What ``body`` returned; raises AssertionError with the child's message when it raised."""
        text = self._pipe.read()
        self._pipe.close()
        os.waitpid(self.pid, 0)
        result = json.loads(text) if text else {"error": "the child died without a word"}
        if "error" in result:
            raise AssertionError(f"the child as uid {self.uid} failed: {result['error']}")
        return result["ok"]


def as_user(uid: int, gid: int, groups: list[int], body: Callable[[], Any]) -> Any:
    """Run ``body`` in a child process with those credentials and return its JSON-able result."""
    return Child(uid, gid, groups, body).result()


def connect_as(path: str, uid: int, gid: int, timeout_s: float) -> socket.socket:
    """A connection whose peer credentials are uid/gid, made by this (root) process with its effective ids
    switched for the connect() only: SO_PEERCRED records them then. The rest of the process stays root, so it
    can still read what root's files hold (the interpreter's lazily imported modules)."""
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.settimeout(timeout_s)
    if os.geteuid() != 0 or uid == 0:
        sock.connect(path)
        return sock
    groups = os.getgroups()
    os.setgroups([gid])
    os.setegid(gid)
    os.seteuid(uid)
    try:
        sock.connect(path)
    finally:
        os.seteuid(0)
        os.setegid(0)
        os.setgroups(groups)
    return sock


def calls(path: str, requests: list[tuple[str, dict[str, Any]]], *, timeout_s: float = 10.0) -> list[dict[str, Any]]:
    """Send each request on one connection and return the replies in order (notifications skipped)."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
        sock.settimeout(timeout_s)
        sock.connect(path)
        reader = sock.makefile("rb")
        replies = []
        for i, (method, params) in enumerate(requests):
            sock.sendall(json.dumps({"jsonrpc": "2.0", "id": i, "method": method, "params": params}).encode()
                         + b"\n")
            while True:
                message = json.loads(reader.readline())
                if message.get("method") != "notify":
                    break
            replies.append(message)
        return replies


def shared_socket_dir() -> Path:
    """A folder in /tmp that another user may traverse (pytest's own tmp folders are root's only)."""
    folder = Path(tempfile.mkdtemp(prefix="tacc", dir="/tmp"))
    folder.chmod(0o711)
    return folder


def start_shared(tetherd: StartDaemon, server: str, machine: str | None = None) -> Daemon:
    """A daemon whose socket (0660, group nogroup, in a folder of its own) another user can reach; ``server`` is
    more of its [server] table, ``machine`` the rest of its settings (printer9 by default)."""
    folder = shared_socket_dir()
    config = (machine or printer9_sweep_text()) + \
        f'\n[server]\nsocket_group = "{grp.getgrgid(NOBODY).gr_name}"\n{server}\n'
    daemon = tetherd(config_text=config, socket_path=str(folder / "t.sock"))
    daemon.cleanup.append(folder)
    return daemon
