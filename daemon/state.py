"""The machine's state machine: one transition table, one place.

A state says what the motion loop may do; an event is what somebody (a client, the planner, a fault) asks for.
``finished`` is internal: the planner raises it when a job ends, a stop has come to rest, or reverse has
reached the job's start.
"""

from __future__ import annotations

from tether.protocol.states import LATCHED, MOVING, Event, State

__all__ = ["LATCHED", "MOVING", "TRANSITIONS", "Event", "IllegalTransition", "State", "StateMachine",
           "allowed_events", "transition_table_markdown"]


S, E = State, Event

#: (state, event) -> next state. Anything missing is illegal. ``clear`` lands in ``ready`` instead of ``idle``
#: when a job is still loaded (see StateMachine.fire): a fault must not lose the job.
TRANSITIONS: dict[tuple[State, Event], State] = {
    (S.IDLE, E.LOAD): S.READY,
    (S.IDLE, E.ESTOP): S.ESTOP,
    (S.IDLE, E.FAULT): S.FAULT,
    (S.READY, E.LOAD): S.READY,
    (S.READY, E.START): S.RUNNING,  # from the job's start, whatever was done before a fault
    (S.READY, E.RESUME): S.RUNNING,  # from where the job stopped (or from its journal)
    (S.READY, E.STOP): S.IDLE,
    (S.READY, E.ESTOP): S.ESTOP,
    (S.READY, E.FAULT): S.FAULT,
    (S.RUNNING, E.PAUSE): S.PAUSED,
    (S.RUNNING, E.REVERSE): S.REVERSING,
    (S.RUNNING, E.STOP): S.STOPPING,
    (S.RUNNING, E.FINISHED): S.IDLE,
    (S.RUNNING, E.ESTOP): S.ESTOP,
    (S.RUNNING, E.FAULT): S.FAULT,
    (S.PAUSED, E.RESUME): S.RUNNING,
    (S.PAUSED, E.REVERSE): S.REVERSING,
    (S.PAUSED, E.STOP): S.STOPPING,
    (S.PAUSED, E.ESTOP): S.ESTOP,
    (S.PAUSED, E.FAULT): S.FAULT,
    (S.REVERSING, E.RESUME): S.RUNNING,
    (S.REVERSING, E.REVERSE): S.RUNNING,
    (S.REVERSING, E.PAUSE): S.PAUSED,
    (S.REVERSING, E.STOP): S.STOPPING,
    (S.REVERSING, E.FINISHED): S.PAUSED,
    (S.REVERSING, E.ESTOP): S.ESTOP,
    (S.REVERSING, E.FAULT): S.FAULT,
    (S.STOPPING, E.FINISHED): S.IDLE,
    (S.STOPPING, E.ESTOP): S.ESTOP,
    (S.STOPPING, E.FAULT): S.FAULT,
    (S.FAULT, E.CLEAR): S.IDLE,
    (S.FAULT, E.ESTOP): S.ESTOP,
    (S.FAULT, E.FAULT): S.FAULT,
    (S.ESTOP, E.ESTOP): S.ESTOP,
    (S.ESTOP, E.FAULT): S.ESTOP,
    (S.ESTOP, E.CLEAR): S.IDLE,
}

def allowed_events(state: State) -> list[Event]:
    return [event for (source, event) in TRANSITIONS if source is state]


class IllegalTransition(Exception):
    """An event the current state does not accept."""

    def __init__(self, state: State, event: Event) -> None:
        self.state = state
        self.event = event
        self.allowed = allowed_events(state)
        names = ", ".join(e.value for e in self.allowed)
        super().__init__(f"cannot {event.value} while {state.value}; allowed here: {names}")


class StateMachine:
    """Holds the current state and the reason for the last fault or e-stop."""

    def __init__(self) -> None:
        self.state = State.IDLE
        self.reason: str | None = None

    def can(self, event: Event) -> bool:
        return (self.state, event) in TRANSITIONS

    def fire(self, event: Event, *, job_loaded: bool = False, reason: str | None = None) -> State:
        """Apply ``event``; raises IllegalTransition without changing anything when it is not allowed."""
        target = TRANSITIONS.get((self.state, event))
        if target is None:
            raise IllegalTransition(self.state, event)
        if event is Event.CLEAR and job_loaded:
            target = State.READY
        if event in (Event.FAULT, Event.ESTOP):
            reason = reason or event.value
            if self.state not in LATCHED or self.reason is None:
                self.reason = reason
            elif target is not self.state:  # a fault escalated to an e-stop: keep both, first cause first
                self.reason = f"{self.reason}; then e-stop: {reason}"
        elif event is Event.CLEAR:
            self.reason = None
        self.state = target
        return target


def transition_table_markdown() -> str:
    """The table as printed in the README (kept in sync by a test)."""
    events = list(Event)
    lines = ["| state | " + " | ".join(e.value for e in events) + " |", "|---" * (len(events) + 1) + "|"]
    for state in State:
        cells = []
        for event in events:
            target = TRANSITIONS.get((state, event))
            cells.append(target.value if target else "·")
        lines.append(f"| **{state.value}** | " + " | ".join(cells) + " |")
    return "\n".join(lines)
