"""Klipper's API server protocol, the printer side: what Moonraker (and every client behind it) talks to.

JSON requests ending in byte 0x03 on a second Unix socket (settings ``[klippy]``), answered from tether's own
machine: the endpoints map onto the service's methods (load, start, pause, resume, stop, estop, speed factor,
trims) and the printer objects are built from the core's snapshots, never from inside a tick.
"""
