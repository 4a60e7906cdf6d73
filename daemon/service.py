"""tetherd as a whole: settings, the machine, the motion loop and the socket server, wired together.

Method handlers live here because each is a few lines that join the protocol to the machine; the machine itself
knows nothing about JSON-RPC.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import signal
import socket
import time
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

from pydantic import BaseModel
from watchfiles import awatch

from tether.daemon.journal import Journal, JournalError, default_path
from tether.daemon.loop import MotionLoop, TickInfo
from tether.daemon.machine import Machine, NotAtRest, WireBudgetExceeded, nan_to_none
from tether.daemon.notify import Notifier, Watchdog, watchdog_interval_ns
from tether.daemon.programs import checked_program, program_dirs
from tether.daemon.pubsub import Hub, Subscription, Topics
from tether.daemon.server import Connection, Route, Server
from tether.daemon.settings import Settings, SettingsError, changed_fields, load_settings, with_value
from tether.daemon.simulators import FaultsResult, InjectParams, InjectResult, SimulatorHost
from tether.daemon.state import MOVING, Event, IllegalTransition, State, allowed_events
from tether.daemon.transports.base import Transport
from tether.planners.base import JobError, JobSource
from tether.protocol import messages as m
from tether.protocol.errors import ErrorCode, RpcError

log = logging.getLogger(__name__)

#: Settings sections whose change means building the machine again (transports reopened).
STRUCTURAL = ("axes", "transports", "planner")
#: How long SIGTERM waits for a controlled stop before it cuts the drives.
SHUTDOWN_STOP_S = 10.0


class Service:
    def __init__(self, settings: Settings, source: str, *, simulators: SimulatorHost | None = None) -> None:
        self.settings = settings
        self.simulators = simulators  # --sim: every settings file read later is simulated too
        self.source = source
        self.loaded_at = time.time()
        self.last_error: str | None = None
        self.started = time.monotonic()
        self.machine = Machine(settings)
        self.loop = MotionLoop(settings.loop.rate_hz, self._tick, gc_in_slack=settings.loop.gc_in_slack,
                               spin_us=_spin(settings))
        self.topics = self._topics()
        self.hub = Hub(self.topics)
        self.routes = self._routes()
        self.server = Server(self.routes, max_frame_bytes=settings.server.max_frame_bytes,
                             max_connections=settings.server.max_connections)
        self.server.access_from(settings.server)
        self._reload_lock = asyncio.Lock()
        self._stopping = asyncio.Event()
        journal = settings.journal.path
        self.journal = Journal(Path(journal) if journal else default_path(settings.machine.name))
        self.interrupted: dict[str, Any] | None = None  # the journal record of a job a crash interrupted
        self._interrupted_job: object = None
        self.interrupted_error: str | None = None
        # The job loaded from inline text, the text, and whether the journal holds it yet.
        self._inline: tuple[object, str, bool] | None = None
        self._journal_due = asyncio.Event()
        self._journal_state: State | None = None
        self.notifier = Notifier()
        self.watchdog = Watchdog(self.notifier, watchdog_interval_ns())
        self._notified_state: State | None = None
        self._schema_cache: tuple[dict[str, Route], m.SchemaResult] | None = None

    def _tick(self, info: TickInfo) -> None:
        self.machine.tick(info)
        self.hub.after_tick()
        if self.machine.state.state is not self._journal_state:  # every state change is journaled at once
            self._journal_state = self.machine.state.state
            self._journal_due.set()
        self.watchdog.tick(info.started_ns)
        if self.machine.state.state is not self._notified_state:
            self.notifier.status(self._status_line())

    def _status_line(self) -> str:
        """One line for `systemctl status`: the state, why, and the job."""
        state = self._notified_state = self.machine.state.state
        job = self.machine.planner.job
        reason = self.machine.state.reason
        return (f"{self.settings.machine.name}: {state.value}" + (f" ({reason})" if reason else "")
                + (f", job {job.name}" if job is not None else ""))

    # ----- lifecycle -------------------------------------------------------------------------------------------

    async def run(self, sock: socket.socket, watch: bool = True) -> None:
        await self.machine.open(keep_going=True)  # a device that is not ready: up in fault, `clear` retries
        self.interrupted_error = self.journal.own()  # None, or why another tetherd's journal is left alone
        await self._load_interrupted()
        await self.server.start(sock)
        loop = asyncio.get_running_loop()
        loop.add_signal_handler(signal.SIGTERM, self._stopping.set)
        loop.add_signal_handler(signal.SIGINT, self._stopping.set)
        loop.add_signal_handler(signal.SIGHUP, lambda: loop.create_task(self._reload_logged("SIGHUP")))
        tasks = [loop.create_task(self.loop.run(), name="motion-loop"),
                 loop.create_task(self._keep_journal(), name="journal")]
        if watch and os.path.exists(self.source):
            tasks.append(loop.create_task(self._watch_settings(), name="settings-watch"))
        stopper = loop.create_task(self._stopping.wait())
        log.info("tetherd ready: %s, %d axes, %g Hz", self.settings.machine.name, len(self.machine.axes.names),
                 self.loop.rate_hz)
        self.notifier.ready(self._status_line())
        await asyncio.wait([tasks[0], stopper], return_when=asyncio.FIRST_COMPLETED)
        stopper.cancel()
        died = tasks[0].done() and tasks[0].exception() is not None
        await self._shutdown(tasks, loop_alive=not died)
        if died:
            tasks[0].result()  # re-raise the loop's failure, now that the drives are safe

    async def _shutdown(self, tasks: list[asyncio.Task[None]], *, loop_alive: bool) -> None:
        log.info("stopping: %s", self.machine.state.state.value)
        self.notifier.stopping()
        if not loop_alive:  # nothing can run a controlled stop any more
            self.machine.estop("the motion loop failed")
        elif self.machine.state.can(Event.STOP) and self.machine.state.state in MOVING:
            self.machine.fire(Event.STOP)
        deadline = time.monotonic() + SHUTDOWN_STOP_S
        while self.machine.state.state in MOVING and time.monotonic() < deadline:
            await asyncio.sleep(0.01)
        if self.machine.state.state in MOVING:
            self.machine.estop("shutdown: the controlled stop took too long")
        self.loop.stop()
        await self.server.close()
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task
        await self.machine.close()
        self.journal.release()
        self.notifier.close()

    # ----- the job journal -------------------------------------------------------------------------------------

    async def _load_interrupted(self) -> None:
        """A record left in the journal is a job a crash or power loss interrupted: load it (ready), so that
        `resume --from-journal` continues it where it was."""
        try:
            record = self.journal.read()
        except JournalError as exc:
            self.interrupted_error = f"the journal could not be used: {exc}"
            self.journal.set_aside(str(exc))
            return
        if record is None:
            return
        machine = record.get("machine", self.settings.machine.name)
        if machine != self.settings.machine.name:
            # Another machine's interrupted job (a journal path two settings files share): kept for that machine.
            aside = self.journal.set_aside(f"it is machine {machine!r}'s, this is {self.settings.machine.name!r}")
            self.interrupted_error = (f"the journal held machine {machine!r}'s interrupted job, not this machine's; "
                                      f"it is kept as {aside}")
            return
        job, snapshot = record.get("job") or {}, record.get("planner") or {}
        where = f"line {snapshot['line']}" if "line" in snapshot else "its last recorded point"
        try:
            loaded = await self.machine.load(JobSource(name=str(job.get("name", "interrupted")),
                                                       path=str(job["path"])))
        except (JobError, KeyError) as exc:
            self.interrupted_error = f"the interrupted job {job.get('name')!r} cannot be loaded again: {exc}"
            log.error("%s", self.interrupted_error)
            return
        if loaded.summary().get("sha256", snapshot.get("sha256")) != snapshot.get("sha256"):
            self.interrupted_error = (f"{job['path']} has changed since it was interrupted (content hash differs); "
                                      "`resume --from-journal` will refuse it")
            log.error("%s", self.interrupted_error)
        self.interrupted, self._interrupted_job = record, loaded
        log.warning("job %s was interrupted at %s; it is loaded: `tetherctl resume --from-journal` continues it, "
                    "`start` runs it from the beginning", loaded.name, where)

    def _journal_record(self) -> dict[str, Any] | None:
        job = self.machine.planner.job
        if self.interrupted is not None:
            if job is self._interrupted_job:
                return None  # the interrupted job's record stays as it is until it is resumed
            self.interrupted = self.interrupted_error = None  # it was stopped or replaced: the journal moves on
        if job is None:
            return None
        path = getattr(job, "path", None)
        if path is None:
            if self._inline is None or self._inline[0] is not job:
                return None
            path = str(self.journal.program_path)  # _keep_journal stores the text there before this record
        return {"machine": self.settings.machine.name, "job": {"name": job.name, "path": path},
                "state": self.machine.state.state.value,
                "reason": self.machine.state.reason, "written_at": time.time(),
                "planner": self.machine.planner.snapshot()}

    async def _keep_journal(self) -> None:
        """Write the journal at a bounded rate while a job is loaded, at once on a state change; clear it when
        the job has ended. The writes (fsync) run in a worker thread, off the event loop."""
        had_job = False
        while True:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._journal_due.wait(), self.settings.journal.interval_s)
            self._journal_due.clear()
            record = self._journal_record()
            try:
                if record is not None:
                    inline = self._inline
                    if inline is not None and inline[0] is self.machine.planner.job and not inline[2]:
                        await asyncio.to_thread(self.journal.keep_program, inline[1])
                        self._inline = (inline[0], inline[1], True)
                    await asyncio.to_thread(self.journal.write, record)
                    had_job = True
                elif had_job and self.machine.planner.job is None:
                    await asyncio.to_thread(self.journal.clear)
                    had_job = False
            except OSError as exc:
                log.error("cannot write the job journal %s: %s", self.journal.path, exc)

    def request_stop(self) -> None:
        self._stopping.set()

    def _topics(self) -> Topics:
        # Samplers look the machine up when they run: a settings reload may have replaced it.
        topics = Topics(lambda: self.machine.tick_index, lambda: self.machine.planner.topics())
        topics.add("status", lambda: self.status().model_dump(mode="json"))
        topics.add("setpoints", lambda: self.machine.setpoint_sample())
        topics.add("feedback", lambda: self.machine.feedback_sample())
        return topics

    # ----- settings --------------------------------------------------------------------------------------------

    async def _watch_settings(self) -> None:
        # Watch the folder: editors replace the file by renaming, which a watch on the file itself would lose.
        folder = os.path.dirname(os.path.abspath(self.source))
        async for changes in awatch(folder, debounce=200, step=50):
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
            return m.ReloadResult(source=self.source, changed=changed, restart_needed=restart)

    async def _apply(self, new: Settings) -> tuple[list[str], list[str]]:
        """Make ``new`` the settings in force; refuses idle-only changes while a job is loaded or running."""
        changes = list(changed_fields(self.settings, new))
        idle_only = [path for path, flags in changes if not flags.get("live")]
        if idle_only and not self.machine.idle:
            message = (f"{', '.join(idle_only)} can only change with the machine idle "
                       f"(it is {self.machine.state.state.value} with a job loaded); stop the job first")
            self.last_error = message
            raise RpcError(ErrorCode.BUSY, message, {"fields": idle_only})
        if any(path.split(".")[0] in STRUCTURAL for path in idle_only):
            await self._rebuild(new)
        if new.loop.rate_hz != self.settings.loop.rate_hz:
            self.loop.request_rate(new.loop.rate_hz)
            self.machine.rate_hz = new.loop.rate_hz
        self.loop.spin_us = _spin(new)
        logging.getLogger("tether").setLevel(new.logging.level)
        self.server.max_frame_bytes = new.server.max_frame_bytes
        self.server.max_connections = new.server.max_connections
        self.server.access_from(new.server)
        self.settings = new
        return [p for p, _ in changes], [p for p, flags in changes if flags.get("restart")]

    async def _rebuild(self, new: Settings) -> None:
        """Swap in a machine built from ``new`` (idle only). If it cannot open, the old one stays."""
        replacement = Machine(new)
        old = self.machine
        await old.close()
        try:
            await replacement.open()
        except Exception as exc:
            await old.open()
            raise RpcError(ErrorCode.INVALID_SETTINGS, f"new settings cannot open their transports: {exc}") from None
        replacement.state = old.state
        self.machine = replacement
        self.server.routes = self.routes = self._routes()

    # ----- methods ---------------------------------------------------------------------------------------------

    def _routes(self) -> dict[str, Route]:
        handlers: dict[str, Callable[..., Awaitable[BaseModel]]] = {
            "ping": self._ping, "status": self._status, "load": self._load, "start": self._event(Event.START),
            "pause": self._event(Event.PAUSE), "resume": self._resume, "reverse": self._event(Event.REVERSE),
            "stop": self._event(Event.STOP), "estop": self._estop, "clear": self._clear, "set": self._set,
            "settings.get": self._settings_get, "reload": self._reload, "subscribe": self._subscribe,
            "unsubscribe": self._unsubscribe, "schema": self._schema,
        }
        routes = {name: Route(m.METHODS[name], handler) for name, handler in handlers.items()}
        if self.simulators is not None:
            routes["sim.inject"] = Route(m.MethodSpec(InjectParams, InjectResult, "control",
                                                      "make a simulated device show a fault (--sim)"), self._inject)
            routes["sim.faults"] = Route(m.MethodSpec(m.NoParams, FaultsResult, "read",
                                                      "the faults each simulated transport can show (--sim)"),
                                         self._faults)
        for name, method in self.machine.planner.methods().items():
            spec = m.MethodSpec(method.params, method.result, method.access, method.summary)
            routes[name] = Route(spec, _planner_handler(method.handler))
        return routes

    def status(self) -> m.StatusResult:
        machine = self.machine
        job = machine.planner.job
        job_status = None
        if job is not None:
            reached, duration, rate = machine.planner.progress()
            job_status = m.JobStatus(name=job.name, progress=min(1.0, reached / duration) if duration > 0 else 1.0,
                                     elapsed_s=reached, duration_s=duration,
                                     speed_factor=machine.planner.speed_factor, rate=rate)
        axes = machine.axes
        fb = nan_to_none(machine.feedback.position)
        return m.StatusResult(
            machine=self.settings.machine.name, state=machine.state.state, reason=machine.state.reason,
            allowed=_client_events(machine.state.state), job=job_status,
            loop=self.loop.stats(),
            axes=[m.AxisStatus(name=name, unit=axes.units[i], setpoint=float(machine.limiter.position[i]),
                               velocity=float(machine.limiter.velocity[i]),
                               feedback=fb[i])
                  for i, name in enumerate(axes.names)],
            transports=[_transport_status(s.transport) for s in machine.slots],
            settings=m.SettingsStatus(source=self.source, loaded_at=self.loaded_at, last_error=self.last_error),
            planner={"kind": self.settings.planner.kind, "loading": machine.loading, **machine.planner.snapshot()},
            uptime_s=time.monotonic() - self.started,
            interrupted=self.interrupted_error or (
                f"{self.interrupted['job']['name']} at line {self.interrupted['planner'].get('line', '?')}"
                if self.interrupted else None))

    async def _ping(self, params: BaseModel, conn: Connection) -> m.PingResult:
        return m.PingResult(monotonic_s=time.monotonic())

    async def _status(self, params: BaseModel, conn: Connection) -> m.StatusResult:
        return self.status()

    def _event(self, event: Event) -> Callable[[BaseModel, Connection], Awaitable[m.TransitionResult]]:
        async def handler(params: BaseModel, conn: Connection) -> m.TransitionResult:
            return self._transition(event)

        return handler

    def _transition(self, event: Event) -> m.TransitionResult:
        try:
            previous, state = self.machine.fire(event)
        except IllegalTransition as exc:
            raise _illegal(exc) from None
        except WireBudgetExceeded as exc:
            raise self._over_budget(exc) from None
        log.info("%s: %s -> %s", event.value, previous.value, state.value)
        return m.TransitionResult(state=state, previous=previous)

    async def _resume(self, params: BaseModel, conn: Connection) -> m.TransitionResult:
        assert isinstance(params, m.ResumeParams)
        if not params.from_journal:
            return self._transition(Event.RESUME)
        record, job = self.interrupted, self.machine.planner.job
        if record is None or job is None:
            raise RpcError(ErrorCode.NOT_FOUND, self.interrupted_error or "no interrupted job to resume: the "
                           "journal was empty when tetherd started")
        if not self.machine.state.can(Event.START):
            raise _illegal(IllegalTransition(self.machine.state.state, Event.START))
        try:
            self.machine.planner.restore(job, self.machine.limiter.position, record.get("planner") or {})
        except JobError as exc:
            raise RpcError(ErrorCode.JOB_ERROR, str(exc)) from None
        self.interrupted = self.interrupted_error = None
        return self._transition(Event.START)

    async def _estop(self, params: BaseModel, conn: Connection) -> m.TransitionResult:
        assert isinstance(params, m.EstopParams)
        previous = self.machine.state.state
        state = self.machine.estop(params.reason)
        return m.TransitionResult(state=state, previous=previous)

    async def _clear(self, params: BaseModel, conn: Connection) -> m.TransitionResult:
        try:
            self.machine.check_clear()  # before the transports come back: never re-arm drives while braking
        except IllegalTransition as exc:
            raise _illegal(exc) from None
        except NotAtRest as exc:
            raise RpcError(ErrorCode.BUSY, str(exc)) from None
        try:
            await self.machine.recover_transports()
        except Exception as exc:
            raise RpcError(ErrorCode.FAULT, f"transports did not come back: {exc}") from None
        return self._transition(Event.CLEAR)

    async def _load(self, params: BaseModel, conn: Connection) -> m.JobInfo:
        assert isinstance(params, m.LoadParams)
        if self.machine.loading:
            raise RpcError(ErrorCode.BUSY, "another program is being loaded")
        name = params.name or (os.path.basename(params.path) if params.path else "inline")
        path = checked_program(params.path, program_dirs(self.settings.server.program_dirs, self.source)) \
            if params.path is not None else None
        source = JobSource(name=name, path=path, text=params.program)
        try:
            job = await self.machine.load(source)
        except IllegalTransition as exc:
            raise _illegal(exc) from None
        except WireBudgetExceeded as exc:
            raise self._over_budget(exc) from None
        except JobError as exc:
            data: dict[str, Any] = {**exc.data, **({"line": exc.line} if exc.line is not None else {})}
            raise RpcError(ErrorCode.JOB_ERROR, str(exc), data or None) from None
        self._inline = (job, params.program, False) if params.program is not None else None
        log.info("loaded %s (%.1f s)", job.name, job.duration_s)
        return m.JobInfo(name=job.name, duration_s=job.duration_s, summary=job.summary())

    async def _set(self, params: BaseModel, conn: Connection) -> m.SetResult:
        assert isinstance(params, m.SetParams)
        if params.path == "speed_factor":
            if not isinstance(params.value, int | float) or isinstance(params.value, bool):
                raise RpcError(ErrorCode.INVALID_PARAMS, "speed_factor must be a number", {"field": "value"})
            try:
                effective = self.machine.planner.set_speed(float(params.value))
            except JobError as exc:
                raise RpcError(ErrorCode.INVALID_PARAMS, str(exc), {"field": "value"}) from None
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

    def _over_budget(self, exc: WireBudgetExceeded) -> RpcError:
        return RpcError(ErrorCode.INVALID_SETTINGS, str(exc),
                        {"file": self.source, "errors": [{"field": "loop.rate_hz", "message": str(exc)}]})

    async def _inject(self, params: BaseModel, conn: Connection) -> InjectResult:
        assert isinstance(params, InjectParams) and self.simulators is not None
        try:
            detail = self.simulators.inject(params.transport, params.fault, params.address, params.value)
        except LookupError as exc:
            raise RpcError(ErrorCode.NOT_FOUND, str(exc), {"field": "transport"}) from None
        except ValueError as exc:
            raise RpcError(ErrorCode.INVALID_PARAMS, str(exc)) from None
        return InjectResult(transport=params.transport, fault=params.fault, detail=detail)

    async def _faults(self, params: BaseModel, conn: Connection) -> FaultsResult:
        assert self.simulators is not None
        return FaultsResult(transports=self.simulators.faults())

    async def _schema(self, params: BaseModel, conn: Connection) -> m.SchemaResult:
        # Building it takes ~10 ms, 2.5 ticks at 250 Hz: once per set of routes, not once per request (a client
        # asking in a loop would otherwise cost the motion loop its ticks).
        if self._schema_cache is None or self._schema_cache[0] is not self.routes:
            self._schema_cache = (self.routes, m.schema_of({name: route.spec for name, route in self.routes.items()}))
        return self._schema_cache[1]


def _transport_status(transport: Transport) -> m.TransportStatus:
    budget = transport.wire_budget()
    return m.TransportStatus(name=transport.name, kind=transport.kind, state=transport.state.value,
                             reason=transport.reason, max_rate_hz=budget.max_rate_hz if budget else None,
                             wire_budget=budget.detail if budget else None)


def _spin(settings: Settings) -> float | None:
    spin = settings.loop.spin_us
    return None if spin == "auto" else spin


def _client_events(state: State) -> list[Event]:
    return [e for e in allowed_events(state) if e is not Event.FINISHED and e is not Event.FAULT]


def _illegal(exc: IllegalTransition) -> RpcError:
    return RpcError(ErrorCode.ILLEGAL_TRANSITION,
                    f"cannot {exc.event.value} while {exc.state.value}; allowed here: "
                    f"{', '.join(e.value for e in _client_events(exc.state))}",
                    {"state": exc.state.value, "event": exc.event.value,
                     "allowed": [e.value for e in _client_events(exc.state)]})


def _planner_handler(handler: Callable[[BaseModel], Awaitable[BaseModel]]
                     ) -> Callable[[BaseModel, Connection], Awaitable[BaseModel]]:
    async def route(params: BaseModel, conn: Connection) -> BaseModel:
        try:
            return await handler(params)
        except JobError as exc:
            raise RpcError(ErrorCode.JOB_ERROR, str(exc), exc.data or None) from None

    return route
