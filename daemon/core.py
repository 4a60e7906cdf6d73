"""The real-time core: the motion loop, the machine and its transports, in a process of their own.

tetherd spawns it (``python -m tether.daemon.core FD``) and talks to it over one channel: commands in, replies
and a snapshot per tick out. Nothing else runs here: no socket server, no JSON, no preflight, no journal, no
simulator. A command is read between ticks and applied at once, so it lands at the next tick boundary; an e-stop
is applied the moment it is read. A tetherd that stops reading loses snapshots (counted), never ticks.

While nothing moves the loop ticks at ``loop.idle_rate_hz`` without spinning, so an idle machine costs little;
any command brings it back to ``loop.rate_hz`` at once, the next tick due immediately.
"""

from __future__ import annotations

import asyncio
import ctypes
import gc
import itertools
import logging
import os
import socket
import sys
import time
from collections.abc import Awaitable, Callable
from typing import Any

from pydantic import BaseModel

from tether.daemon.channel import Channel, ChannelClosed, receive_before_loop
from tether.daemon.logs import setup_logging
from tether.daemon.loop import MotionLoop, TickInfo
from tether.daemon.machine import MOTION, Machine, NotAtRest, TransportSlot, WireBudgetExceeded, nan_to_none
from tether.daemon.settings import Settings
from tether.daemon.snapshot import JobView, Snapshot
from tether.daemon.spawn import become_child, renice
from tether.daemon.state import Event, IllegalTransition, State, allowed_events
from tether.daemon.tension import NoTorqueMode, TensionRefused
from tether.daemon.transports.base import TransportError
from tether.planners.base import Job, JobError
from tether.protocol.errors import ErrorCode, RpcError

log = logging.getLogger("tether.daemon.core")

#: Loop figures and transport states are summarised this often (a percentile sort costs tens of µs); at rest
#: less often, since nothing moves and the counts (merged into every snapshot) stay current anyway.
STATS_PERIOD_S = 0.1
RESTING_STATS_PERIOD_S = 1.0
#: Unread snapshot bytes beyond which the core drops snapshots instead of buffering them.
MAX_BACKLOG_BYTES = 1 << 20
#: Nothing has moved for this long: the loop drops to its idle rate.
IDLE_AFTER_S = 0.5


def client_events(state: State) -> list[Event]:
    return [e for e in allowed_events(state) if e is not Event.FINISHED and e is not Event.FAULT]


def illegal(exc: IllegalTransition) -> RpcError:
    allowed = client_events(exc.state)
    return RpcError(ErrorCode.ILLEGAL_TRANSITION,
                    f"cannot {exc.event.value} while {exc.state.value}; allowed here: "
                    f"{', '.join(e.value for e in allowed)}",
                    {"state": exc.state.value, "event": exc.event.value, "allowed": [e.value for e in allowed]})


def tension_refused(exc: TensionRefused) -> RpcError:
    if isinstance(exc, NoTorqueMode):
        return RpcError(ErrorCode.INVALID_SETTINGS, str(exc), {"field": exc.field})
    return RpcError(ErrorCode.BUSY, str(exc))


def over_budget(exc: WireBudgetExceeded, source: str) -> RpcError:
    return RpcError(ErrorCode.INVALID_SETTINGS, str(exc),
                    {"file": source, "errors": [{"field": "loop.rate_hz", "message": str(exc)}]})


def job_error(exc: JobError) -> RpcError:
    data: dict[str, Any] = {**exc.data, **({"line": exc.line} if exc.line is not None else {})}
    return RpcError(ErrorCode.JOB_ERROR, str(exc), data or None)


def spin_of(settings: Settings) -> float | None:
    spin = settings.loop.spin_us
    return None if spin == "auto" else spin


