"""The state machine: its table, its errors, and random event sequences driven through a real machine."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, invariant, precondition, rule

from tests.machine_util import Driver, sweep, two_axis_settings
from tether.daemon.machine import NotAtRest
from tether.daemon.state import (
    TRANSITIONS,
    Event,
    IllegalTransition,
    State,
    StateMachine,
    allowed_events,
    transition_table_markdown,
)

STATE_PAGE = Path(__file__).resolve().parent.parent / "docs" / "state-machine.md"


def test_every_state_can_estop_and_every_latched_state_only_leaves_by_clear() -> None:
    for state in State:
        assert TRANSITIONS[(state, Event.ESTOP)] is State.ESTOP
    for state in (State.FAULT, State.ESTOP):
        exits = {event for (source, event), target in TRANSITIONS.items()
                 if source is state and target not in (State.FAULT, State.ESTOP)}
        assert exits == {Event.CLEAR}


def test_illegal_event_names_state_and_allowed_events() -> None:
    machine = StateMachine()
    with pytest.raises(IllegalTransition) as caught:
        machine.fire(Event.START)
    assert caught.value.state is State.IDLE
    assert set(caught.value.allowed) == {Event.LOAD, Event.ESTOP, Event.FAULT}
    assert "cannot start while idle" in str(caught.value)
    assert machine.state is State.IDLE  # nothing changed


def test_clear_keeps_a_loaded_job_and_the_first_reason_wins() -> None:
    machine = StateMachine()
    machine.fire(Event.LOAD)
    machine.fire(Event.ESTOP, reason="button")
    machine.fire(Event.FAULT, reason="later fault")
    assert machine.reason == "button"
    assert machine.fire(Event.CLEAR, job_loaded=True) is State.READY
    assert machine.reason is None


def test_the_docs_print_the_table_from_code() -> None:
    text = STATE_PAGE.read_text(encoding="utf-8")
    assert transition_table_markdown() in text


def test_allowed_events_match_the_table() -> None:
    for state in State:
        for event in Event:
            assert (event in allowed_events(state)) == ((state, event) in TRANSITIONS)


PROGRAM = sweep({"x": 40.0, "a": 0.5}, {"x": -30.0, "a": -0.4}, {"x": 10.0}, repeat=2)
CLIENT_EVENTS = [Event.START, Event.PAUSE, Event.RESUME, Event.REVERSE, Event.STOP]


class MachineUnderEvents(RuleBasedStateMachine):
    """Random clients, random faults, random time: the machine never reaches an undefined state, and setpoints
    never change in e-stop; in fault they only brake (never speed up) and then hold."""

    def __init__(self) -> None:
        super().__init__()
        self.driver = Driver(two_axis_settings())
        self.previous = np.array(self.driver.written())
        self.previous_speed = np.zeros(2)
        self.rest_in_fault = False

    @rule(event=st.sampled_from(CLIENT_EVENTS))
    def client_event(self, event: Event) -> None:
        try:
            self.driver.machine.fire(event)
        except IllegalTransition as exc:
            assert exc.state is self.driver.machine.state.state

    @precondition(lambda self: self.driver.machine.state.can(Event.LOAD))
    @rule()
    def load(self) -> None:
        self.driver.load(PROGRAM)
        assert self.driver.machine.state.state is State.READY

    @rule()
    def estop(self) -> None:
        self.driver.machine.estop("test")

    @rule()
    def fault(self) -> None:
        self.driver.machine.fault("test fault")

    @rule()
    def clear(self) -> None:
        machine = self.driver.machine
        try:
            machine.fire(Event.CLEAR)
        except (IllegalTransition, NotAtRest):
            return
        assert machine.state.state in (State.IDLE, State.READY)

    @rule(ticks=st.integers(1, 60))
    def run(self, ticks: int) -> None:
        for _ in range(ticks):
            state = self.driver.machine.state.state
            self.driver.tick()
            now = np.array(self.driver.written())
            speed = np.abs(now - self.previous) / self.driver.period_s
            if state is State.ESTOP:
                assert np.array_equal(now, self.previous), "a setpoint changed in estop"
            if state is State.FAULT:
                assert np.all(speed <= self.previous_speed + 1e-9), "an axis sped up in fault"
            self.previous, self.previous_speed = now, speed

    @invariant()
    def state_is_defined(self) -> None:
        assert isinstance(self.driver.machine.state.state, State)
        assert any(source is self.driver.machine.state.state for source, _ in TRANSITIONS)


TestMachineUnderEvents = MachineUnderEvents.TestCase
TestMachineUnderEvents.settings = settings(max_examples=60, stateful_step_count=40, deadline=None,
                                           suppress_health_check=[HealthCheck.too_slow])


def test_table_markdown_has_a_row_per_state() -> None:
    rows = [line for line in transition_table_markdown().splitlines() if line.startswith("| **")]
    assert [re.findall(r"\*\*(\w+)\*\*", r)[0] for r in rows] == [s.value for s in State]
