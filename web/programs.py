"""The program files a page may pick to load: those in tetherd's program folders (``server.program_dirs``, taken
as tetherd takes them), listed by tether-web, which runs on the same machine. tetherd checks the chosen path again
when it loads it, so the list only saves the operator typing paths.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from tether.daemon.programs import program_dirs

#: The most files listed (a folder of thousands of G-code files is cut, and the reply says so).
MAX_FILES = 500
#: How deep below each folder files are listed.
MAX_DEPTH = 3


def folders_of(settings_reply: dict[str, Any]) -> list[Path]:
    """The folders tetherd loads programs from, from its ``settings.get`` reply."""
    server = settings_reply["settings"].get("server", {})
    return program_dirs(list(server.get("program_dirs", [])), settings_reply["source"])


def list_programs(folders: list[Path], suffixes: tuple[str, ...], limit: int = MAX_FILES) -> dict[str, Any]:
    """Files ending in one of ``suffixes`` under ``folders`` (hidden ones skipped, folder links not followed),
    sorted by folder and name; a folder that cannot be read is named in ``errors``."""
    files: list[dict[str, str]] = []
    errors: list[str] = []
    truncated = False
    for folder in folders:
        found: list[Path] = []
        try:
            _walk(folder, suffixes, MAX_DEPTH, found)
        except OSError as exc:
            errors.append(f"{folder}: {exc.strerror}")
        for path in sorted(found):
            if len(files) == limit:
                truncated = True
                break
            files.append({"path": str(path), "name": str(path.relative_to(folder)), "folder": str(folder)})
    return {"folders": [str(f) for f in folders], "files": files, "truncated": truncated, "errors": errors}


def _walk(folder: Path, suffixes: tuple[str, ...], depth: int, found: list[Path]) -> None:
    with os.scandir(folder) as entries:
        for entry in entries:
            if entry.name.startswith("."):
                continue
            if entry.is_dir(follow_symlinks=False):
                if depth > 1:
                    try:
                        _walk(Path(entry.path), suffixes, depth - 1, found)
                    except OSError:
                        continue  # an unreadable subfolder hides only itself
            elif entry.name.lower().endswith(suffixes) and entry.is_file():
                found.append(Path(entry.path))