class Core:
    """The machine and its loop, driven by commands from one channel."""

    def __init__(self, channel: Channel, settings: Settings, source: str) -> None:
        self.channel = channel
        self.settings = settings
        self.source = source
        self.machine = Machine(settings)
        self.loop = MotionLoop(settings.loop.rate_hz, self._tick, gc_in_slack=settings.loop.gc_in_slack,
                               spin_us=spin_of(settings))
        self._job_ids = itertools.count(1)
        self._job: JobView | None = None
        self._job_of: Job | None = None
        self._topic_periods: dict[str, float] = {}
        self._wanted_hz = 0.0  # the fastest rate a subscriber asked for: resting never ticks slower
        self._topic_due: dict[str, float] = {}
        self._stats_due = 0.0
        self._loop_figures: dict[str, Any] = {}
        self._transport_figures: list[dict[str, Any]] = []
        self._dropped = 0
        self._still_since: float | None = None
        self._last_started_ns = 0
        self._links: list[tuple[Any, str | None]] = []
        self._tasks: set[asyncio.Task[None]] = set()
        self._state_at_tick: State | None = None  # the state the planner's last step ran in
        self._ticked: asyncio.Future[None] | None = None  # resolved by the next tick

    # ----- the tick --------------------------------------------------------------------------------------------

    def _tick(self, info: TickInfo) -> None:
        self.machine.tick(info)
        self._state_at_tick = self.machine.state.state
        if self._ticked is not None:
            self._ticked.set_result(None)
            self._ticked = None
        # Handing the snapshot over happens after the tick, in its slack.
        asyncio.get_running_loop().call_soon(self._publish, info)

    def _moving(self) -> bool:
        machine = self.machine
        # Tensioned cables are watched at the full rate: the encoders move with the effector.
        return machine.state.state in MOTION or not machine.limiter.at_rest or machine.tensioned is not None

    def _publish(self, info: TickInfo) -> None:
        if info.index != self.machine.tick_index:
            # A catch-up tick ran before this tick's snapshot was taken: its state is gone, and sending the newer
            # state under both ticks would show that tick twice. The newer tick's own snapshot follows.
            self._dropped += 1
            return
        self._last_started_ns = info.started_ns
        now = time.monotonic()
        self._pace(now)
        links = [(slot.transport.state, slot.transport.reason) for slot in self.machine.slots]
        if now >= self._stats_due or links != self._links:  # a link that changes shows in the same snapshot
            self._links = links
            self._refresh_figures(now)
        else:
            self._loop_figures = {**self._loop_figures, **self.loop.counts()}
        samples = self._samples(now)
        if self.channel.backlog > MAX_BACKLOG_BYTES:
            self._dropped += 1
            return
        self.channel.send(("snap", self.snapshot(info, now, samples)))

    def _refresh_figures(self, now: float) -> None:
        self._stats_due = now + (RESTING_STATS_PERIOD_S if self.loop.idle else STATS_PERIOD_S)
        self._loop_figures = self.loop.stats().model_dump()
        self._transport_figures = [_transport_figures(slot) for slot in self.machine.slots]

    def _pace(self, now: float) -> None:
        """Idle rate once nothing has moved for a while; the full rate the moment anything moves."""
        if self._moving():
            self._still_since = None
            if self.loop.idle:
                self.loop.wake()
                self._stats_due = now  # the resting summary may be a second old: the moving figures start now
        elif self._still_since is None:
            self._still_since = now
        elif not self.loop.idle and now - self._still_since >= IDLE_AFTER_S:
            self.loop.rest(self._resting_hz())

    def _resting_hz(self) -> float:
        return max(self.settings.loop.idle_rate_hz, self._wanted_hz)

    def _samples(self, now: float) -> dict[str, dict[str, Any]]:
        if not self._topic_periods:
            return {}
        samplers = self.machine.planner.topics()
        samples: dict[str, dict[str, Any]] = {}
        for name, period in self._topic_periods.items():
            if now >= self._topic_due.get(name, 0.0) and name in samplers:
                self._topic_due[name] = now + period
                try:
                    samples[name] = samplers[name]()
                except Exception:
                    log.exception("sampling topic %s", name)
        return samples

    def _warm_topics(self) -> None:
        """Sample each planner topic once before the first deadline: a library's first use can take milliseconds
        (numpy's first linear solve, 12 ms with memory locked by the realtime option), which a subscriber's first
        sample would otherwise spend in the slack of an early tick."""
        for name, sample in self.machine.planner.topics().items():
            try:
                sample()
            except Exception:  # the sampler's own failure shows (logged) when a subscriber asks for it
                log.debug("warming topic %s", name, exc_info=True)

    def snapshot(self, info: TickInfo | None, now: float, samples: dict[str, dict[str, Any]]) -> Snapshot:
        """The machine now: after a tick (``info``), or as a command left it (figures refreshed too)."""
        if info is None:
            self._refresh_figures(now)
        machine = self.machine
        planner = machine.planner
        job = planner.job
        return Snapshot(
            tick=machine.tick_index, t=now, started_ns=info.started_ns if info else self._last_started_ns,
            state=machine.state.state, reason=machine.state.reason, idle=machine.idle,
            at_rest=machine.limiter.at_rest, position=machine.limiter.position.tolist(),
            velocity=machine.limiter.velocity.tolist(), feedback_position=nan_to_none(machine.feedback.position),
            feedback_velocity=nan_to_none(machine.feedback.velocity), job=self._job_view(),
            progress=planner.progress() if job is not None else (0.0, 0.0, 0.0),
            speed_factor=planner.speed_factor, planner=planner.snapshot(), loop=self._loop_figures,
            transports=self._transport_figures, rate_hz=machine.rate_hz, dropped=self._dropped, samples=samples,
            requested=None if machine.requested is None or info is None else machine.requested.tolist(),
            tension_n=None if machine.tensioned is None else machine.tensioned.tension_n)

    def _job_view(self) -> JobView | None:
        """The job as clients see it, made once per job."""
        planner = self.machine.planner
        job = planner.job
        if job is not self._job_of:
            self._job_of = job
            # The duration as planned from where the axes are (begin), which the preflight could not know.
            self._job = None if job is None else JobView(next(self._job_ids), job.name, getattr(job, "path", None),
                                                          planner.progress()[1], job.summary())
        return self._job

    # ----- commands --------------------------------------------------------------------------------------------

    async def serve(self) -> None:
        """Read commands until tetherd closes the channel or says close."""
        handlers = self._handlers()
        while True:
            try:
                message = await self.channel.receive()
            except ChannelClosed:
                log.warning("tetherd closed the channel: cutting the drives")
                self.machine.estop("tetherd went away")
                return
            request_id, name, args = message
            if name == "close":
                self.machine.release()  # a tetherd that stops leaves no cable pulling
                self.channel.send(("reply", request_id, True, None))
                return
            if self.loop.idle:
                self.loop.wake()  # a command may move something: the next tick is due now, at the full rate
            try:
                result = handlers[name](*args)
            except RpcError as exc:
                self._reply(request_id, False, (int(exc.code), exc.message, exc.data))
                continue
            except TensionRefused as exc:  # a move, or torque mode, refused: the message says why
                error = tension_refused(exc)
                self._reply(request_id, False, (int(error.code), error.message, error.data))
                continue
            except Exception as exc:  # a bug in a command must not take the core down: say it, keep ticking
                log.exception("core command %s failed", name)
                self._reply(request_id, False, (int(ErrorCode.INTERNAL_ERROR), f"internal error: {exc}", None))
                continue
            if asyncio.iscoroutine(result):
                task = asyncio.get_running_loop().create_task(self._finish(request_id, result))
                self._tasks.add(task)
                task.add_done_callback(self._tasks.discard)
            else:
                self._reply(request_id, True, result)

    def _reply(self, request_id: int, ok: bool, value: Any) -> None:
        """The machine as the command left it, then the reply: a client that asks for status next sees it."""
        self.channel.send(("state", self.snapshot(None, time.monotonic(), {})))
        self.channel.send(("reply", request_id, ok, value))

    async def _finish(self, request_id: int, pending: Awaitable[Any]) -> None:
        try:
            value = await pending
        except RpcError as exc:
            self._reply(request_id, False, (int(exc.code), exc.message, exc.data))
        except Exception as exc:
            log.exception("core command failed")
            self._reply(request_id, False, (int(ErrorCode.INTERNAL_ERROR), str(exc), None))
        else:
            self._reply(request_id, True, value)

    def _handlers(self) -> dict[str, Callable[..., Any]]:
        """Command name -> handler: a plain function replies at once, a coroutine when it is done."""
        return {
            "fire": self._fire, "estop": self._estop, "begin": self._begin,
            "speed": self._speed, "extrude": self._extrude, "restore": self._restore, "topics": self._topics,
            "clear": self._clear, "method": self._method, "apply": self._apply, "fault": self.machine_fault,
            "tension": self._tension, "release": self._release,
        }

    def _fire(self, event: Event) -> tuple[State, State]:
        try:
            previous, state = self.machine.fire(event)
        except IllegalTransition as exc:
            raise illegal(exc) from None
        except WireBudgetExceeded as exc:
            raise over_budget(exc, self.source) from None
        log.info("%s: %s -> %s", event.value, previous.value, state.value)
        return previous, state

    def _tension(self, cables: list[str], tension_n: float, max_speed_mm_s: float) -> list[str]:
        """Calibration: ``cables`` to torque mode at ``tension_n``; the transports that now pull."""
        self.machine.tension(cables, tension_n, max_speed_mm_s)
        assert self.machine.tensioned is not None
        return [slot.transport.name for slot in self.machine.tensioned.slots]

    def _release(self) -> bool:
        """Calibration: back to position control where the encoders are; False when nothing was tensioned."""
        return self.machine.release()

    def machine_fault(self, reason: str) -> State:
        self.machine.fault(reason)
        return self.machine.state.state

    def _estop(self, reason: str) -> tuple[State, State, float]:
        previous = self.machine.state.state
        state = self.machine.estop(reason)
        return previous, state, time.monotonic()  # the transports have their e-stop: the drives are cut

    def _begin(self, job: Job) -> JobView:
        machine = self.machine
        if not machine.state.can(Event.LOAD):
            raise illegal(IllegalTransition(machine.state.state, Event.LOAD))
        try:
            machine.check_wire_budget()
        except WireBudgetExceeded as exc:
            raise over_budget(exc, self.source) from None
        try:
            machine.begin(job)
        except JobError as exc:
            raise job_error(exc) from None
        view = self._job_view()  # the snapshot before the reply carries it too: not built twice
        assert view is not None
        return view

    def _speed(self, factor: float) -> float:
        return self._live_factor(self.machine.planner.set_speed, factor)

    def _extrude(self, factor: float) -> float:
        return self._live_factor(self.machine.planner.set_extrude, factor)

    @staticmethod
    def _live_factor(setter: Callable[[float], float], factor: float) -> float:
        try:
            return setter(factor)
        except JobError as exc:
            raise RpcError(ErrorCode.INVALID_PARAMS, str(exc), {"field": "value"}) from None

    def _restore(self, record: dict[str, Any]) -> tuple[State, State]:
        machine = self.machine
        job = machine.planner.job
        if job is None:
            raise RpcError(ErrorCode.NOT_FOUND, "no interrupted job is loaded")
        if machine.state.state is not State.READY:
            raise illegal(IllegalTransition(machine.state.state, Event.RESUME))
        machine.check_not_tensioned("resume")
        try:
            machine.planner.restore(job, machine.limiter.position, record)
        except JobError as exc:
            raise RpcError(ErrorCode.JOB_ERROR, str(exc)) from None
        except (KeyError, TypeError, ValueError, ArithmeticError) as exc:  # a record that does not fit the job
            raise RpcError(ErrorCode.JOB_ERROR, f"the journal record does not fit the job: {exc!r}") from None
        return self._fire(Event.RESUME)

    def _topics(self, periods: dict[str, float], wanted_hz: float) -> None:
        """Which planner topics to sample how often, and the fastest rate any subscriber wants."""
        self._wanted_hz = wanted_hz
        if self.loop.idle:
            self.loop.rest(self._resting_hz())
        self._topic_periods = dict(periods)
        self._topic_due = {name: due for name, due in self._topic_due.items() if name in periods}

    async def _clear(self) -> tuple[State, State]:
        try:
            self.machine.check_clear()  # before the transports come back: never re-arm drives while braking
        except IllegalTransition as exc:
            raise illegal(exc) from None
        except NotAtRest as exc:
            raise RpcError(ErrorCode.BUSY, str(exc)) from None
        try:
            await self.machine.recover_transports()
        except Exception as exc:
            raise RpcError(ErrorCode.FAULT, f"transports did not come back: {exc}") from None
        return self._fire(Event.CLEAR)

    async def _method(self, name: str, params: BaseModel) -> BaseModel:
        if self.machine.state.state is not self._state_at_tick:
            # A planner learns of a transition in its next step: a method sent right after `start` waits for it.
            if self._ticked is None:
                self._ticked = asyncio.get_running_loop().create_future()
            await asyncio.shield(self._ticked)
        method = self.machine.planner.methods().get(name)
        if method is None:
            raise RpcError(ErrorCode.METHOD_NOT_FOUND, f"the planner in force has no method {name!r}")
        try:
            return await method.handler(params)
        except JobError as exc:
            raise RpcError(ErrorCode.JOB_ERROR, str(exc), exc.data or None) from None

    async def _apply(self, new: Settings, source: str, rebuild: bool) -> None:
        """Make ``new`` the settings in force; tetherd has checked which changes need the machine idle."""
        if rebuild:
            if self.machine.tensioned is not None:
                raise RpcError(ErrorCode.BUSY, "the cables are tensioned for calibration: release them first")
            if not self.machine.idle:
                raise RpcError(ErrorCode.BUSY, f"the machine is {self.machine.state.state.value} with a job "
                               "loaded; stop the job first")
            await self._rebuild(new)
        if new.loop.rate_hz != self.settings.loop.rate_hz:
            self.loop.request_rate(new.loop.rate_hz)
            self.machine.rate_hz = new.loop.rate_hz
        self.loop.spin_us = spin_of(new)
        logging.getLogger("tether").setLevel(new.logging.level)
        self.settings, self.source = new, source
        if self.loop.idle:
            self.loop.rest(self._resting_hz())

    async def _rebuild(self, new: Settings) -> None:
        """Swap in a machine built from ``new``. If it cannot open, the old one stays."""
        try:
            replacement = Machine(new)
        except Exception as exc:
            raise RpcError(ErrorCode.INVALID_SETTINGS, f"new settings cannot build the machine: {exc}") from None
        old = self.machine
        await old.close()
        try:
            await replacement.open()
        except Exception as exc:
            await old.open()
            raise RpcError(ErrorCode.INVALID_SETTINGS, f"new settings cannot open their transports: {exc}") from None
        replacement.state = old.state
        self.machine = replacement

    # ----- lifecycle -------------------------------------------------------------------------------------------

    async def run(self) -> None:
        # Collect and freeze the heap of imports now: done by the loop's start, it would stall the first tick
        # for a large part of a second after the transports are armed (a relay's link watchdog would fire).
        gc.collect()
        gc.freeze()
        await self.machine.open(keep_going=True)  # a device that is not ready: up in fault, `clear` retries
        self._warm_topics()
        loop_task = asyncio.get_running_loop().create_task(self.loop.run(), name="motion-loop")
        serve_task = asyncio.get_running_loop().create_task(self.serve(), name="commands")
        self.channel.send(("ready", self.snapshot(None, time.monotonic(), {})))
        done, _ = await asyncio.wait([loop_task, serve_task], return_when=asyncio.FIRST_COMPLETED)
        if loop_task in done:
            self.machine.estop("the motion loop failed")
        self.loop.stop()
        serve_task.cancel()
        for task in (loop_task, serve_task, *self._tasks):
            task.cancel()
        await asyncio.gather(loop_task, serve_task, *self._tasks, return_exceptions=True)
        await self.machine.close()
        if loop_task in done:
            loop_task.result()  # re-raise the loop's failure, now that the drives are safe


