"""The physics backing of the servo simulators: the spider's MuJoCo model stepped in real time in a thread of its
own (so stepping never holds up an event loop, tetherd's included), and the servo model the protocol simulators
move (``ServoModel``) implemented by its joints, in the protocol's device units.

Real time: every ``PERIOD_S`` the thread steps physics up to the wall clock. When it cannot keep up (physics more
than ``MAX_LAG_S`` behind), it logs a warning, counts the time it gives up in ``dropped_s`` and carries on from
the present, so the robot slows down in physics time instead of the backlog growing.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from tether.daemon.transports.servo.mapping import ServoMap
from tether.planners.base import FloatArray

if TYPE_CHECKING:  # MuJoCo is an extra: the servo simulators without physics must not need it
    from tether.daemon.sim.spider_world import Frame, SpiderWorld

log = logging.getLogger(__name__)

#: How often the thread catches physics up with the wall clock (s).
PERIOD_S = 0.005
#: Physics this far behind the wall clock cannot keep up (s).
MAX_LAG_S = 0.1
#: Frames recorded per second of physics (the scenario metrics' samples).
RECORD_HZ = 100.0


class RealTimePhysics:
    def __init__(self, world: SpiderWorld, clock: Callable[[], float] = time.monotonic,
                 record: bool = False) -> None:
        self.world = world
        self.clock = clock
        self.record = record
        self.frames: list[Frame] = []  # recorded when ``record``; read them once the thread has stopped
        self.dropped_s = 0.0
        self._lock = threading.Lock()
        self._target = np.asarray(world.data.ctrl[world.spider.actuator], dtype=float).copy()
        self._joint_rad = world.joint_rad()
        self._joint_rad_s = world.joint_rad_s()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="physics", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None

    def command(self, angles_rad: FloatArray) -> None:
        """The servos' targets, one per model axis (rad)."""
        with self._lock:
            self._target = np.array(angles_rad, dtype=float)

    def state(self) -> tuple[FloatArray, FloatArray]:
        """Where the joints are (rad) and how fast they turn (rad/s), as of the last physics step."""
        with self._lock:
            return self._joint_rad.copy(), self._joint_rad_s.copy()

    def _run(self) -> None:
        world = self.world
        record_every = max(1, round(1.0 / (RECORD_HZ * world.model.opt.timestep)))
        start, physics_start = self.clock(), world.time_s
        steps = 0
        while not self._stop.wait(PERIOD_S):
            with self._lock:
                world.command(self._target)
            lag = (self.clock() - start) - (world.time_s - physics_start)
            if lag > MAX_LAG_S:
                log.warning("physics cannot keep up with the wall clock: %.3f s behind; dropping it", lag)
                self.dropped_s += lag
                start += lag
                lag = 0.0
            while lag > 0.0:
                world.step()
                steps += 1
                lag -= world.model.opt.timestep
                if self.record and steps % record_every == 0:
                    self.frames.append(world.frame())
            with self._lock:
                self._joint_rad, self._joint_rad_s = world.joint_rad(), world.joint_rad_s()


class PhysicsServos:
    """The model's joints as a protocol simulator's servo model: ``size`` channels in device units, of which the
    mapped ones are joints (``slots[k]`` is the channel of model axis k); the rest follow their setpoints."""

    def __init__(self, physics: RealTimePhysics, servo_map: ServoMap, slots: list[int], size: int) -> None:
        """``servo_map`` is in the simulator's axis order and ``slots`` are those axes' channels."""
        self.physics = physics
        order = model_order(physics.world.spider.axes, servo_map)
        self.slots = np.array(slots)[order]
        self.neutral = servo_map.neutral[order]
        self.gain = servo_map.gain[order]
        self.position = np.zeros(size)
        self.velocity = np.zeros(size)
        self._read()

    def _read(self) -> None:
        rad, rad_s = self.physics.state()
        self.position[self.slots] = self.neutral + self.gain * rad
        self.velocity[self.slots] = self.gain * rad_s

    def advance(self, setpoint: FloatArray, dt_s: float) -> None:
        others = np.ones(len(self.position), dtype=bool)
        others[self.slots] = False
        self.position[others] = setpoint[others]
        self.physics.command((setpoint[self.slots] - self.neutral) / self.gain)
        self._read()


def model_order(model_axes: tuple[str, ...], servo_map: ServoMap) -> list[int]:
    """For each of the model's axes, its index in the servo map."""
    names = [c.axis for c in servo_map.channels]
    return [names.index(a) for a in model_axes]
