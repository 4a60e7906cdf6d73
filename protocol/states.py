"""The machine's states and events: the vocabulary that clients and the daemon share. The transition table
itself lives with the daemon (tether.daemon.state)."""

from __future__ import annotations

from enum import StrEnum


class State(StrEnum):
    IDLE = "idle"
    READY = "ready"
    RUNNING = "running"
    PAUSED = "paused"
    REVERSING = "reversing"
    STOPPING = "stopping"
    FAULT = "fault"
    ESTOP = "estop"


class Event(StrEnum):
    LOAD = "load"
    START = "start"
    PAUSE = "pause"
    RESUME = "resume"
    REVERSE = "reverse"
    STOP = "stop"
    ESTOP = "estop"
    FAULT = "fault"
    CLEAR = "clear"
    FINISHED = "finished"


#: States in which the planner is stepped and setpoints may change.
MOVING: frozenset[State] = frozenset({State.RUNNING, State.PAUSED, State.REVERSING, State.STOPPING})
#: States that only ``clear`` leaves.
LATCHED: frozenset[State] = frozenset({State.FAULT, State.ESTOP})
