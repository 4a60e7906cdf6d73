"""The real Moonraker on a tether printer, for the end-to-end tests: its own venv (cached), a sandbox data folder,
tetherd --sim on printer9 with the Klippy endpoint on, and small HTTP / WebSocket clients of Moonraker's API.

Moonraker is installed as users install it, from the package index into a virtual environment of its own, under
``.cache/moonraker-<version>/`` in the checkout (gitignored), once per version. Its configuration is the least a
sandbox needs: loopback only, no system provider (no systemd, D-Bus or PolicyKit), no remote announcement feeds.
"""

from __future__ import annotations

import asyncio
import contextlib
import fcntl
import functools
import http.server
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.error
import urllib.request
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import aiohttp
import pytest

from tests.e2e_util import CLEARED_ENV, PRINTER9, REPO, Daemon, wait_ready

MOONRAKER_VERSION = "0.11.0"
CACHE = REPO / ".cache"
#: Third-party web clients for the tests (test material, not part of tether): the shared folder beside the clone.
MAINSAIL = REPO.parent / "shared" / "clients" / "mainsail"
#: How long Moonraker may take to start and find its printer ready.
READY_TIMEOUT_S = 60.0


def moonraker_python() -> Path:
    """The Python of the cached Moonraker venv, installing it on first use (pip, from the package index)."""
    venv = CACHE / f"moonraker-{MOONRAKER_VERSION}"
    python = venv / "bin" / "python"
    stamp = venv / ".installed"
    CACHE.mkdir(exist_ok=True)
    # make test's two pytest processes may both get here first: one installs, the other waits for it.
    with (CACHE / f"moonraker-{MOONRAKER_VERSION}.lock").open("w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if stamp.exists():
            return python
        shutil.rmtree(venv, ignore_errors=True)
        steps = [[sys.executable, "-m", "venv", str(venv)],
                 [str(python), "-m", "pip", "install", "--quiet", "--disable-pip-version-check",
                  f"moonraker=={MOONRAKER_VERSION}"]]
        for step in steps:
            done = subprocess.run(step, capture_output=True, text=True, timeout=900)
            if done.returncode != 0:
                pytest.fail(f"installing Moonraker {MOONRAKER_VERSION} failed ({' '.join(step)}):\n"
                            f"{done.stdout[-3000:]}\n{done.stderr[-3000:]}", pytrace=False)
        stamp.write_text(MOONRAKER_VERSION, encoding="utf-8")
    return python


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


def tether_settings(klippy_socket: str, gcodes: Path) -> str:
    """printer9 with the Klippy endpoint on and Moonraker's gcodes folder among the program folders."""
    text = PRINTER9.read_text(encoding="utf-8")
    machine, planner, rest = text.partition("\n[planner]")
    return (f'{machine}\n[server]\nprogram_dirs = ["{gcodes}"]\n\n[klippy]\nenabled = true\n'
            f'socket = "{klippy_socket}"\ngcodes_dir = "{gcodes}"\nstatus_rate_hz = 10.0\n'
            f"{planner}{rest}")


def moonraker_conf(port: int, klippy_socket: str) -> str:
    return f"""[server]
host: 127.0.0.1
port: {port}
klippy_uds_address: {klippy_socket}

[machine]
provider: none
validate_service: False
validate_config: False

[file_manager]
check_klipper_config_path: False

[announcements]
enable_moonlight: False

[authorization]
trusted_clients:
  127.0.0.0/8
cors_domains:
  *

[octoprint_compat]

[history]
"""


@dataclass
class Sandbox:
    """tetherd and Moonraker in one folder: ``root/tether.toml``, ``root/printer_data`` (Moonraker's data)."""

    root: Path
    port: int
    klippy_socket: str
    tether_socket: str
    short: Path  # a short /tmp folder for the sockets
    tetherd: Daemon | None = None
    moonraker: subprocess.Popen[bytes] | None = None
    moonraker_log: IO[bytes] | None = None

    @classmethod
    def create(cls, root: Path, port: int | None = None) -> Sandbox:
        short = Path(tempfile.mkdtemp(prefix="mr", dir="/tmp"))  # sun_path is short: the sockets live here
        box = cls(root, port or free_port(), str(short / "klippy.sock"), str(short / "tether.sock"), short)
        data = root / "printer_data"
        for folder in ("config", "gcodes", "logs", "misc"):
            (data / folder).mkdir(parents=True)
        (data / "misc" / "usb.ids").write_text("", encoding="utf-8")  # Moonraker would fetch it otherwise
        (data / "config" / "moonraker.conf").write_text(moonraker_conf(box.port, box.klippy_socket), encoding="utf-8")
        (root / "tether.toml").write_text(tether_settings(box.klippy_socket, box.gcodes), encoding="utf-8")
        return box

    @property
    def gcodes(self) -> Path:
        return self.root / "printer_data" / "gcodes"

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    # ----- processes -------------------------------------------------------------------------------------------

    def start_tetherd(self) -> Daemon:
        stderr_path = self.root / f"tetherd-{uuid.uuid4().hex[:6]}.log"
        stderr_file = stderr_path.open("wb")
        environ = {k: v for k, v in os.environ.items() if k not in CLEARED_ENV}
        environ["STATE_DIRECTORY"] = str(self.root)
        settings = self.root / "tether.toml"
        proc = subprocess.Popen([sys.executable, "-m", "tether.daemon.main", "--config", str(settings), "--socket",
                                 self.tether_socket, "--sim"], stdin=subprocess.DEVNULL, stdout=stderr_file,
                                stderr=stderr_file, cwd=self.root, env=environ)
        self.tetherd = Daemon(self.tether_socket, settings, stderr_path, proc, stderr_file)
        wait_ready(self.tetherd, READY_TIMEOUT_S)
        return self.tetherd

    def start_moonraker(self) -> subprocess.Popen[bytes]:
        python = moonraker_python()
        self.moonraker_log = (self.root / "moonraker.log").open("ab")
        environ = {k: v for k, v in os.environ.items() if k not in CLEARED_ENV and not k.startswith("MOONRAKER")}
        self.moonraker = subprocess.Popen([str(python), "-m", "moonraker", "-d", str(self.root / "printer_data"),
                                           "-n"], stdin=subprocess.DEVNULL, stdout=self.moonraker_log,
                                          stderr=self.moonraker_log, cwd=self.root, env=environ)
        self.wait_klippy("ready")
        return self.moonraker

    def stop_moonraker(self) -> None:
        if self.moonraker is not None and self.moonraker.poll() is None:
            self.moonraker.terminate()
            try:
                self.moonraker.wait(15)
            except subprocess.TimeoutExpired:
                self.moonraker.kill()
                self.moonraker.wait()
        if self.moonraker_log is not None:
            self.moonraker_log.close()
        self.moonraker = None

    def close(self) -> list[str]:
        self.stop_moonraker()
        problems = self.tetherd.terminate() if self.tetherd is not None else []
        shutil.rmtree(self.short, ignore_errors=True)
        return problems

    def logs(self) -> str:
        log = self.root / "moonraker.log"
        moonraker = log.read_text(errors="replace") if log.exists() else ""
        tetherd = self.tetherd.stderr_tail(80) if self.tetherd is not None else ""
        return f"--- moonraker (last lines) ---\n{moonraker[-6000:]}\n--- tetherd ---\n{tetherd}"

    # ----- Moonraker's HTTP API --------------------------------------------------------------------------------

    def http(self, method: str, path: str, body: bytes | None = None, headers: dict[str, str] | None = None,
             timeout: float = 30.0) -> tuple[int, Any]:
        request = urllib.request.Request(self.url + path, data=body, method=method, headers=headers or {})
        try:
            with urllib.request.urlopen(request, timeout=timeout) as reply:
                return reply.status, json.loads(reply.read() or b"null")
        except urllib.error.HTTPError as exc:
            return exc.code, json.loads(exc.read() or b"null")

    def get(self, path: str) -> Any:
        status, body = self.http("GET", path)
        assert status == 200, f"GET {path}: {status} {body}\n{self.logs()}"
        return body["result"]

    def post(self, path: str) -> Any:
        status, body = self.http("POST", path, b"")
        assert status == 200, f"POST {path}: {status} {body}\n{self.logs()}"
        return body["result"]

    def upload(self, path: str, name: str, content: bytes, fields: dict[str, str] | None = None) -> tuple[int, Any]:
        """A multipart form upload, as a browser or a slicer sends it."""
        boundary = uuid.uuid4().hex
        parts = [f'--{boundary}\r\nContent-Disposition: form-data; name="{key}"\r\n\r\n{value}\r\n'.encode()
                 for key, value in (fields or {}).items()]
        parts.append(f'--{boundary}\r\nContent-Disposition: form-data; name="file"; filename="{name}"\r\n'
                     "Content-Type: application/octet-stream\r\n\r\n".encode() + content + b"\r\n")
        body = b"".join(parts) + f"--{boundary}--\r\n".encode()
        return self.http("POST", path, body, {"Content-Type": f"multipart/form-data; boundary={boundary}"})

    def query(self, **objects: str | None) -> dict[str, Any]:
        spec = "&".join(name if fields is None else f"{name}={fields}" for name, fields in objects.items())
        status: dict[str, Any] = self.get(f"/printer/objects/query?{spec}")["status"]
        return status

    def klippy_state(self) -> str | None:
        try:
            status, body = self.http("GET", "/server/info", timeout=5.0)
        except (OSError, ValueError):
            return None
        return body["result"]["klippy_state"] if status == 200 else None

    def wait_klippy(self, state: str, timeout: float = READY_TIMEOUT_S) -> None:
        deadline = time.monotonic() + timeout
        while self.klippy_state() != state:
            if self.moonraker is not None and self.moonraker.poll() is not None:
                pytest.fail(f"Moonraker exited with {self.moonraker.returncode}\n{self.logs()}", pytrace=False)
            if time.monotonic() > deadline:
                pytest.fail(f"Moonraker's klippy_state is {self.klippy_state()!r}, not {state!r}, after "
                            f"{timeout:g} s\n{self.logs()}", pytrace=False)
            time.sleep(0.1)

    def wait(self, what: str, probe: Callable[[], Any], done: Callable[[Any], bool], timeout: float = 20.0) -> Any:
        deadline = time.monotonic() + timeout
        while True:
            value = probe()
            if done(value):
                return value
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out after {timeout:g} s waiting for {what}; last: {value!r:.1500}\n"
                                     f"{self.logs()}")
            time.sleep(0.05)


