"""The spider's Dynamixel chain backed by the MuJoCo model, simulated in the harness process (a thread of its own
for the protocol simulator, another for physics), and tetherd (a subprocess) driving it through the real
``servo_serial`` transport: the harness keeps the physics state it records, for the scenario metrics."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

from tests.e2e_util import Daemon, StartDaemon
from tests.hil.servo_rig import SimThread
from tests.servo_util import EXAMPLES
from tether.daemon.settings import parse_settings
from tether.daemon.sim.physics_setup import real_time_physics
from tether.daemon.sim.scenario_metrics import Recording
from tether.daemon.sim.servos import DynamixelSimulator, simulator_for
from tether.daemon.transports.base import bound_axes
from tether.daemon.transports.servo.options import ServoSerialOptions

SETTINGS = EXAMPLES / "spider-physics.toml"


class PhysicsRig:
    def __init__(self, folder: Path, torque_limit_N_m: float = 1.0) -> None:
        """The example's robot, its servos' stall torque ``torque_limit_N_m``."""
        self.text = SETTINGS.read_text(encoding="utf-8").replace(
            "torque_limit_N_m = 1.0 ", f"torque_limit_N_m = {torque_limit_N_m!r} ")
        machine = parse_settings(tomllib.loads(self.text), str(SETTINGS))
        axes = [b for _, b in bound_axes(machine.axes, "servos")]
        options = ServoSerialOptions.model_validate(machine.transports["servos"].options).root
        self.physics = real_time_physics(machine, "servos", axes, str(SETTINGS), record=True)
        self.thread = SimThread()
        sim = simulator_for(options, axes, str(folder / "dynamixel-tty"), physics=self.physics)
        assert isinstance(sim, DynamixelSimulator)
        self.sim = sim
        self.port = self.thread.run(sim.start()).root.port
        self.closed = False

    def start_daemon(self, tetherd: StartDaemon) -> Daemon:
        return tetherd(config_text=re.sub(r'(?m)^port = ".*"$', f'port = "{self.port}"', self.text), sim=False)

    def recording(self) -> Recording:
        """Stops the simulation and hands over what physics recorded."""
        self.close()
        return Recording.of(self.physics.frames)

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self.thread.run(self.sim.stop())
            self.thread.close()
