"""tetherd's soft side: settings, the socket server, preflight, the journal and status, around the real-time core.

The machine, its motion loop and its transports run in the core process (tether.daemon.core); this side sends it
commands and reads the snapshot it publishes after every tick. Status, subscriptions and the journal are built
from snapshots, so no request can reach into a tick. Method handlers live here because each is a few lines that
join the protocol to the core; the core knows nothing about JSON-RPC.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import os
import signal
import socket
import time
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

from pydantic import BaseModel, ValidationError
from watchfiles import awatch

from tether.daemon.core import client_events, illegal, job_error
from tether.daemon.corelink import CoreGone, CoreLink, Launch, spawn_core
from tether.daemon.journal import Journal, JournalError, checked_record, default_path
from tether.daemon.machine import axis_spec
from tether.daemon.notify import Notifier, Watchdog, watchdog_interval_ns
from tether.daemon.plugins import planner_class
from tether.daemon.programs import checked_program, program_dirs
from tether.daemon.pubsub import Hub, Source, Subscription, Topics
from tether.daemon.recorder import Recorder
from tether.daemon.server import Connection, Route, Server, SocketGroupRefused, SocketInUse
from tether.daemon.settings import Settings, SettingsError, changed_fields, load_settings, with_value
from tether.daemon.simulator_process import SimulatorProcess
from tether.daemon.simulators import SIM_METHODS, FaultsResult, InjectParams, InjectResult, SimStateResult
from tether.daemon.snapshot import JobView, Snapshot
from tether.daemon.state import TRANSITIONS, Event, IllegalTransition, State
from tether.daemon.tension import TAKE_UP_S
from tether.daemon.worker import PreflightCancelled, PreflightWorker
from tether.planners.base import JobError, JobSource, Planner
from tether.protocol import messages as m
from tether.protocol.errors import ErrorCode, RpcError

if TYPE_CHECKING:
    from tether.daemon.klippy.endpoint import KlippyEndpoint

log = logging.getLogger(__name__)

#: Settings sections whose change means building the machine again (transports reopened).
STRUCTURAL = ("axes", "transports", "planner")
#: How long SIGTERM waits for the machine to come to rest on its path before it cuts the drives.
SHUTDOWN_STOP_S = 1.5
#: A restarted core that dies again sooner than this is not restarted again: tetherd exits instead.
CORE_MIN_LIFE_S = 5.0


class Service:
    def __init__(self, settings: Settings, source: str, *, simulators: SimulatorProcess | None = None,
                 launch_core: Launch = spawn_core, preflight: PreflightWorker | None = None) -> None:
        self.settings = settings
        self.simulators = simulators  # --sim: every settings file read later is simulated too
        self.source = source
        self.loaded_at = time.time()
        self.last_error: str | None = None
        self.started = time.monotonic()
        self.core = CoreLink(self._on_snapshot, self._on_core_exit, launch_core)
        self.preflight = preflight or PreflightWorker()
        self.loading = False
        self.planner = _shadow_planner(settings)  # the planner's methods and topics, for routes and schema
        self.topics = self._topics()
        self.hub = Hub(self.topics, on_change=self._send_topic_periods)
        self.routes = self._routes()
        self.server = Server(self.routes, max_frame_bytes=settings.server.max_frame_bytes,
                             max_connections=settings.server.max_connections)
        self.server.access_from(settings.server)
        self.recorder = Recorder(settings)
        self.server.on_command = self.recorder.command
        self._reload_lock = asyncio.Lock()
        self._stopping = asyncio.Event()
        self._core_failed: asyncio.Future[str] | None = None
        self._core_started = 0.0
        self.journal = _journal_of(settings)
        self.interrupted: dict[str, Any] | None = None  # the journal record of a job a crash interrupted
        self._interrupted_job: int | None = None  # its JobView id in the core
        self.interrupted_error: str | None = None
        # The job loaded from inline text (its JobView id), the text, and whether the journal holds it yet.
        self._inline: tuple[int, str, bool] | None = None
        self._journal_due = asyncio.Event()
        self._journaled = False  # this tetherd wrote the record on disk (and clears it when its job ends)
        self._journal_state: State | None = None
        self.notifier = Notifier()
        self.watchdog = Watchdog(self.notifier, watchdog_interval_ns())
        self._notified_state: State | None = None
        self._schema_cache: tuple[dict[str, Route], m.SchemaResult] | None = None
        #: Calibration: when the cables were last put in torque mode (monotonic s); a sample reads from TAKE_UP_S on.
        self._tensioned_at_s = -math.inf
        self._status_cache: tuple[Snapshot, int, m.StatusResult] | None = None
        self._soft_version = 0  # bumped by anything status shows that the snapshot does not carry
        self.klippy: KlippyEndpoint | None = None  # Klipper's API socket, for Moonraker (settings [klippy])

    @property
    def snapshot(self) -> Snapshot:
        latest = self.core.latest
        if latest is None:  # starting, or between a crash and the restart
            raise RpcError(ErrorCode.FAULT, "the real-time core is not running")
        return latest

    def _on_snapshot(self, snap: Snapshot) -> None:
        """Every tick's snapshot, as it arrives: the recorder, subscriptions, the journal, systemd."""
        self.recorder.offer(snap)
        self.hub.after_tick()
        if snap.state is not self._journal_state:  # every state change is journaled at once
            self._journal_state = snap.state
            self._journal_due.set()
        self.watchdog.tick(snap.started_ns)
        if snap.state is not self._notified_state:
            self.notifier.status(self._status_line())

    def _on_core_exit(self, reason: str) -> None:
        if self._core_failed is not None and not self._core_failed.done():
            self._core_failed.set_result(reason)

    def _status_line(self) -> str:
        """One line for `systemctl status`: the state, why, and the job."""
        snap = self.snapshot
        self._notified_state = snap.state
        return (f"{self.settings.machine.name}: {snap.state.value}" + (f" ({snap.reason})" if snap.reason else "")
                + (f", job {snap.job.name}" if snap.job is not None else ""))

    def _changed(self) -> None:
        self._soft_version += 1

    # ----- lifecycle -------------------------------------------------------------------------------------------

    async def run(self, sock: socket.socket, watch: bool = True) -> None:
        loop = asyncio.get_running_loop()
        loop.add_signal_handler(signal.SIGTERM, self._stopping.set)
        loop.add_signal_handler(signal.SIGINT, self._stopping.set)
        self.recorder.start()
        await self._start_core()
        await self.preflight.warm(self.settings.planner.kind)
        tasks = [loop.create_task(self._keep_journal(), name="journal"),
                 loop.create_task(self._supervise_core(), name="core-supervisor")]
        self.interrupted_error = self.journal.own()  # None, or why another tetherd's journal is left alone
        try:
            await self._interruptible(self._load_interrupted())
            if self._stopping.is_set():
                return
            if watch and os.path.exists(self.source):
                tasks.append(loop.create_task(self._watch_settings(), name="settings-watch"))
                await asyncio.sleep(0)  # its set-up (imports of a few hundred ms) runs before any client is served
            await self.server.start(sock)
            if self.settings.klippy.enabled:
                from tether.daemon.klippy.endpoint import KlippyEndpoint

                endpoint = KlippyEndpoint(self)
                try:
                    await endpoint.start()
                except (SocketInUse, SocketGroupRefused) as exc:  # the machine itself is fine: serve it without
                    log.error("klippy: the Klippy API socket is not served: %s", exc)
                else:
                    self.klippy = endpoint
            loop.add_signal_handler(signal.SIGHUP, lambda: loop.create_task(self._reload_logged("SIGHUP")))
            log.info("tetherd ready: %s, %d axes, %g Hz (core pid %s)", self.settings.machine.name,
                     len(self.settings.axes), self.settings.loop.rate_hz, self.core.pid)
            self.notifier.ready(self._status_line())
            await self._stopping.wait()
        finally:
            await self._shutdown(tasks)
        if self._core_failed is not None and self._core_failed.done() and self.core.pid is None:
            raise CoreGone(self._core_failed.result())

    async def _interruptible(self, work: Awaitable[None]) -> None:
        """Run ``work`` unless SIGTERM comes first (then a preflight under way is ended with its process)."""
        task = asyncio.ensure_future(work)
        stopper = asyncio.ensure_future(self._stopping.wait())
        await asyncio.wait([task, stopper], return_when=asyncio.FIRST_COMPLETED)
        stopper.cancel()
        if not task.done():
            self.preflight.cancel()
            task.cancel()
        with contextlib.suppress(asyncio.CancelledError, PreflightCancelled):
            await task

    async def _start_core(self) -> None:
        self._core_failed = asyncio.get_running_loop().create_future()
        await self.core.start(self.settings, self.source)
        self._core_started = time.monotonic()
        self._send_topic_periods()  # the recorder's, whoever subscribes

    async def _supervise_core(self) -> None:
        """A core that dies is reported and started again in fault (the devices' own watchdogs have stopped the
        motors: the core's links went silent); the interrupted job is offered from the journal as after a crash.
        A restarted core that dies again within CORE_MIN_LIFE_S ends tetherd, for systemd to restart it."""
        restarted = False
        while True:
            assert self._core_failed is not None
            reason = await asyncio.shield(self._core_failed)
            if restarted and time.monotonic() - self._core_started < CORE_MIN_LIFE_S:
                log.critical("%s, again right after it was restarted: tetherd stops", reason)
                self.core.latest = None
                self._stopping.set()
                return
            log.critical("%s; starting it again in fault", reason)
            await self._start_core()
            restarted = True
            await self._load_interrupted()
            await self.core.call("fault", reason)
            self._changed()

    async def _shutdown(self, tasks: list[asyncio.Task[None]]) -> None:
        """SIGTERM: a job in motion pauses on its path (its journal is kept, so the next tetherd offers
        `resume --from-journal`), the socket closes, the core closes its transports and exits."""
        log.info("stopping")
        self.notifier.stopping()
        # The core's ticks stop during shutdown; systemd still enforces WatchdogSec while the service stops.
        keepalive = asyncio.get_running_loop().create_task(self._pet_while_stopping())
        self.preflight.cancel()
        if self.core.latest is not None and self.core.pid is not None:
            await self._come_to_rest()
            self._journal_due.set()
            await asyncio.sleep(0)  # the journal writes the paused state before it is cancelled
            await self._flush_journal()
        await self.server.close()
        if self.klippy is not None:
            await self.klippy.close()
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        await self.preflight.close()
        await self.core.close()
        await asyncio.to_thread(self.recorder.close)
        self.journal.release()
        keepalive.cancel()
        self.notifier.close()

    async def _pet_while_stopping(self) -> None:
        interval_ns = self.watchdog.interval_ns
        while interval_ns is not None:
            self.notifier.send("WATCHDOG=1")
            await asyncio.sleep(interval_ns / 1e9)

    async def _come_to_rest(self) -> None:
        snap = self.snapshot
        try:
            if snap.state in (State.RUNNING, State.REVERSING):
                await self.core.call("fire", Event.PAUSE)
            deadline = time.monotonic() + SHUTDOWN_STOP_S
            while not (self.snapshot.at_rest and self.snapshot.state not in (State.RUNNING, State.REVERSING)):
                if time.monotonic() > deadline:
                    await self.core.call("estop", "shutdown: the machine did not come to rest in time")
                    break
                await asyncio.sleep(0.01)
        except (RpcError, CoreGone) as exc:
            log.error("controlled stop at shutdown: %s", exc)

    # ----- the job journal -------------------------------------------------------------------------------------

    async def _load_interrupted(self) -> None:
        """A record left in the journal is a job a crash or power loss interrupted: load it (ready), so that
        `resume` continues it where it was. The record gets the checks a `load` gets (its path among the
        program folders, a regular file within the size cap, the preflight); one that fails them is set aside
        with the reason, and nothing moves."""
        try:
            raw = self.journal.read()
            if raw is None:
                return
            record = checked_record(raw)
        except JournalError as exc:
            self.interrupted_error = f"the journal could not be used: {exc}"
            self._changed()
            self.journal.set_aside(str(exc))
            return
        if record.machine != self.settings.machine.name:
            # Another machine's interrupted job (a journal path two settings files share): kept for that machine.
            aside = self.journal.set_aside(f"it is machine {record.machine!r}'s, this is "
                                           f"{self.settings.machine.name!r}")
            self.interrupted_error = (f"the journal held machine {record.machine!r}'s interrupted job, not this "
                                      f"machine's; it is kept as {aside}")
            self._changed()
            return
        where = f"line {record.planner['line']}" if "line" in record.planner else "its last recorded point"
        try:
            path = self._journaled_program(record.job.path)
            loaded = await self._prepare_and_begin(JobSource(name=record.job.name, path=path))
        except RpcError as exc:
            self.interrupted_error = f"the interrupted job {record.job.name!r} cannot be loaded again: {exc.message}"
            log.error("%s", self.interrupted_error)
            self.journal.set_aside(exc.message)
            self._changed()
            return
        if loaded.summary.get("sha256", record.planner.get("sha256")) != record.planner.get("sha256"):
            self.interrupted_error = (f"{record.job.path} has changed since it was interrupted (content hash "
                                      "differs); `resume` will refuse it")
            log.error("%s", self.interrupted_error)
        self.interrupted, self._interrupted_job = record.model_dump(), loaded.id
        self._changed()
        log.warning("job %s was interrupted at %s; it is loaded: `tetherctl resume` continues it, `start` runs it "
                    "from the beginning", loaded.name, where)

    def _journaled_program(self, path: str) -> str:
        """The journal's own copy of an inline program, or a file `load` would accept."""
        if os.path.realpath(path) == os.path.realpath(self.journal.program_path):
            return checked_program(path, [self.journal.program_path.parent], self.settings.server.max_program_bytes)
        return checked_program(path, program_dirs(self.settings.server.program_dirs, self.source),
                               self.settings.server.max_program_bytes)

    def _journal_record(self) -> dict[str, Any] | None:
        snap = self.snapshot
        job = snap.job
        if self.interrupted is not None:
            if job is not None and job.id == self._interrupted_job:
                return None  # the interrupted job's record stays as it is until it is resumed
            self.interrupted = self.interrupted_error = None  # it was stopped or replaced: the journal moves on
            self._journaled = True  # the record on disk is this tetherd's to replace or clear now
            self._changed()
        if job is None:
            return None
        path = job.path
        if path is None:
            if self._inline is None or self._inline[0] != job.id:
                return None
            path = str(self.journal.program_path)  # _keep_journal stores the text there before this record
        return {"machine": self.settings.machine.name, "job": {"name": job.name, "path": path},
                "state": snap.state.value, "reason": snap.reason, "written_at": time.time(),
                "planner": snap.planner}

    async def _keep_journal(self) -> None:
        """Write the journal at a bounded rate while a job is loaded, at once on a state change; clear it when
        the job has ended. The writes (fsync) run in a worker thread, off the event loop."""
        while True:
            # asyncio.timeout turns only its own expiry into TimeoutError: a cancellation always gets through.
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(self.settings.journal.interval_s):
                    await self._journal_due.wait()
            self._journal_due.clear()
            await self._flush_journal()

    async def _flush_journal(self) -> None:
        if self.core.latest is None:
            return
        record = self._journal_record()
        try:
            if record is not None:
                inline = self._inline
                snap_job = self.snapshot.job
                if inline is not None and snap_job is not None and inline[0] == snap_job.id and not inline[2]:
                    await asyncio.to_thread(self.journal.keep_program, inline[1])
                    self._inline = (inline[0], inline[1], True)
                await asyncio.to_thread(self.journal.write, record)
                self._journaled = True
            elif self._journaled and self.snapshot.job is None:
                # The job this tetherd journaled has ended. (A record it never wrote, an interrupted job still
                # being loaded at start-up, is not its to clear.)
                await asyncio.to_thread(self.journal.clear)
                self._journaled = False
        except OSError as exc:
            log.error("cannot write the job journal %s: %s", self.journal.path, exc)

    def request_stop(self) -> None:
        self._stopping.set()

    def _topics(self) -> Topics:
        topics = Topics(self._planner_topics)
        topics.add("status", lambda: (self.core.sequence, self.status().model_dump(mode="json")))
        topics.add("setpoints", self._setpoint_sample)
        topics.add("feedback", self._feedback_sample)
        return topics

    def _planner_topics(self) -> dict[str, Source]:
        """The planner's topics are sampled in the core at the rate subscribers ask (_send_topic_periods); a
        subscriber gets the newest sample the core sent, stamped with the tick it was taken at."""
        def newest(name: str) -> Source:
            def sample() -> tuple[int, dict[str, Any]]:
                found = self.core.samples.get(name)
                if found is None:
                    raise LookupError(f"no sample of {name} yet")
                return found

            return sample

        return {name: newest(name) for name in self.planner.topics()}

    def _send_topic_periods(self) -> None:
        planner_topics = set(self.planner.topics())
        periods: dict[str, float] = {}
        for sub in self.hub.subscriptions:
            for name in sub.names:
                if name in planner_topics:
                    periods[name] = min(periods.get(name, math.inf), sub.period_s)
        recorded = self.recorder.planner_period_s()
        if recorded is not None:
            for name in planner_topics:
                periods[name] = min(periods.get(name, math.inf), recorded)
        wanted_hz = max((1.0 / sub.period_s for sub in self.hub.subscriptions), default=0.0)
        if self.core.latest is not None:
            self.core.tell("topics", periods, wanted_hz)

    def _setpoint_sample(self) -> tuple[int, dict[str, Any]]:
        snap = self.snapshot
        return self.core.sequence, {"t": snap.t, "tick": snap.tick, "axes": list(self.settings.axes),
                                    "position": snap.position, "velocity": snap.velocity}

    def _feedback_sample(self) -> tuple[int, dict[str, Any]]:
        snap = self.snapshot
        return self.core.sequence, {"t": snap.t, "tick": snap.tick, "axes": list(self.settings.axes),
                                    "position": snap.feedback_position, "velocity": snap.feedback_velocity}

    # ----- settings --------------------------------------------------------------------------------------------

    async def _watch_settings(self) -> None:
        # Watch the folder: editors replace the file by renaming, which a watch on the file itself would lose. The
        # watcher's thread wakes (and takes the GIL) every step: 250 ms keeps an idle tetherd's cost down and still
        # reloads within half a second of a save.
        folder = os.path.dirname(os.path.abspath(self.source))
        async for changes in awatch(folder, debounce=250, step=250):
            if any(os.path.abspath(path) == os.path.abspath(self.source) for _, path in changes):
                await self._reload_logged("file change")

    async def _reload_logged(self, why: str) -> None:
        try:
            result = await self.reload()
            log.info("settings reloaded (%s): %s", why, ", ".join(result.changed) or "no change")
        except RpcError as exc:
            log.error("settings reload (%s) refused: %s", why, exc.message)

    async def reload(self) -> m.ReloadResult:
        """Re-read the settings file; systemd sees RELOADING=1 until it is done, applied or refused."""
        self.notifier.reloading()
        try:
            return await self._reload_file()
        finally:
            self.notifier.ready(self._status_line())

    async def _reload_file(self) -> m.ReloadResult:
        async with self._reload_lock:
            try:
                new = await asyncio.to_thread(load_settings, Path(self.source))
                prepared = await self.simulators.prepare(new, self.source) if self.simulators else None
            except SettingsError as exc:
                self.last_error = str(exc)
                self._changed()
                raise RpcError(ErrorCode.INVALID_SETTINGS, str(exc),
                               {"file": exc.source, "errors": [{"field": f, "message": r} for f, r in exc.errors]}
                               ) from None
            if prepared is None:
                changed, restart = await self._apply(new)
            else:
                assert self.simulators is not None
                try:
                    changed, restart = await self._apply(prepared.settings)
                except BaseException:
                    await self.simulators.discard(prepared)
                    raise
                await self.simulators.commit(prepared)
            self.loaded_at = time.time()
            self.last_error = None
            self._changed()
            return m.ReloadResult(source=self.source, changed=changed, restart_needed=restart)

    async def _apply(self, new: Settings) -> tuple[list[str], list[str]]:
        """Make ``new`` the settings in force; refuses idle-only changes while a job is loaded or running."""
        changes = list(changed_fields(self.settings, new))
        idle_only = [path for path, flags in changes if not flags.get("live")]
        snap = self.snapshot
        if idle_only and not snap.idle:
            message = (f"{', '.join(idle_only)} can only change with the machine idle "
                       f"(it is {snap.state.value} with a job loaded); stop the job first")
            self.last_error = message
            self._changed()
            raise RpcError(ErrorCode.BUSY, message, {"fields": idle_only})
        rebuild = any(path.split(".")[0] in STRUCTURAL for path in idle_only)
        await self.core.call("apply", new, self.source, rebuild)
        if rebuild:
            self.planner = _shadow_planner(new)
            self.server.routes = self.routes = self._routes()
        self.recorder.configure(new)
        logging.getLogger("tether").setLevel(new.logging.level)
        if new.machine.name != self.settings.machine.name or new.journal.path != self.settings.journal.path:
            # Idle (checked above): no job's record is left behind. The new name's journal is owned afresh.
            self.journal.release()
            self.journal = _journal_of(new)
            self.interrupted_error = self.journal.own()
        self.server.max_frame_bytes = new.server.max_frame_bytes
        self.server.max_connections = new.server.max_connections
        self.server.access_from(new.server)
        self.settings = new
        self._send_topic_periods()  # a new planner's topics, a new recording rate
        self._changed()
        return [p for p, _ in changes], [p for p, flags in changes if flags.get("restart")]

    # ----- methods ---------------------------------------------------------------------------------------------

    def _routes(self) -> dict[str, Route]:
        handlers: dict[str, Callable[..., Awaitable[BaseModel]]] = {
            "ping": self._ping, "status": self._status, "load": self._load, "start": self._event(Event.START),
            "pause": self._event(Event.PAUSE), "resume": self._resume, "reverse": self._event(Event.REVERSE),
            "stop": self._stop, "estop": self._estop, "clear": self._clear, "set": self._set,
            "settings.get": self._settings_get, "reload": self._reload, "subscribe": self._subscribe,
            "unsubscribe": self._unsubscribe, "schema": self._schema,
            "calibrate.tension": self._calibrate_tension, "calibrate.release": self._calibrate_release,
            "calibrate.sample": self._calibrate_sample,
        }
        routes = {name: Route(m.METHODS[name], handler) for name, handler in handlers.items()}
        if self.simulators is not None:
            sim_handlers = {"sim.inject": self._inject, "sim.faults": self._faults, "sim.state": self._sim_state}
            routes |= {name: Route(SIM_METHODS[name], handler) for name, handler in sim_handlers.items()}
        for name, method in self.planner.methods().items():
            spec = m.MethodSpec(method.params, method.result, method.access, method.summary)
            routes[name] = Route(spec, self._planner_method(name))
        return routes

    async def call(self, method: str, params: dict[str, Any]) -> BaseModel:
        """A method called from inside tetherd (the Klippy endpoint): the same handler and checks a request on
        the socket gets. Subscriptions belong to a connection and cannot be called so."""
        if method in ("subscribe", "unsubscribe"):
            raise ValueError(f"{method} needs a connection")
        route = self.routes[method]
        try:
            checked = route.spec.params.model_validate(params)
        except ValidationError as exc:
            raise RpcError(ErrorCode.INVALID_PARAMS, str(exc)) from None
        return await route.handler(checked, cast(Connection, None))

    def _planner_method(self, name: str) -> Callable[[BaseModel, Connection], Awaitable[BaseModel]]:
        async def route(params: BaseModel, conn: Connection) -> BaseModel:
            result: BaseModel = await self._core_call("method", name, params)
            return result

        return route

    async def _core_call(self, name: str, *args: Any) -> Any:
        try:
            return await self.core.call(name, *args)
        except CoreGone as exc:
            raise RpcError(ErrorCode.FAULT, str(exc)) from None

    def status(self) -> m.StatusResult:
        snap = self.snapshot
        cached = self._status_cache
        if cached is not None and cached[0] is snap and cached[1] == self._soft_version:
            return cached[2]
        job = snap.job
        job_status = None
        if job is not None:
            reached, duration, rate = snap.progress
            job_status = m.JobStatus(name=job.name, progress=min(1.0, reached / duration) if duration > 0 else 1.0,
                                     elapsed_s=reached, duration_s=duration, speed_factor=snap.speed_factor,
                                     rate=rate)
        units = [axis.UNIT.replace("_", "/") for axis in self.settings.axes.values()]
        result = m.StatusResult(
            machine=self.settings.machine.name, state=snap.state, reason=snap.reason,
            allowed=client_events(snap.state), job=job_status,
            loop=m.LoopStats.model_validate(snap.loop),
            axes=[m.AxisStatus(name=name, unit=units[i], setpoint=snap.position[i], velocity=snap.velocity[i],
                               feedback=snap.feedback_position[i])
                  for i, name in enumerate(self.settings.axes)],
            transports=[m.TransportStatus.model_validate(t) for t in snap.transports],
            settings=m.SettingsStatus(source=self.source, loaded_at=self.loaded_at, last_error=self.last_error),
            planner={"kind": self.settings.planner.kind, "loading": self.loading, **snap.planner},
            uptime_s=time.monotonic() - self.started, tension_n=snap.tension_n,
            interrupted=self.interrupted_error or (
                f"{self.interrupted['job']['name']} at line {self.interrupted['planner'].get('line', '?')}"
                if self.interrupted else None))
        self._status_cache = (snap, self._soft_version, result)
        return result

    async def _ping(self, params: BaseModel, conn: Connection) -> m.PingResult:
        return m.PingResult(monotonic_s=time.monotonic())

    async def _status(self, params: BaseModel, conn: Connection) -> m.StatusResult:
        return self.status()

    def _event(self, event: Event) -> Callable[[BaseModel, Connection], Awaitable[m.TransitionResult]]:
        async def handler(params: BaseModel, conn: Connection) -> m.TransitionResult:
            return await self._transition(event)

        return handler

    async def _transition(self, event: Event) -> m.TransitionResult:
        previous, state = await self._core_call("fire", event)
        return m.TransitionResult(state=state, previous=previous)

    async def _stop(self, params: BaseModel, conn: Connection) -> m.TransitionResult:
        if self.preflight.cancel():  # a stop while a program is being read ends its preflight
            log.info("stop: the preflight under way was cancelled")
            state = self.snapshot.state
            if (state, Event.STOP) not in TRANSITIONS:
                return m.TransitionResult(state=state, previous=state)
        return await self._transition(Event.STOP)

    async def _resume(self, params: BaseModel, conn: Connection) -> m.TransitionResult:
        """Continue: a paused or reversing job goes forward, a job in ready after a fault continues where it
        stopped, and the job a crash interrupted continues from its journal (with or without from_journal)."""
        assert isinstance(params, m.ResumeParams)
        record, job = self.interrupted, self.snapshot.job
        interrupted = record is not None and job is not None and job.id == self._interrupted_job
        if not params.from_journal and not (interrupted and self.snapshot.state is State.READY):
            return await self._transition(Event.RESUME)
        if record is None or job is None or job.id != self._interrupted_job:
            raise RpcError(ErrorCode.NOT_FOUND, self.interrupted_error or "no interrupted job to resume: the "
                           "journal was empty when tetherd started")
        try:
            previous, state = await self._core_call("restore", record.get("planner") or {})
        except RpcError as exc:
            if exc.code == ErrorCode.JOB_ERROR:  # the record does not fit: it never will, keep it for inspection
                self.journal.set_aside(exc.message)
                self.interrupted, self.interrupted_error = None, f"the journal record was set aside: {exc.message}"
                self._changed()
            raise
        self.interrupted = self.interrupted_error = None
        self._changed()
        return m.TransitionResult(state=state, previous=previous)

    async def _estop(self, params: BaseModel, conn: Connection) -> m.EstopResult:
        assert isinstance(params, m.EstopParams)
        previous, state, cut_at_s = await self._core_call("estop", params.reason)
        return m.EstopResult(state=state, previous=previous, cut_at_s=cut_at_s)

    async def _clear(self, params: BaseModel, conn: Connection) -> m.TransitionResult:
        previous, state = await self._core_call("clear")
        return m.TransitionResult(state=state, previous=previous)

    async def _prepare_and_begin(self, source: JobSource) -> JobView:
        """Preflight ``source`` in the worker process, then make it current in the core."""
        state = self.snapshot.state
        if (state, Event.LOAD) not in TRANSITIONS:
            raise illegal(IllegalTransition(state, Event.LOAD))
        self.loading = True
        self._changed()
        try:
            job = await self.preflight.prepare(self.settings, source)
        except JobError as exc:
            raise job_error(exc) from None
        except PreflightCancelled:
            raise RpcError(ErrorCode.BUSY, f"loading {source.name} was cancelled (a newer load, a stop or "
                           "shutdown)") from None
        finally:
            self.loading = False
            self._changed()
        view: JobView = await self._core_call("begin", job)
        return view

    async def _load(self, params: BaseModel, conn: Connection) -> m.JobInfo:
        assert isinstance(params, m.LoadParams)
        name = params.name or (os.path.basename(params.path) if params.path else "inline")
        # Checked first: a load that is refused (a path outside the folders, a file over the cap) leaves a
        # preflight under way alone.
        path = checked_program(params.path, program_dirs(self.settings.server.program_dirs, self.source),
                               self.settings.server.max_program_bytes) if params.path is not None else None
        if self.preflight.cancel():  # a newer load replaces the one being read
            log.info("load: the preflight under way was cancelled for %s", params.path or "an inline program")
            await asyncio.sleep(0)  # let the cancelled load reply first
        view = await self._prepare_and_begin(JobSource(name=name, path=path, text=params.program))
        self._inline = (view.id, params.program, False) if params.program is not None else None
        log.info("loaded %s (%.1f s)", view.name, view.duration_s)
        return m.JobInfo(name=view.name, duration_s=view.duration_s, summary=view.summary)

    async def _set(self, params: BaseModel, conn: Connection) -> m.SetResult:
        assert isinstance(params, m.SetParams)
        live = {"speed_factor": "speed", "extrude_factor": "extrude"}.get(params.path)
        if live is not None:  # the planner's live factors, set in the core
            if not isinstance(params.value, int | float) or isinstance(params.value, bool):
                raise RpcError(ErrorCode.INVALID_PARAMS, f"{params.path} must be a number", {"field": "value"})
            effective = await self._core_call(live, float(params.value))
            return m.SetResult(path=params.path, value=effective)
        try:
            new = with_value(self.settings, params.path, params.value)
        except SettingsError as exc:
            field, reason = exc.errors[0]
            raise RpcError(ErrorCode.INVALID_PARAMS, f"{field}: {reason}", {"field": field}) from None
        await self._apply(new)
        value: Any = new.model_dump(mode="json")
        for part in params.path.split("."):
            value = value[part]
        return m.SetResult(path=params.path, value=value)

    async def _settings_get(self, params: BaseModel, conn: Connection) -> m.SettingsGetResult:
        return m.SettingsGetResult(source=self.source, settings=self.settings.model_dump(mode="json"))

    async def _reload(self, params: BaseModel, conn: Connection) -> m.ReloadResult:
        return await self.reload()

    async def _subscribe(self, params: BaseModel, conn: Connection) -> m.SubscribeResult:
        assert isinstance(params, m.SubscribeParams)
        for topic in params.topics:
            if topic not in self.topics:
                raise RpcError(ErrorCode.NOT_FOUND, f"no topic {topic!r} (topics: {', '.join(self.topics.names())})",
                               {"field": "topics"})
        names = list(dict.fromkeys(params.topics))
        sub = Subscription(self.hub, names, params.rate_hz, conn.writer)
        conn.subscriptions[sub.id] = sub
        return m.SubscribeResult(subscription=sub.id, topics=names)

    async def _unsubscribe(self, params: BaseModel, conn: Connection) -> m.Empty:
        assert isinstance(params, m.UnsubscribeParams)
        sub = conn.subscriptions.pop(params.subscription, None)
        if sub is None:
            raise RpcError(ErrorCode.NOT_FOUND, f"no subscription {params.subscription} on this connection")
        sub.cancel()
        return m.Empty()

    async def _inject(self, params: BaseModel, conn: Connection) -> InjectResult:
        assert isinstance(params, InjectParams) and self.simulators is not None
        try:
            detail = await self.simulators.inject(params.transport, params.fault, params.address, params.value)
        except LookupError as exc:
            raise RpcError(ErrorCode.NOT_FOUND, str(exc), {"field": "transport"}) from None
        except ValueError as exc:
            raise RpcError(ErrorCode.INVALID_PARAMS, str(exc)) from None
        return InjectResult(transport=params.transport, fault=params.fault, detail=detail)

    async def _faults(self, params: BaseModel, conn: Connection) -> FaultsResult:
        assert self.simulators is not None
        return FaultsResult(transports=await self.simulators.faults())

    async def _sim_state(self, params: BaseModel, conn: Connection) -> SimStateResult:
        assert self.simulators is not None
        return SimStateResult(transports=await self.simulators.state())

    # ----- calibration (torque mode, still readings) -----------------------------------------------------------

    def _calibration(self) -> Any:
        """The G-code planner's options (GcodeOptions): its cables and [calibration] section."""
        if self.settings.planner.kind != "gcode":
            raise RpcError(ErrorCode.METHOD_NOT_FOUND, f"calibration is for the cable printer: the planner in force "
                           f"is {self.settings.planner.kind!r}")
        from tether.planners.gcode.options import GcodeOptions  # late: only a cable printer's tetherd needs it

        return GcodeOptions.model_validate(self.settings.planner.options)

    async def _calibrate_tension(self, params: BaseModel, conn: Connection) -> m.CalibrateTensionResult:
        assert isinstance(params, m.CalibrateTensionParams)
        options = self._calibration()
        tension_n = params.tension_n or options.calibration.tension_n
        cables = list(options.cables)
        transports = await self._core_call("tension", cables, tension_n, options.calibration.max_speed_mm_s)
        self._tensioned_at_s = time.monotonic()
        log.info("calibration: %d cables at %g N", len(cables), tension_n)
        return m.CalibrateTensionResult(cables=cables, tension_n=tension_n, transports=transports)

    async def _calibrate_release(self, params: BaseModel, conn: Connection) -> m.CalibrateReleaseResult:
        released = await self._core_call("release")
        return m.CalibrateReleaseResult(released=released, state=self.snapshot.state)

    async def _calibrate_sample(self, params: BaseModel, conn: Connection) -> m.CalibrateSampleResult:
        """Follow the snapshots until every cable's average over the first half of the window and over the second
        agree within still_mm; the readings are the window's mean (the encoders' noise averages out). Readings from
        the winches' take-up of slack (TAKE_UP_S after tensioning) are left out: a few of them from before a small
        jump pass the halves' test and pull the mean by hundredths of a mm, which the fit turns into tenths."""
        assert isinstance(params, m.CalibrateSampleParams)
        options = self._calibration()
        settle_s = params.settle_s or options.calibration.settle_s
        still_mm = params.still_mm or options.calibration.still_mm
        names = list(self.settings.axes)
        cables = list(options.cables)
        index = [names.index(c) for c in cables]
        started = time.monotonic()
        window: list[tuple[float, list[float]]] = []
        last_tick = -1
        while True:
            snap = self.snapshot
            if snap.tension_n is None:
                why = f": {snap.state.value}, {snap.reason}" if snap.reason else ""
                raise RpcError(ErrorCode.FAULT, f"the cables are not tensioned{why}")
            if snap.tick != last_tick and snap.t >= self._tensioned_at_s + TAKE_UP_S:
                last_tick = snap.tick
                readings = [snap.feedback_position[i] for i in index]
                if any(r is None for r in readings):
                    window = []
                else:
                    window.append((snap.t, cast(list[float], readings)))
                    window = [w for w in window if w[0] >= snap.t - settle_s]
                    found = _still(window, settle_s, still_mm)
                    if found is not None:
                        mean, spread = found
                        return m.CalibrateSampleResult(name=params.name, cables=cables, readings_mm=mean,
                                                       spread_mm=spread, count=len(window),
                                                       waited_s=time.monotonic() - started)
            if time.monotonic() - started > params.timeout_s:
                raise RpcError(ErrorCode.BUSY, f"the cables did not keep still within {still_mm:g} mm over "
                               f"{settle_s:g} s for {params.timeout_s:g} s: is the effector moving?")
            await asyncio.sleep(0.005)

    async def _schema(self, params: BaseModel, conn: Connection) -> m.SchemaResult:
        # Building it takes ~10 ms: once per set of routes, not once per request.
        if self._schema_cache is None or self._schema_cache[0] is not self.routes:
            self._schema_cache = (self.routes, m.schema_of({name: route.spec for name, route in self.routes.items()}))
        return self._schema_cache[1]


def _still(window: list[tuple[float, list[float]]], settle_s: float, still_mm: float
           ) -> tuple[list[float], list[float]] | None:
    """Mean and standard deviation of each reading over ``window`` ((t, readings) oldest first) when it spans
    ``settle_s`` and its halves' means agree within ``still_mm``; else None."""
    if len(window) < 4 or window[-1][0] - window[0][0] < 0.95 * settle_s:
        return None
    import numpy as np  # late: most tetherds never calibrate

    values = np.array([w[1] for w in window])
    half = len(values) // 2
    if float(np.max(np.abs(values[:half].mean(axis=0) - values[half:].mean(axis=0)))) > still_mm:
        return None
    return values.mean(axis=0).tolist(), values.std(axis=0).tolist()


def _journal_of(settings: Settings) -> Journal:
    path = settings.journal.path
    return Journal(Path(path) if path else default_path(settings.machine.name))


def _shadow_planner(settings: Settings) -> Planner:
    """A planner built from the settings on this side, for what it declares (methods, topics): it never runs."""
    cls = planner_class(settings.planner.kind)
    return cls(cls.Options.model_validate(settings.planner.options), axis_spec(settings))
