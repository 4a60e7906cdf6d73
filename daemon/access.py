"""Who may do what: the peer's credentials, taken from the kernel when it connects, against the settings.

Levels: ``control`` may call every method; ``read`` may query, subscribe and plan (methods whose MethodSpec
says access="read"); ``none`` may call nothing. Root and the daemon's own user always have control (root can
stop the daemon or edit its settings anyway). Everyone else gets what ``server.control_*`` / ``server.read_*``
name, by user or by any of the groups the peer's process had when it connected, else ``server.others``.
"""

from __future__ import annotations

import asyncio
import grp
import logging
import os
import pwd
import socket
import struct
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

log = logging.getLogger(__name__)

if TYPE_CHECKING:
    from tether.daemon.settings import ServerSection

Level = Literal["none", "read", "control"]
RANK: dict[str, int] = {"none": 0, "read": 1, "control": 2}

#: getsockopt(SOL_SOCKET, SO_PEERGROUPS) (Linux 4.13+): the peer's supplementary groups at connect time.
SO_PEERGROUPS = 59
_UCRED = struct.Struct("3i")  # struct ucred: pid, uid, gid
_GID = struct.Struct("I")


@dataclass(frozen=True)
class Peer:
    pid: int
    uid: int
    gid: int
    groups: frozenset[int]

    @classmethod
    def of(cls, sock: socket.socket) -> Peer:
        """The credentials of the process at the other end of a connected Unix socket (SO_PEERCRED)."""
        pid, uid, gid = _UCRED.unpack(sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, _UCRED.size))
        return cls(pid, uid, gid, frozenset({gid, *_peer_groups(sock, uid, gid)}))

    @classmethod
    def of_connection(cls, writer: asyncio.StreamWriter, socket_name: str) -> Peer | None:
        """The peer of an accepted connection; None (the connection closed, and logged) when the kernel gives no
        credentials, for a socket that serves no anonymous peer."""
        try:
            return cls.of(writer.get_extra_info("socket"))
        except OSError as exc:
            log.warning("%s: refusing a connection without peer credentials: %s", socket_name, exc)
            writer.close()
            return None

    @classmethod
    def myself(cls) -> Peer:
        """This process (an in-process caller, as in tests)."""
        return cls(os.getpid(), os.getuid(), os.getgid(), frozenset({os.getgid(), *os.getgroups()}))

    def describe(self) -> str:
        try:
            name = pwd.getpwuid(self.uid).pw_name
        except KeyError:
            name = "no user name"
        return f"uid {self.uid} ({name}), pid {self.pid}"


def _peer_groups(sock: socket.socket, uid: int, gid: int) -> list[int]:
    size = 64
    while size <= 1 << 16:
        try:
            raw = sock.getsockopt(socket.SOL_SOCKET, SO_PEERGROUPS, size * _GID.size)
        except OSError as exc:
            if exc.errno == 34:  # ERANGE: more groups than the buffer holds
                size *= 4
                continue
            break  # an older kernel: fall back to the user database
        return [g for (g,) in _GID.iter_unpack(raw)]
    try:
        return os.getgrouplist(pwd.getpwuid(uid).pw_name, gid)
    except KeyError:
        return []


def user_id(name: str) -> int:
    """A user name or a numeric uid; ValueError when this host has no such user."""
    return _numeric_or(name, lambda n: pwd.getpwnam(n).pw_uid, "user")


def group_id(name: str) -> int:
    """A group name or a numeric gid; ValueError when this host has no such group."""
    return _numeric_or(name, lambda n: grp.getgrnam(n).gr_gid, "group")


def _numeric_or(name: str, lookup: Callable[[str], int], kind: str) -> int:
    if name.isdigit():
        return int(name)
    try:
        return lookup(name)
    except KeyError:
        raise ValueError(f"no {kind} {name!r} on this host") from None


@dataclass(frozen=True)
class AccessPolicy:
    control_uids: frozenset[int]
    control_gids: frozenset[int]
    read_uids: frozenset[int]
    read_gids: frozenset[int]
    others: Level
    own_uid: int

    @classmethod
    def from_settings(cls, server: ServerSection) -> AccessPolicy:
        return cls(frozenset(map(user_id, server.control_users)), frozenset(map(group_id, server.control_groups)),
                   frozenset(map(user_id, server.read_users)), frozenset(map(group_id, server.read_groups)),
                   server.others, os.getuid())

    def is_operator(self, peer: Peer) -> bool:
        """Root or the daemon's own user: always control, and held to no per-user connection budget."""
        return peer.uid in (0, self.own_uid)

    def level(self, peer: Peer) -> Level:
        if self.is_operator(peer) or peer.uid in self.control_uids or peer.groups & self.control_gids:
            return "control"
        if peer.uid in self.read_uids or peer.groups & self.read_gids:
            return "read"
        return self.others


def allows(level: Level, needs: str) -> bool:
    return RANK[level] >= RANK[needs]
