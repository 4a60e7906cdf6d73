"""The Klippy API socket: requests in, replies, status updates and console output out (0x03-framed JSON).

One asyncio server in tetherd beside tether's own socket. Requests are answered in the order they arrive, and
one that waits (a console move) never holds back the others. Status for subscriptions is built at
``klippy.status_rate_hz`` at most from the latest snapshot, and only what changed is sent; a query between two
snapshots is answered from the status already built for the newer one.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import socket
import sys
import time
from dataclasses import dataclass, field
from importlib.metadata import version
from typing import TYPE_CHECKING, Any

from tether.daemon.access import AccessPolicy, Level, Peer, allows, group_id
from tether.daemon.klippy.console import HELP, Console, ConsoleError
from tether.daemon.klippy.framing import FrameError, Splitter, decode, encode
from tether.daemon.klippy.machine import Geometry
from tether.daemon.klippy.objects import OBJECTS, Context, build_all, configfile, klippy_state
from tether.daemon.server import bind_unix_socket, lock_socket_path
from tether.daemon.settings import Settings
from tether.daemon.snapshot import Snapshot
from tether.protocol.errors import RpcError
from tether.protocol.states import LATCHED

if TYPE_CHECKING:
    from tether.daemon.service import Service

log = logging.getLogger(__name__)

#: Requests one connection may have running at once; more are answered with an error.
MAX_IN_FLIGHT = 64
#: How long a built status serves queries while new snapshots arrive.
MIN_BUILD_S = 0.05
#: Output a peer leaves unread before it is dropped.
MAX_UNREAD_BYTES = 8 << 20
CONTROL = frozenset({"emergency_stop", "gcode/script", "pause_resume/pause", "pause_resume/resume",
                     "pause_resume/cancel", "gcode/restart", "gcode/firmware_restart"})
ENDPOINTS = ("info", "list_endpoints", "emergency_stop", "objects/list", "objects/query", "objects/subscribe",
             "gcode/script", "gcode/help", "gcode/subscribe_output", "gcode/restart", "gcode/firmware_restart",
             "register_remote_method", "pause_resume/pause", "pause_resume/resume", "pause_resume/cancel")


class EndpointError(Exception):
    pass


@dataclass(eq=False)
class Client:
    writer: asyncio.StreamWriter
    peer: Peer
    level: Level
    objects: dict[str, list[str] | None] = field(default_factory=dict)  # the subscription
    status_template: dict[str, Any] = field(default_factory=dict)
    output_template: dict[str, Any] | None = None
    sent: dict[str, dict[str, Any]] = field(default_factory=dict)  # what the subscription last sent
    running: int = 0

    def send(self, message: dict[str, Any]) -> None:
        if self.writer.is_closing():
            return
        if self.writer.transport.get_write_buffer_size() > MAX_UNREAD_BYTES:
            log.warning("klippy socket: dropping %s, which reads nothing", self.peer.describe())
            self.writer.close()
            return
        self.writer.write(encode(message))


class KlippyEndpoint:
    def __init__(self, service: Service) -> None:
        self.service = service
        self.geometry = Geometry(service.settings)
        self.console = Console(service, self.geometry, self.gcodes_dir, self.respond)
        self.clients: set[Client] = set()
        self._server: asyncio.AbstractServer | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._lock: int | None = None
        self.path = self._resolve(service.settings.klippy.socket)
        self._built: tuple[Snapshot | None, int, dict[str, dict[str, Any]], float] | None = None
        self._version = 0  # bumped by what the soft side changes (console modes, the print job)
        self._seen: tuple[object, str | None] | None = None
        self._configfile: tuple[Settings, dict[str, Any]] | None = None

    def _resolve(self, path: str) -> str:
        return os.path.join(os.path.dirname(os.path.abspath(self.service.source)), path)

    def gcodes_dir(self) -> str | None:
        folder = self.service.settings.klippy.gcodes_dir
        return None if folder is None else os.path.realpath(self._resolve(folder))

    # ----- lifecycle -------------------------------------------------------------------------------------------

    async def start(self) -> None:
        settings = self.service.settings.klippy
        group = group_id(settings.socket_group) if settings.socket_group else None
        self._lock = lock_socket_path(self.path)
        try:
            sock: socket.socket = bind_unix_socket(self.path, 0o660, group)
        except BaseException:
            os.close(self._lock)
            self._lock = None
            raise
        self._server = await asyncio.start_unix_server(self._serve, sock=sock, limit=1 << 20)
        self._tasks.append(asyncio.get_running_loop().create_task(self._push_status(), name="klippy-status"))
        log.info("Klippy API socket: %s (gcodes folder %s)", self.path, self.gcodes_dir())

    async def close(self) -> None:
        for task in self._tasks:
            task.cancel()
        if self._server is not None:
            self._server.close()
        for client in list(self.clients):
            client.writer.close()
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.path)
        if self._lock is not None:
            os.close(self._lock)
            self._lock = None

    # ----- connections -----------------------------------------------------------------------------------------

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        peer = Peer.of_connection(writer, "klippy socket")
        if peer is None:
            return
        level = AccessPolicy.from_settings(self.service.settings.server).level(peer)
        if level == "none":
            log.warning("klippy socket: %s has no access (server.others = none)", peer.describe())
            writer.close()
            return
        client = Client(writer, peer, level)
        self.clients.add(client)
        log.info("klippy socket: %s connected (%s)", peer.describe(), level)
        splitter = Splitter(self.service.settings.server.max_frame_bytes)
        tasks: set[asyncio.Task[None]] = set()
        try:
            while data := await reader.read(1 << 16):
                for frame in splitter.feed(data):
                    task = asyncio.get_running_loop().create_task(self._request(client, frame))
                    tasks.add(task)
                    task.add_done_callback(tasks.discard)
        except FrameError as exc:
            log.warning("klippy socket: %s: %s; closing", peer.describe(), exc)
        except (ConnectionError, OSError):
            pass
        finally:
            self.clients.discard(client)
            for task in tasks:
                task.cancel()
            writer.close()
            log.info("klippy socket: %s disconnected", peer.describe())

    async def _request(self, client: Client, frame: bytes) -> None:
        request_id: Any = None
        try:
            request = decode(frame)
            request_id = request.get("id")
            method, params = request.get("method"), request.get("params", {})
            if not isinstance(method, str):
                raise EndpointError("the request has no method")
            if not isinstance(params, dict):
                raise EndpointError("params must be a JSON object")
            if method in CONTROL and not allows(client.level, "control"):
                raise EndpointError(f"{method} needs control access; {client.peer.describe()} has read access "
                                    "(server.control_users / control_groups)")
            if client.running >= MAX_IN_FLIGHT:
                raise EndpointError(f"too many requests running on this connection (at most {MAX_IN_FLIGHT})")
            client.running += 1
            try:
                result = await self._dispatch(client, method, params)
            finally:
                client.running -= 1
        except (FrameError, EndpointError, ConsoleError) as exc:
            message = str(exc)
            if isinstance(exc, ConsoleError):
                self.respond(f"!! {message}")
            if request_id is not None:
                client.send({"id": request_id, "error": {"error": "WebRequestError", "message": message}})
            return
        except RpcError as exc:
            if request_id is not None:
                client.send({"id": request_id, "error": {"error": "WebRequestError", "message": exc.message}})
            return
        except Exception as exc:  # a bug: Moonraker waits for every reply, so one is sent all the same
            log.exception("klippy request failed")
            if request_id is not None:
                client.send({"id": request_id, "error": {"error": "InternalError",
                                                         "message": f"tether: internal error: {exc}"}})
            return
        if request_id is not None:
            client.send({"id": request_id, "result": result})

    async def _dispatch(self, client: Client, method: str, params: dict[str, Any]) -> dict[str, Any]:
        if method == "info":
            return self._info()
        if method == "list_endpoints":
            return {"endpoints": list(ENDPOINTS)}
        if method == "objects/list":
            return {"objects": list(OBJECTS)}
        if method in ("objects/query", "objects/subscribe"):
            objects = params.get("objects", {})
            if not isinstance(objects, dict):
                raise EndpointError("objects must be a JSON object of object names to field lists (or null)")
            status = self._select(self._status(), objects)
            if method == "objects/subscribe":
                template = params.get("response_template", {})
                client.objects = {name: fields for name, fields in objects.items()
                                  if fields is None or isinstance(fields, list)}
                client.status_template = template if isinstance(template, dict) else {}
                client.sent = {name: dict(values) for name, values in status.items()}
            return {"eventtime": time.monotonic(), "status": status}
        if method == "gcode/subscribe_output":
            template = params.get("response_template", {})
            client.output_template = template if isinstance(template, dict) else {}
            return {}
        if method == "register_remote_method":
            return {}  # tether runs no macros that would call one
        if method == "gcode/help":
            return dict(HELP)
        if method == "gcode/script":
            script = params.get("script")
            if not isinstance(script, str):
                raise EndpointError("gcode/script needs a script (text)")
            await self.console.run(script)
            self._version += 1
            return {}
        if method == "emergency_stop":
            await self.console.call("estop", reason="emergency_stop from the Klippy API (Moonraker)")
            return {}
        if method in ("gcode/restart", "gcode/firmware_restart"):
            await self.console.run("FIRMWARE_RESTART")
            return {}
        if method == "pause_resume/pause":
            await self.console.pause()
        elif method == "pause_resume/resume":
            await self.console.resume()
        elif method == "pause_resume/cancel":
            await self.console.cancel()
        else:
            raise EndpointError(f"No such endpoint: {method}")
        self._version += 1
        return {}

    def _info(self) -> dict[str, Any]:
        state, message = klippy_state(self.service.core.latest)
        return {"state": state, "state_message": message, "hostname": socket.gethostname(),
                "software_version": f"tether-{version('tether')}", "cpu_info": f"{os.cpu_count()} cores",
                # tether's own folder (Moonraker serves its docs/ when there is one)
                "klipper_path": os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))),
                "python_path": sys.executable, "config_file": os.path.abspath(self.service.source),
                "process_id": os.getpid(), "user_id": os.getuid(), "group_id": os.getgid(), "app": "tether"}

    # ----- status ----------------------------------------------------------------------------------------------

    def _status(self) -> dict[str, dict[str, Any]]:
        snap = self.service.core.latest
        built, now = self._built, time.monotonic()
        # A moving machine has a new snapshot every tick: a status (about a millisecond to build) is reused for
        # MIN_BUILD_S, so a flood of queries costs tetherd at most a few percent of a core.
        if built is not None and built[1] == self._version and (built[0] is snap or now - built[3] < MIN_BUILD_S):
            return built[2]
        status = None
        if snap is not None:
            job = self.console.job
            progress = None
            try:
                result = self.service.status()
                status = result
                progress = result.job.progress if result.job is not None else None
            except RpcError:
                pass
            if job is not None:
                job.follow(snap, progress, self.geometry.e_mm(snap))
        ctx = Context(self.service.settings, self.gcodes_dir(), self.geometry, snap, status, self.console.modal,
                      self.console.job, {})
        if self._configfile is None or self._configfile[0] is not ctx.settings:  # a reload: geometry may differ
            self.geometry = self.console.geometry = ctx.geometry = Geometry(ctx.settings)
            self._configfile = (ctx.settings, configfile(ctx))
        ctx.configfile = self._configfile[1]
        objects = build_all(ctx)
        self._built = (snap, self._version, objects, now)
        return objects

    @staticmethod
    def _select(status: dict[str, dict[str, Any]], objects: dict[str, Any]) -> dict[str, dict[str, Any]]:
        out: dict[str, dict[str, Any]] = {}
        for name, fields in objects.items():
            values = status.get(name)
            if values is None:
                continue  # an object this printer does not have, as Klipper leaves it out
            out[name] = dict(values) if not isinstance(fields, list) else {k: values[k] for k in fields
                                                                         if k in values}
        return out

    async def _push_status(self) -> None:
        """Status updates at the configured rate at most, only what changed; console lines on e-stop/faults."""
        while True:
            await asyncio.sleep(1.0 / self.service.settings.klippy.status_rate_hz)
            try:
                self._announce()
                if not any(c.objects for c in self.clients) and (self.console.job is None
                                                                 or not self.console.job.active):
                    continue
                status = self._status()
                now = time.monotonic()
                for client in list(self.clients):
                    diff = self._diff(client, self._select(status, client.objects))
                    if diff:
                        client.send({**client.status_template, "params": {"eventtime": now, "status": diff}})
            except Exception:  # one bad status must not end the updates
                log.exception("klippy status update")

    @staticmethod
    def _diff(client: Client, status: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
        diff: dict[str, dict[str, Any]] = {}
        for name, values in status.items():
            sent = client.sent.setdefault(name, {})
            changed = {k: v for k, v in values.items() if sent.get(k, object()) != v}
            if changed:
                diff[name] = changed
                sent.update(changed)
        return diff

    def _announce(self) -> None:
        """A new e-stop or fault (or its clearing) as a console line, with its reason."""
        snap = self.service.core.latest
        if snap is None:
            return
        seen = (snap.state, snap.reason)
        if seen == self._seen:
            return
        before, self._seen = self._seen, seen
        state, message = klippy_state(snap)
        if state == "shutdown":
            self.respond(f"!! {message}")
        elif before is not None and before[0] in LATCHED:
            self.respond("// tether: ready again")

    def respond(self, line: str) -> None:
        """One console line to every client subscribed to the output."""
        for client in list(self.clients):
            if client.output_template is not None:
                client.send({**client.output_template, "params": {"response": line}})

