"""Helpers for the end-to-end tests: tetherd as a subprocess, raw socket connections, polling with a deadline."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Awaitable, Callable, Coroutine
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Protocol, TypeVar

import pytest

from tether.protocol.client import Client
from tether.protocol.errors import ErrorCode, RpcError

REPO = Path(__file__).resolve().parents[1]
PRINTER9 = REPO / "examples" / "printer9.toml"


def printer9_sweep_text() -> str:
    """printer9 with the joint-space sweep planner instead of G-code: the core tests drive jobs as sweeps. The
    example file keeps its planner section last, so it is cut there."""
    text = PRINTER9.read_text(encoding="utf-8")
    machine, _, _ = text.partition("\n[planner]")
    return machine + '\n[planner]\nkind = "sweep"\n\n[planner.options]\nspeed_fraction = 0.5\n'

#: How long a daemon may take to answer its first status call.
READY_TIMEOUT_S = 15.0
#: SIGTERM waits up to 10 s for a controlled stop (service.SHUTDOWN_STOP_S); give it that and some.
STOP_TIMEOUT_S = 20.0
#: Variables a daemon under test must not inherit from whatever runs the tests.
CLEARED_ENV = ("JOURNAL_STREAM", "TETHER_SOCKET", "NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID", "LISTEN_FDS",
               "LISTEN_PID", "LISTEN_FDNAMES")
#: sun_path holds 108 bytes including the terminating NUL; keep well clear of it.
MAX_SOCKET_PATH = 100

T = TypeVar("T")

#: printer9's home positions (mm): cables 1-6 low anchors, 7-9 from the top of the frame.
HOME_LOW = 1802.776
HOME_HIGH = 3354.102


# ----- the daemon --------------------------------------------------------------------------------------------


@dataclass
class Daemon:
    socket_path: str
    settings_path: Path
    stderr_path: Path
    proc: subprocess.Popen[bytes]
    stderr_file: IO[bytes]
    #: Set by a test that makes the daemon exit itself (so teardown does not call that a crash).
    exit_expected: bool = False
    cleanup: list[Path] = field(default_factory=list)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def child(self, module: str) -> int:
        """The pid of tetherd's child process running ``python -m MODULE`` (the core, the preflight worker)."""
        for entry in Path("/proc").iterdir():
            if not entry.name.isdigit():
                continue
            try:
                ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
                argv = (entry / "cmdline").read_bytes().split(b"\0")
            except (OSError, IndexError, ValueError):
                continue
            if ppid == self.pid and module.encode() in argv:
                return int(entry.name)
        raise AssertionError(f"tetherd {self.pid} has no child running {module}")

    def stderr(self) -> str:
        if not self.stderr_file.closed:  # closed at teardown, and a teardown failure's report still reads it
            self.stderr_file.flush()
        try:
            return self.stderr_path.read_text(encoding="utf-8", errors="replace")
        except FileNotFoundError:
            return ""

    def wait_for_log(self, pattern: str, timeout: float = 5.0) -> bool:
        """Whether the daemon logs ``pattern`` (a regex) within ``timeout``: its log lines reach stderr from a
        thread of their own, a moment after the event that they describe."""
        deadline = time.monotonic() + timeout
        while not re.search(pattern, self.stderr()):
            if time.monotonic() > deadline:
                return False
            time.sleep(0.02)
        return True

    def stderr_tail(self, lines: int = 200) -> str:
        return "\n".join(self.stderr().splitlines()[-lines:])

    def write_settings(self, text: str) -> None:
        """Replace the settings file atomically (as editors do), so no reload ever reads a half-written file."""
        tmp = self.settings_path.with_name(self.settings_path.name + ".tmp")
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, self.settings_path)

    def settings_text(self) -> str:
        return self.settings_path.read_text(encoding="utf-8")

    def send_signal(self, sig: signal.Signals) -> None:
        assert self.alive(), f"tetherd exited with {self.proc.returncode}:\n{self.stderr_tail()}"
        self.proc.send_signal(sig)

    def wait_exit(self, timeout: float) -> int:
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"tetherd did not exit within {timeout:g} s:\n{self.stderr_tail()}") from None

    def terminate(self) -> list[str]:
        """SIGTERM, wait, SIGKILL on timeout. Returns what went wrong (empty when it stopped cleanly)."""
        problems: list[str] = []
        if self.proc.poll() is not None:
            if not self.exit_expected:
                problems.append(f"tetherd ({self.socket_path}) exited on its own with code {self.proc.returncode}")
        else:
            self.proc.send_signal(signal.SIGTERM)
            try:
                rc = self.proc.wait(STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
                problems.append(f"tetherd ({self.socket_path}) ignored SIGTERM for {STOP_TIMEOUT_S:g} s; killed")
            else:
                if rc != 0:
                    problems.append(f"tetherd ({self.socket_path}) exited with code {rc} after SIGTERM")
                elif os.path.exists(self.socket_path):
                    problems.append(f"tetherd left its socket {self.socket_path} behind after SIGTERM")
        self.stderr_file.close()
        for path in self.cleanup:
            shutil.rmtree(path, ignore_errors=True)
        return problems


class StartDaemon(Protocol):
    """The ``tetherd`` fixture: ``tetherd(**kwargs)`` is DaemonFactory.start."""

    def __call__(self, **kwargs: Any) -> Daemon: ...


def rpc_sync(path: str, method: str, params: dict[str, Any] | None = None, timeout: float = 2.0) -> dict[str, Any]:
    """One blocking request on a fresh connection (used to probe readiness, outside any event loop)."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
        sock.settimeout(timeout)
        sock.connect(path)
        request = {"jsonrpc": "2.0", "id": 1, "method": method, "params": params or {}}
        sock.sendall(json.dumps(request).encode() + b"\n")
        buffer = b""
        while b"\n" not in buffer:
            chunk = sock.recv(1 << 16)
            if not chunk:
                raise ConnectionError("tetherd closed the connection without replying")
            buffer += chunk
    reply: dict[str, Any] = json.loads(buffer.split(b"\n", 1)[0])
    return reply


class DaemonFactory:
    """Starts daemons in their own folders under ``base`` and stops them all in ``close``."""

    def __init__(self, base: Path, on_start: Callable[[Daemon], None] | None = None) -> None:
        self.base = base
        self.on_start = on_start
        self.daemons: list[Daemon] = []

    def start(
        self,
        *,
        config: Path | None = None,
        config_text: str | None = None,
        socket_path: str | None = None,
        wait: bool = True,
        sim: bool = True,
        env: dict[str, str] | None = None,
        prefix: list[str] | None = None,
        pass_fds: tuple[int, ...] = (),
    ) -> Daemon:
        """``env`` adds variables, ``prefix`` goes before the command (a launcher), ``pass_fds`` are inherited."""
        workdir = self.base / f"d{len(self.daemons)}"
        workdir.mkdir()
        settings_path = workdir / "tether.toml"
        if config_text is None:
            config_text = printer9_sweep_text() if config is None else config.read_text(encoding="utf-8")
        settings_path.write_text(config_text, encoding="utf-8")
        cleanup: list[Path] = []
        if socket_path is None:
            socket_path = str(workdir / "s.sock")
            if len(socket_path) > MAX_SOCKET_PATH:
                short = Path(tempfile.mkdtemp(prefix="t", dir="/tmp"))
                cleanup.append(short)
                socket_path = str(short / "s.sock")
        stderr_path = workdir / "stderr.log"
        stderr_file = stderr_path.open("wb")
        command = [sys.executable, "-m", "tether.daemon.main", "--config", str(settings_path), "--socket", socket_path]
        if sim:
            command.append("--sim")
        environ = {k: v for k, v in os.environ.items() if k not in CLEARED_ENV}
        environ["STATE_DIRECTORY"] = str(workdir)  # each daemon keeps its job journal in its own folder
        proc = subprocess.Popen([*(prefix or []), *command], stdin=subprocess.DEVNULL, stdout=stderr_file,
                                stderr=stderr_file, cwd=workdir, env={**environ, **(env or {})}, pass_fds=pass_fds)
        daemon = Daemon(socket_path, settings_path, stderr_path, proc, stderr_file, cleanup=cleanup)
        self.daemons.append(daemon)
        if self.on_start is not None:
            self.on_start(daemon)
        if wait:
            wait_ready(daemon)
        return daemon

    def close(self) -> list[str]:
        problems: list[str] = []
        for daemon in self.daemons:
            problems += daemon.terminate()
        return problems


def wait_ready(daemon: Daemon, timeout: float = READY_TIMEOUT_S) -> None:
    deadline = time.monotonic() + timeout
    last: BaseException | None = None
    while time.monotonic() < deadline:
        if daemon.proc.poll() is not None:
            pytest.fail(f"tetherd exited with code {daemon.proc.returncode} before answering status:\n"
                        f"{daemon.stderr_tail()}", pytrace=False)
        try:
            reply = rpc_sync(daemon.socket_path, "status", timeout=1.0)
        except (OSError, ValueError) as exc:
            last = exc
        else:
            if "result" in reply:
                return
            last = AssertionError(f"status failed: {reply}")
        time.sleep(0.05)
    pytest.fail(f"tetherd did not answer status within {timeout:g} s (last: {last!r}):\n{daemon.stderr_tail()}",
                pytrace=False)


def rss_kib(pid: int) -> int:
    with open(f"/proc/{pid}/status", encoding="ascii") as status:
        for line in status:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    raise AssertionError(f"no VmRSS for pid {pid}")


# ----- async helpers -----------------------------------------------------------------------------------------


def run(coro: Coroutine[Any, Any, T], timeout: float = 45.0) -> T:
    """Run a test body on a fresh event loop, failing it (instead of hanging) after ``timeout`` seconds."""

    async def bounded() -> T:
        async with asyncio.timeout(timeout):
            return await coro

    return asyncio.run(bounded())


async def until(
    probe: Callable[[], Awaitable[T]],
    done: Callable[[T], bool],
    *,
    timeout: float,
    what: str,
    interval: float = 0.02,
) -> T:
    """Call ``probe`` until ``done`` holds for its value; fails naming ``what`` and the last value."""
    deadline = time.monotonic() + timeout
    while True:
        value = await probe()
        if done(value):
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:g} s waiting for {what}; last value: {value!r:.1500}")
        await asyncio.sleep(interval)


async def clear_when_at_rest(client: Client, *, timeout: float = 15.0) -> dict[str, Any]:
    """`clear` as a user retries it: refused as busy while the axes still brake after a fault, any other refusal
    raised at once."""
    async def attempt() -> dict[str, Any] | None:
        try:
            reply: dict[str, Any] = await client.call("clear")
            return reply
        except RpcError as exc:
            if exc.code != ErrorCode.BUSY:
                raise
            return None

    reply = await until(attempt, lambda r: r is not None, timeout=timeout, what="clear accepted once at rest")
    assert reply is not None
    return reply


class RawConn:
    """A connection that sends bytes as given and reads whatever comes back, one JSON line at a time."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.reader = reader
        self.writer = writer
        self._ids = 1000

    @classmethod
    async def open(cls, path: str) -> RawConn:
        reader, writer = await asyncio.open_unix_connection(path, limit=64 << 20)
        return cls(reader, writer)

    async def send(self, data: bytes) -> None:
        self.writer.write(data)
        await self.writer.drain()

    async def recv(self, timeout: float = 5.0) -> dict[str, Any]:
        line = await asyncio.wait_for(self.reader.readline(), timeout)
        if not line:
            raise ConnectionError("tetherd closed the connection")
        message: dict[str, Any] = json.loads(line)
        return message

    async def recv_reply(self, timeout: float = 5.0) -> dict[str, Any]:
        """The next message that is not a notification."""
        while True:
            message = await self.recv(timeout)
            if message.get("method") != "notify":
                return message

    async def exchange(self, data: bytes, timeout: float = 5.0) -> dict[str, Any]:
        await self.send(data)
        return await self.recv_reply(timeout)

    async def call(self, method: str, params: Any = None, timeout: float = 5.0) -> dict[str, Any]:
        self._ids += 1
        request: dict[str, Any] = {"jsonrpc": "2.0", "id": self._ids, "method": method}
        if params is not None:
            request["params"] = params
        reply = await self.exchange(json.dumps(request).encode() + b"\n", timeout)
        assert reply.get("id") == self._ids, f"reply to {method} has the wrong id: {reply}"
        return reply

    async def close(self) -> None:
        self.writer.close()
        with contextlib.suppress(OSError):
            await self.writer.wait_closed()


def error_of(reply: dict[str, Any]) -> dict[str, Any]:
    assert "error" in reply and "result" not in reply, f"expected an error reply, got {reply}"
    error: dict[str, Any] = reply["error"]
    return error


# ----- programs ----------------------------------------------------------------------------------------------


def sweep_program(waypoints: list[dict[str, float]], *, name: str = "e2e", repeat: int = 1,
                  dwell_s: float = 0.0) -> str:
    """An inline sweep program (TOML): axes left out of a waypoint keep their last value."""
    lines = [f"name = {json.dumps(name)}", f"repeat = {repeat}", f"dwell_s = {dwell_s!r}"]
    for waypoint in waypoints:
        lines += ["", "[[waypoints]]", *(f"{axis} = {value!r}" for axis, value in waypoint.items())]
    return "\n".join(lines) + "\n"


def long_program(name: str = "long", swings: int = 6) -> str:
    """About 1.1 s a swing at speed factor 1 (7 s by default): cable1 swings 200 mm back and forth, cable7
    follows."""
    waypoints = [{"cable1": HOME_LOW + (200.0 if i % 2 == 0 else 0.0),
                  "cable7": HOME_HIGH - (100.0 if i % 2 == 0 else 0.0)} for i in range(swings)]
    return sweep_program(waypoints, name=name)


def short_program(name: str = "short", cable1: float = HOME_LOW + 50.0) -> str:
    """Well under a second: one 50 mm move of cable1."""
    return sweep_program([{"cable1": cable1}], name=name)


async def status(client: Client) -> dict[str, Any]:
    return await client.call("status")


async def wait_state(client: Client, state: str, timeout: float = 10.0) -> dict[str, Any]:
    return await until(lambda: status(client), lambda s: s["state"] == state, timeout=timeout,
                       what=f"state {state!r}")


def allowing_programs(settings_text: str, *folders: Path) -> str:
    """Settings text that lets ``load`` read programs from ``folders`` (the daemon's copy of the settings lives
    in a folder of its own, which is all it allows by default)."""
    listed = ", ".join(f'"{folder}"' for folder in folders)
    return f"{settings_text}\n[server]\nprogram_dirs = [{listed}]\n"
