"""The machine: state machine, planner, limits and transports, and the tick that joins them.

One tick, in order: read feedback, update the planner, limit, write, publish (a sequence number that the
subscribers' own tasks read outside the tick). Commands from clients run on the same event loop between ticks, so
every change they make lands at a tick boundary.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from dataclasses import dataclass

import numpy as np

from tether.daemon.loop import TickInfo
from tether.daemon.plugins import planner_class, transport_class
from tether.daemon.safety import Limiter, LimitFault
from tether.daemon.settings import Settings
from tether.daemon.state import LATCHED, MOVING, Event, IllegalTransition, State, StateMachine
from tether.daemon.tension import Tensioned, TensionRefused
from tether.daemon.transports.base import LinkState, Transport, TransportError, WireBudget, bound_axes
from tether.planners.base import AxisSpec, Feedback, FloatArray, Job, Motion, Planner

log = logging.getLogger(__name__)

#: Where the cables may be put in torque mode: no job running.
AT_REST_STATES = (State.IDLE, State.READY)
#: Events that would move the axes, or plan from where they are: refused while the cables are tensioned.
MOVES = (Event.LOAD, Event.START, Event.RESUME, Event.REVERSE)

MOTION = {State.RUNNING: Motion.FORWARD, State.PAUSED: Motion.HOLD, State.STOPPING: Motion.HOLD,
          State.REVERSING: Motion.REVERSE}


def axis_spec(settings: Settings) -> AxisSpec:
    rows = [axis.limits() for axis in settings.axes.values()]
    cols = np.array(rows, dtype=float).T
    return AxisSpec(
        names=tuple(settings.axes),
        units=tuple(axis.UNIT.replace("_", "/") for axis in settings.axes.values()),  # mm, rad, rad/s
        min_pos=cols[0], max_pos=cols[1], home=cols[2], max_speed=cols[3], max_accel=cols[4],
        kinds=tuple(axis.kind for axis in settings.axes.values()))


#: Share of a tick period (at the loop's full rate) the planner may spend reading ahead after each tick.
PUMP_SHARE = 0.25


class NotAtRest(Exception):
    pass


class WireBudgetExceeded(Exception):
    """The loop rate is more than a transport's link can carry (the message has the numbers)."""


@dataclass(frozen=True)
class TransportSlot:
    transport: Transport
    indices: np.ndarray  # which machine axes it drives, in binding order
    # What its link carries: fixed by its options and axes, worked out once (about a millisecond for the relay,
    # which would otherwise be spent in every status refresh and at every start, between two ticks).
    budget: WireBudget | None


