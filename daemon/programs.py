"""Which program files `load` may read: regular files under the configured folders, nothing else.

The daemon may run with more rights than the client that names a file, so a path is checked before any planner
opens it: `../` that leads out of the folders, a symlink that points out of them, and anything but a regular file
(a device, a FIFO that would block the reader, a folder) are refused, each with its own message. The planner then
gets the resolved path, which has no symlink left in it.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

from tether.protocol.errors import ErrorCode, RpcError


def program_dirs(configured: list[str], settings_source: str) -> list[Path]:
    """The folders in force: relative ones are taken from the settings file's folder; none means that folder."""
    base = Path(os.path.abspath(settings_source)).parent
    return [Path(os.path.realpath(base / folder)) for folder in configured] or [Path(os.path.realpath(base))]


def _under(path: str, folders: list[Path]) -> bool:
    return any(Path(path).is_relative_to(folder) for folder in folders)


def checked_program(requested: str, folders: list[Path], max_bytes: int | None = None) -> str:
    """The real path of ``requested`` if `load` may read it; RpcError (forbidden, not found, or over
    ``max_bytes``) otherwise.

    A relative path is taken from the first folder.
    """
    joined = os.path.join(folders[0], requested)  # an absolute ``requested`` replaces folders[0]
    allowed = ", ".join(map(str, folders))
    data = {"field": "path", "program_dirs": [str(f) for f in folders]}
    if not _under(os.path.normpath(joined), folders):
        raise RpcError(ErrorCode.FORBIDDEN, f"{requested}: outside the program folders ({allowed}); set "
                       "server.program_dirs to allow another folder", data)
    real = os.path.realpath(joined)
    if not _under(real, folders):
        raise RpcError(ErrorCode.FORBIDDEN, f"{requested}: a symlink leads out of the program folders to {real}",
                       data)
    try:
        info = os.stat(real)
    except OSError as exc:
        raise RpcError(ErrorCode.NOT_FOUND, f"{requested}: {exc.strerror}", {"field": "path"}) from None
    mode = info.st_mode
    if not stat.S_ISREG(mode):
        kind = ("a device file" if stat.S_ISCHR(mode) or stat.S_ISBLK(mode) else "a folder" if stat.S_ISDIR(mode)
                else "a FIFO" if stat.S_ISFIFO(mode) else "a socket" if stat.S_ISSOCK(mode) else "not a file")
        raise RpcError(ErrorCode.FORBIDDEN, f"{requested}: is {kind}, not a regular file", data)
    if max_bytes is not None and info.st_size > max_bytes:
        raise RpcError(ErrorCode.JOB_ERROR, f"{requested}: {_size(info.st_size)} is over server.max_program_bytes "
                       f"({_size(max_bytes)}); raise it in the settings to load larger programs",
                       {"field": "path", "size_bytes": info.st_size, "max_program_bytes": max_bytes})
    return real


def _size(n: int) -> str:
    for unit, scale in (("GiB", 1 << 30), ("MiB", 1 << 20), ("KiB", 1 << 10)):
        if n >= scale:
            return f"{n / scale:.1f} {unit}"
    return f"{n} bytes"