class Socket:
    """Moonraker's WebSocket JSON-RPC API: requests and the notifications it pushes."""

    def __init__(self, session: aiohttp.ClientSession, ws: aiohttp.ClientWebSocketResponse) -> None:
        self.session = session
        self.ws = ws
        self.notifications: list[dict[str, Any]] = []
        self._replies: dict[int, asyncio.Future[dict[str, Any]]] = {}
        self._ids = 0
        self._reader = asyncio.get_running_loop().create_task(self._read())
        self.arrived = asyncio.Event()

    @classmethod
    async def open(cls, box: Sandbox) -> Socket:
        session = aiohttp.ClientSession()
        ws = await session.ws_connect(f"ws://127.0.0.1:{box.port}/websocket", max_msg_size=64 << 20)
        return cls(session, ws)

    async def _read(self) -> None:
        async for message in self.ws:
            if message.type is not aiohttp.WSMsgType.TEXT:
                continue
            data = json.loads(message.data)
            if "id" in data and data["id"] in self._replies:
                self._replies.pop(data["id"]).set_result(data)
            elif "method" in data:
                self.notifications.append(data)
                self.arrived.set()

    async def call(self, method: str, timeout: float = 30.0, **params: Any) -> dict[str, Any]:
        """The reply (``result`` or ``error``)."""
        self._ids += 1
        future: asyncio.Future[dict[str, Any]] = asyncio.get_running_loop().create_future()
        self._replies[self._ids] = future
        await self.ws.send_str(json.dumps({"jsonrpc": "2.0", "method": method, "params": params, "id": self._ids}))
        return await asyncio.wait_for(future, timeout)

    def console(self) -> list[str]:
        return [str(n["params"][0]) for n in self.notifications if n["method"] == "notify_gcode_response"]

    def statuses(self) -> list[dict[str, Any]]:
        return [n["params"][0] for n in self.notifications if n["method"] == "notify_status_update"]

    def latest(self, obj: str, key: str) -> Any:
        """The last value a status update gave ``obj.key``."""
        for status in reversed(self.statuses()):
            if key in status.get(obj, {}):
                return status[obj][key]
        return None

    async def until(self, what: str, done: Callable[[], bool], timeout: float = 20.0) -> None:
        deadline = time.monotonic() + timeout
        while not done():
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise AssertionError(f"timed out after {timeout:g} s waiting for {what}; console: "
                                     f"{self.console()[-10:]}; last status: {self.statuses()[-3:]}")
            self.arrived.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self.arrived.wait(), min(remaining, 0.2))

    async def close(self) -> None:
        self._reader.cancel()
        await self.ws.close()
        await self.session.close()