class Machine:
    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.axes = axis_spec(settings)
        tolerance = np.array([axis.limits().tracking_tolerance for axis in settings.axes.values()], dtype=float)
        self.limiter = Limiter(self.axes, tolerance)
        planner_cls = planner_class(settings.planner.kind)
        self.planner: Planner = planner_cls(planner_cls.Options.model_validate(settings.planner.options), self.axes)
        self.state = StateMachine()
        self.slots = self._build_transports(settings)
        self.feedback = Feedback(np.full(len(self.axes.names), np.nan), np.full(len(self.axes.names), np.nan))
        self.tick_index = 0
        self.requested: FloatArray | None = None  # what the planner asked for and the limits took (None: held, braked)
        self.rate_hz = settings.loop.rate_hz  # the loop rate in force (the service updates it)
        self.unopened: set[str] = set()  # transports that failed to open at start (open(keep_going=True))
        self.job_ran = False  # the current job has run since it was made current (start then means restart)
        self.tensioned: Tensioned | None = None  # calibration: cables held at a tension (torque mode)
        self.unheld: set[int] = set()  # axes cut while tensioned: where they are is known again after clear

    def _build_transports(self, settings: Settings) -> list[TransportSlot]:
        slots = []
        for name, section in settings.transports.items():
            bound = bound_axes(settings.axes, name)
            if not bound:
                continue
            cls = transport_class(section.kind)
            transport = cls(name, cls.Options.model_validate(section.options), [b for _, b in bound])
            slots.append(TransportSlot(transport, np.array([i for i, _ in bound], dtype=int), transport.wire_budget()))
        return slots

    # ----- lifecycle -------------------------------------------------------------------------------------------

    async def open(self, *, keep_going: bool = False) -> None:
        """Open every transport. With ``keep_going`` (the daemon starting), one that cannot open leaves the machine
        in fault with its reason, and ``clear`` tries again; otherwise it raises."""
        for slot in self.slots:
            try:
                await slot.transport.open()
            except TransportError as exc:
                if not keep_going:
                    raise
                self.fault(str(exc))  # the transport stays closed: clear's recovery opens it
                self.unopened.add(slot.transport.name)
        self._read_feedback()
        known = np.isfinite(self.feedback.position)
        # Start from where the axes really are; an axis with no feedback yet starts from its home position.
        self.limiter.reset(np.where(known, self.feedback.position, self.axes.home))

    async def close(self) -> None:
        self.release()  # back to position control first: closing idles the drives, nothing is left pulling
        for slot in self.slots:
            try:
                await slot.transport.close()
            except Exception:
                log.exception("closing transport %s", slot.transport.name)

    # ----- the tick --------------------------------------------------------------------------------------------

    def _read_feedback(self) -> None:
        position = np.full(len(self.axes.names), np.nan)
        velocity = np.full(len(self.axes.names), np.nan)
        for slot in self.slots:
            p, v = slot.transport.feedback()
            position[slot.indices], velocity[slot.indices] = p, v
        self.feedback = Feedback(position, velocity)

    def tick(self, info: TickInfo) -> None:
        try:
            self._tick(info)
        except Exception as exc:  # the last line: a bug in the tick cuts the drives; the loop and daemon go on
            log.exception("tick %d failed", info.index)
            self.estop(f"internal error in the tick: {exc}")

    def _tick(self, info: TickInfo) -> None:
        self.tick_index = info.index
        dt = info.dt_s
        self._read_feedback()
        for slot in self.slots:
            if slot.transport.state is LinkState.FAULTED and self.state.state not in LATCHED:
                self.fault(slot.transport.reason or f"transport {slot.transport.name} faulted")
        if self.tensioned is not None:
            self._watch_tension(dt)
        state = self.state.state
        self.requested = None
        if state in MOVING:
            try:
                result = self.planner.step(dt, MOTION[state], self.feedback)
                if result.estop is not None:
                    self.estop(result.estop)
                    return
                out = self.limiter.apply(result.position, dt, result.velocity)
                self.requested = result.position  # the limits layer took it (clamped perhaps): the tick follows it
                if result.finished and self.state.can(Event.FINISHED):
                    self._finished(state)
            except LimitFault as exc:
                self.fault(f"limit: {exc}")
                out = self.limiter.brake(dt)
            except Exception as exc:  # a planner bug must stop the machine, not the loop
                log.exception("planner failed")
                self.fault(f"planner error: {exc}")
                out = self.limiter.brake(dt)
        elif state is State.FAULT:
            out = self.limiter.brake(dt)
        else:  # idle, ready, estop: hold still
            out = self.limiter.freeze()
        if state is not State.ESTOP:
            for slot in self.slots:
                slot.transport.write(out[slot.indices], self.limiter.velocity[slot.indices], dt)
        if self.planner.job is not None:
            # A share of the full rate's period, not of this tick's: a loop resting at 10 Hz with a job ready
            # read ahead for 25 ms after each tick, and a start that woke it waited out the last of those reads
            # (2-4 skipped ticks at every job's start).
            self._pump(PUMP_SHARE / self.rate_hz)

    def _watch_tension(self, dt_s: float) -> None:
        """While the cables pull: the setpoints follow the encoders; feedback past a limit, or too fast, or any
        fault or stop that came from elsewhere, ends torque mode (position held where the encoders are)."""
        tensioned = self.tensioned
        assert tensioned is not None
        if self.state.state not in AT_REST_STATES:
            self.release()
            return
        problem = tensioned.problem(self.feedback, dt_s)
        if problem is not None:
            self.fault(f"calibration: {problem}")
            self.release()
            return
        self.limiter.follow(tensioned.indices, self.feedback.position[tensioned.indices])

    def _pump(self, budget_s: float) -> None:
        """Reading ahead happens after the tick, in its slack, never inside it."""
        try:
            loop = asyncio.get_running_loop()
        except RuntimeError:  # driven without an event loop (tests that tick by hand): read ahead right away
            self.planner.pump(budget_s)
        else:
            loop.call_soon(self.planner.pump, budget_s)

    def _finished(self, state: State) -> None:
        self.state.fire(Event.FINISHED)
        if state is not State.REVERSING:  # reverse reaching the start only pauses; a stop or the end ends the job
            log.info("job %s ended", self.planner.job.name if self.planner.job else "?")
            self.planner.unload()

    # ----- commands (called between ticks) ---------------------------------------------------------------------

    def fire(self, event: Event) -> tuple[State, State]:
        """A client's event; returns (previous, new) or raises IllegalTransition."""
        previous = self.state.state
        if event is Event.ESTOP:
            return previous, self.estop("estop requested")
        if event is Event.CLEAR:
            return previous, self._clear()
        if event in MOVES:
            self.check_not_tensioned(event.value)
        if event is Event.START and self.planner.job is None:
            raise IllegalTransition(previous, event)
        if event is Event.START:
            self.check_wire_budget()
            if previous is State.READY and self.job_ran and self.planner.job is not None:
                # Part of the job was done before a fault: start means from the start (resume continues).
                self.planner.begin(self.planner.job, self.limiter.position)
        if event is Event.RESUME and previous is State.READY:
            if self.planner.job is None:
                raise IllegalTransition(previous, event)
            self.check_wire_budget()
        if event is Event.STOP and previous is State.READY:
            self.planner.unload()
        self.state.fire(event)
        if self.state.state is State.RUNNING:
            self.job_ran = True
        return previous, self.state.state

    def estop(self, reason: str) -> State:
        """Immediate: the drives are cut before this returns, and the state latches until clear."""
        for slot in self.slots:
            try:
                slot.transport.estop()
            except Exception:
                log.exception("estop on transport %s", slot.transport.name)
        if self.tensioned is not None:  # the drives are cut: nothing pulls; where the axes end up is read at clear
            self.unheld.update(int(i) for i in self.tensioned.indices)
            self.tensioned = None
        self.limiter.freeze()
        self.state.fire(Event.ESTOP, reason=reason)
        log.warning("e-stop: %s", reason)
        return self.state.state

    def fault(self, reason: str) -> None:
        if self.state.state not in LATCHED:
            log.error("fault: %s", reason)
        self.state.fire(Event.FAULT, reason=reason)

    def check_clear(self) -> None:
        """Raises IllegalTransition or NotAtRest when ``clear`` cannot be accepted now."""
        if not self.state.can(Event.CLEAR):
            raise IllegalTransition(self.state.state, Event.CLEAR)
        if not self.limiter.at_rest:
            raise NotAtRest("the axes are still braking; clear once they are at rest")

    def _clear(self) -> State:
        self.check_clear()
        if self.planner.job is not None:
            # The job stays loaded with its progress (no job state is lost): the planner rejoins it from where
            # the axes stopped.
            self.planner.rejoin(self.limiter.position)
        self.state.fire(Event.CLEAR, job_loaded=self.planner.job is not None)
        return self.state.state

    async def recover_transports(self) -> None:
        for slot in self.slots:
            if slot.transport.state is not LinkState.ACTIVE or self.state.state is State.ESTOP:
                await slot.transport.recover()
                unheld = [int(i) for i in slot.indices if int(i) in self.unheld]
                if slot.transport.name in self.unopened or unheld:
                    # First time up, or cut while it pulled: its axes start from where they are.
                    self.unopened.discard(slot.transport.name)
                    self.unheld.difference_update(unheld)
                    self._read_feedback()
                    position = self.limiter.position.copy()
                    measured = self.feedback.position[slot.indices]
                    position[slot.indices] = np.where(np.isfinite(measured), measured, position[slot.indices])
                    self.limiter.reset(position)

    def begin(self, job: Job) -> None:
        """Make a job prepared off the core current (between ticks); the state must allow ``load``."""
        if not self.state.can(Event.LOAD):
            raise IllegalTransition(self.state.state, Event.LOAD)
        self.check_not_tensioned("load")
        self.check_wire_budget()
        self.planner.begin(job, self.limiter.position)
        self.job_ran = False
        self.state.fire(Event.LOAD)

    # ----- calibration's torque mode ------------------------------------------------------------------------

    def tension(self, cables: list[str], tension_n: float, max_speed_mm_s: float) -> None:
        """Hold ``cables`` at ``tension_n`` in torque mode (between ticks), from idle or ready with the axes at
        rest; TensionRefused says why not. The limits layer then watches them (``Tensioned``)."""
        state = self.state.state
        if self.tensioned is not None:
            raise TensionRefused("the cables are already tensioned")
        if state not in AT_REST_STATES:
            raise TensionRefused(f"cannot tension the cables while {state.value}: only from idle or ready, with no "
                                 "job running")
        if not self.limiter.at_rest:
            raise TensionRefused("the axes are still moving: tension them once they are at rest")
        unknown = [c for c in cables if c not in self.axes.names]
        if unknown:
            raise TensionRefused(f"no axis {', '.join(unknown)}")
        indices = [self.axes.names.index(c) for c in cables]
        slots = Tensioned.slots_for(indices, self.axes, [(s.transport, s.indices) for s in self.slots])
        self._read_feedback()
        unknown_at = [c for c, i in zip(cables, indices, strict=True) if not np.isfinite(self.feedback.position[i])]
        if unknown_at:
            raise TensionRefused(f"no feedback from {', '.join(unknown_at)}: where the cables are is not known")
        for slot in slots:
            slot.transport.hold_tension(np.full(len(slot.indices), tension_n))
        self.tensioned = Tensioned(slots, self.axes, tension_n, max_speed_mm_s, self.feedback.position)
        log.info("calibration: %s held at %g N (torque mode)", ", ".join(cables), tension_n)

    def release(self) -> bool:
        """Leave torque mode: position control, holding where the encoders are (nothing moves). False when the
        cables were not tensioned."""
        tensioned, self.tensioned = self.tensioned, None
        if tensioned is None:
            return False
        self._read_feedback()
        for slot in tensioned.slots:
            measured = self.feedback.position[slot.indices]
            at = np.where(np.isfinite(measured), measured, self.limiter.position[slot.indices])
            try:
                slot.transport.hold_position(at)
            except Exception:  # a link that is gone: its devices' own watchdogs idle them
                log.exception("calibration: holding position on transport %s", slot.transport.name)
            self.limiter.follow(slot.indices, at)
        log.info("calibration: torque mode ended, position held where the encoders are")
        return True

    def check_not_tensioned(self, what: str) -> None:
        if self.tensioned is not None:
            raise TensionRefused(f"cannot {what} while the cables are tensioned for calibration: release them first "
                                 "(tetherctl calibrate collect does, or the calibrate.release method)")

    def check_wire_budget(self) -> None:
        """Raises WireBudgetExceeded when a transport cannot carry a setpoint every tick at the loop rate."""
        over = [(slot.transport.name, slot.budget) for slot in self.slots
                if slot.budget is not None and self.rate_hz > slot.budget.max_rate_hz]
        if over:
            raise WireBudgetExceeded(
                f"loop.rate_hz {self.rate_hz:g} Hz is more than the wire carries: " + "; ".join(
                    f"transport {name} carries at most {math.floor(budget.max_rate_hz)} Hz ({budget.detail})"
                    for name, budget in over))

    @property
    def idle(self) -> bool:
        """No job and nothing moving: the condition for changes that rebuild the machine."""
        return self.planner.job is None and self.state.state not in MOVING

    def setpoint_sample(self) -> dict[str, object]:
        return {"t": time.monotonic(), "tick": self.tick_index, "axes": list(self.axes.names),
                "position": self.limiter.position.tolist(), "velocity": self.limiter.velocity.tolist()}

    def feedback_sample(self) -> dict[str, object]:
        fb = self.feedback
        return {"t": time.monotonic(), "tick": self.tick_index, "axes": list(self.axes.names),
                "position": nan_to_none(fb.position), "velocity": nan_to_none(fb.velocity)}


def nan_to_none(values: FloatArray) -> list[float | None]:
    """JSON has no NaN: an axis with no feedback yet reads as null."""
    return [float(v) if np.isfinite(v) else None for v in values]