def _transport_figures(slot: TransportSlot) -> dict[str, Any]:
    transport, budget = slot.transport, slot.budget
    return {"name": transport.name, "kind": transport.kind, "state": transport.state.value,
            "reason": transport.reason, "max_rate_hz": budget.max_rate_hz if budget else None,
            "wire_budget": budget.detail if budget else None}


# ----- the process -------------------------------------------------------------------------------------------


def make_realtime(priority: int) -> str:
    """SCHED_FIFO at ``priority`` and all memory locked; returns what was granted (the reasons if not)."""
    granted = []
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        granted.append(f"SCHED_FIFO {priority}")
    except (OSError, AttributeError) as exc:
        granted.append(f"no SCHED_FIFO ({exc})")
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.mlockall(1 | 2) == 0:  # MCL_CURRENT | MCL_FUTURE: no page fault ever stalls a tick
        granted.append("memory locked")
    else:
        granted.append(f"memory not locked ({os.strerror(ctypes.get_errno())})")
    return ", ".join(granted)


async def _main(sock: socket.socket, settings: Settings, source: str) -> None:
    channel = await Channel.over(sock)
    try:
        core = Core(channel, settings, source)
    except TransportError as exc:  # a wrong address or option: tetherd says which and exits, no traceback
        channel.send(("failed", str(exc)))
        await channel.drain()
        return
    await core.run()


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    sock = socket.socket(fileno=int(args[0]))
    become_child()  # it ends when tetherd says close, or goes away
    listener = setup_logging("INFO")
    try:
        # tetherd starts this process before it has read its settings: they come first, and choose the loop.
        _, settings, source, realtime_priority = receive_before_loop(sock)
        assert isinstance(settings, Settings)
        logging.getLogger("tether").setLevel(settings.logging.level)
        log.info("real-time core: %s", renice(settings.loop.core_nice))
        if realtime_priority:
            log.info("real-time core: %s", make_realtime(realtime_priority))
        if settings.loop.uvloop:
            import uvloop

            uvloop.run(_main(sock, settings, source))
        else:
            asyncio.run(_main(sock, settings, source))
    except ChannelClosed:
        log.info("tetherd went away before the core started")
        return 1
    except Exception:
        log.exception("the real-time core failed")
        return 1
    finally:
        listener.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