# ----- a web client's build, served beside Moonraker -----------------------------------------------------------


class _ClientFiles(http.server.SimpleHTTPRequestHandler):
    """A Mainsail or Fluidd build as it is, but for config.json: the address of this Moonraker."""

    moonraker_port = 0

    def do_GET(self) -> None:
        if self.path.split("?")[0] == "/config.json":
            body = json.dumps({"hostname": "127.0.0.1", "port": self.moonraker_port, "path": None,
                               "instancesDB": "moonraker", "instances": []}).encode()
            self.send_response(200)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)
            return
        super().do_GET()

    def log_message(self, format: str, *args: Any) -> None:
        return


def serve_client(build: Path, moonraker_port: int) -> tuple[str, http.server.ThreadingHTTPServer]:
    """Serve ``build`` on a free loopback port (a thread); returns its URL and the server (``shutdown()``)."""
    handler = type("ClientFiles", (_ClientFiles,), {"moonraker_port": moonraker_port})
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(handler, directory=str(build)))
    threading.Thread(target=server.serve_forever, daemon=True, name="client-files").start()
    return f"http://127.0.0.1:{server.server_address[1]}/", server


# ----- make demo-moonraker -------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    """tetherd --sim on printer9 with the Klippy endpoint, the real Moonraker on it, Mainsail when its build is
    there, and benchy printing; until Ctrl-C (or --seconds)."""
    import argparse
    import signal

    from tests.shared import BENCHY

    parser = argparse.ArgumentParser(prog="make demo-moonraker")
    parser.add_argument("--folder", type=Path, default=REPO / ".demo" / "moonraker")
    parser.add_argument("--port", type=int, default=7125, help="Moonraker's port on 127.0.0.1")
    parser.add_argument("--client", type=Path, default=MAINSAIL,
                        help="a Mainsail or Fluidd build to serve against it")
    parser.add_argument("--seconds", type=float, help="stop after this long (default: at Ctrl-C)")
    args = parser.parse_args(argv)
    shutil.rmtree(args.folder, ignore_errors=True)
    args.folder.mkdir(parents=True)
    box = Sandbox.create(args.folder.resolve(), args.port)
    server = None
    try:
        print(f"Moonraker {MOONRAKER_VERSION}: {moonraker_python().parent.parent} (installed once, cached)")
        box.start_tetherd()
        box.start_moonraker()
        print(f"\ntetherd --sim on printer9: {box.tether_socket}; Klippy API socket {box.klippy_socket}")
        print(f"Moonraker: {box.url}  (Fluidd, KlipperScreen, Home Assistant: host 127.0.0.1, port {box.port})")
        print(f"slicer 'send to printer': OctoPrint host http://127.0.0.1:{box.port}, no API key (trusted loopback)")
        if (args.client / "index.html").is_file():
            url, server = serve_client(args.client, box.port)
            print(f"{args.client.name}: {url}")
        else:
            print(f"(no web client build at {args.client}: pass --client FOLDER to serve Mainsail or Fluidd)")
        status, _ = box.upload("/server/files/upload", BENCHY.name, BENCHY.read_bytes(), {"print": "true"})
        print(f"uploaded and started {BENCHY.name}: HTTP {status}")
        print("\nCtrl-C stops tetherd and Moonraker.")
        stop = threading.Event()
        signal.signal(signal.SIGINT, lambda *_: stop.set())
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
        stop.wait(args.seconds)
    finally:
        if server is not None:
            server.shutdown()
        problems = box.close()
        print("\n".join(problems) or "stopped cleanly")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
