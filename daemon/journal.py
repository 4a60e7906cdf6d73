"""The job journal: a job's progress made durable, so a crash or a power loss loses nothing.

One file, replaced whole and atomically: written to a temporary file beside it, flushed to disk (fsync), renamed
over the old one, and the directory synced, so the file on disk is always either the old record or the new one.
Each record is framed by a header line that carries the length and SHA-256 of the body and a footer line: a torn
or corrupted file (a disk that lied about fsync, a copy cut short) is detected and reported, never half-used.

The service writes a record at a bounded rate while a job is loaded and at once on every state change; it removes
the file when the job ends (finished or stopped). At start-up, a record left behind is the interrupted job. A
program sent inline is kept in a file beside the record (``journal.program``), so an inline job resumes too.

A journal has one owner: the tetherd that holds an exclusive lock (flock) on the lock file beside it
(``journal.lock``, which names the owner's pid) for as long as it runs. A second tetherd pointed at the same journal
(the same machine name and state folder) does not touch it: it runs without a journal, saying which pid holds it.
The kernel drops the lock when its owner exits, however it exits, so a crash leaves the journal to the next start.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import logging
import os
import re
import tempfile
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError

log = logging.getLogger(__name__)

MAGIC = "tether-journal 1"
FOOTER = "end tether-journal"


class JournalError(Exception):
    """A journal file that exists but cannot be trusted; the message says why."""


def default_path(machine: str) -> Path:
    """``<machine>.journal`` in $STATE_DIRECTORY (systemd's StateDirectory=) or $XDG_STATE_HOME/tether, else
    ~/.local/state/tether: one file per machine, so that tetherds of different machines sharing a folder (a user
    running the printer and the spider) never take each other's interrupted job."""
    name = re.sub(r"[^A-Za-z0-9._-]", "_", machine) + ".journal"
    state = os.environ.get("STATE_DIRECTORY")
    if state:
        return Path(state.split(":")[0]) / name
    base = os.environ.get("XDG_STATE_HOME") or os.path.join(os.path.expanduser("~"), ".local", "state")
    return Path(base) / "tether" / name


def encode(record: dict[str, Any]) -> bytes:
    body = json.dumps(record, sort_keys=True, allow_nan=False).encode()
    digest = hashlib.sha256(body).hexdigest()
    return f"{MAGIC} {len(body)} {digest}\n".encode() + body + f"\n{FOOTER}\n".encode()


def decode(data: bytes) -> dict[str, Any]:
    head, sep, rest = data.partition(b"\n")
    parts = head.decode("ascii", "replace").rsplit(" ", 2)
    if not sep or len(parts) != 3 or parts[0] != MAGIC or not parts[1].isdigit():
        raise JournalError("not a tether journal (bad header)")
    length, digest = int(parts[1]), parts[2]
    body, tail = rest[:length], rest[length:]
    if len(body) < length or tail != f"\n{FOOTER}\n".encode():
        raise JournalError(f"torn record: {len(rest)} bytes after the header, the header promised {length} and a "
                           "footer")
    if hashlib.sha256(body).hexdigest() != digest:
        raise JournalError("corrupt record: checksum mismatch")
    try:
        record = json.loads(body)
    except ValueError as exc:
        raise JournalError(f"corrupt record: {exc}") from None
    if not isinstance(record, dict):
        raise JournalError("corrupt record: not an object")
    return record


class Journal:
    def __init__(self, path: Path) -> None:
        self.path = path
        self.writes = 0
        self._lock: int | None = None  # the lock file, open and locked while this process owns the journal
        #: Why this process keeps no journal (another process owns it), or None.
        self.disowned: str | None = None

    @property
    def lock_path(self) -> Path:
        return self.path.with_name(self.path.name + ".lock")

    def own(self) -> str | None:
        """Take the journal for this process (call once, before reading it); returns None when it is ours. If
        another process holds it, or the lock cannot be taken, returns why and leaves the journal alone from then
        on: read finds nothing, and writes, clears and set-asides do nothing."""
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            return self._disown(f"cannot lock the job journal {self.lock_path}: {exc.strerror}")
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode("ascii", "replace").strip()
            os.close(fd)
            who = f"tetherd pid {holder}" if holder.isdigit() else "another process"
            return self._disown(f"the job journal {self.path} is held by {who}: this tetherd keeps no journal, so a "
                                "crash would lose its job's progress (give it its own [journal].path)")
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._lock = fd
        return None

    def _disown(self, why: str) -> str:
        self.disowned = why
        log.error("%s", why)
        return why

    def release(self) -> None:
        """Give the journal up (at shutdown); the lock file stays, as a lock file must."""
        if self._lock is not None:
            os.close(self._lock)
            self._lock = None

    def read(self) -> dict[str, Any] | None:
        """The last record, None when there is none. Raises JournalError for a file that cannot be trusted."""
        if self.disowned:
            return None
        try:
            data = self.path.read_bytes()
        except FileNotFoundError:
            return None
        except OSError as exc:
            raise JournalError(f"{self.path}: cannot read: {exc.strerror}") from None
        try:
            return decode(data)
        except JournalError as exc:
            raise JournalError(f"{self.path}: {exc}") from None

    @property
    def program_path(self) -> Path:
        """Where an inline program (sent in the ``load`` request, not a file) is kept while its job is journaled,
        so that a restart can load it again."""
        return self.path.with_name(self.path.name + ".program")

    def write(self, record: dict[str, Any]) -> None:
        """Replace the record atomically (blocking: call it from a worker thread)."""
        if self.disowned:
            return
        self._replace(self.path, encode(record))
        self.writes += 1

    def keep_program(self, text: str) -> Path:
        """Store an inline program beside the record, atomically (blocking), before a record names it."""
        if not self.disowned:
            self._replace(self.program_path, text.encode("utf-8"))
        return self.program_path

    def clear(self) -> None:
        if self.disowned:
            return
        for path in (self.path, self.program_path):
            with contextlib.suppress(FileNotFoundError):
                path.unlink()
                self._sync_dir()

    def _replace(self, path: Path, data: bytes) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".journal-", dir=path.parent)
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
            raise
        self._sync_dir()

    def set_aside(self, why: str) -> Path:
        """Keep an untrusted file for inspection, out of the way of the next job."""
        aside = self.path.with_name(self.path.name + ".bad")
        with contextlib.suppress(FileNotFoundError):  # already gone: nothing is left to act on
            os.replace(self.path, aside)
        log.error("journal %s set aside as %s: %s", self.path, aside, why)
        return aside

    def _sync_dir(self) -> None:
        fd = os.open(self.path.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


class JobRef(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)

    name: str
    path: str


class Record(BaseModel):
    """A journal record as tetherd writes it. One that does not fit (a hand edit, another version's) is set
    aside, never acted on."""

    model_config = ConfigDict(extra="forbid", strict=True)

    machine: str
    job: JobRef
    state: str
    reason: str | None = None
    written_at: float = Field(allow_inf_nan=False)
    planner: dict[str, Any]


def checked_record(raw: dict[str, Any]) -> Record:
    """``raw`` as a Record; JournalError naming the first field that is wrong."""
    try:
        return Record.model_validate(raw)
    except ValidationError as exc:
        first = exc.errors()[0]
        field = ".".join(str(part) for part in first["loc"]) or "the record"
        raise JournalError(f"record field {field}: {first['msg']}") from None
