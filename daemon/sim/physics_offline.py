"""Physics scenarios faster than real time: the gait planner stepped on a simulated clock at the loop rate, its
setpoints through the daemon's limits layer and the transport's servo map (rounded to whole device units, as the
wire carries them) straight into the MuJoCo model, one physics step after another. No daemon, no pty."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tether.daemon.machine import axis_spec
from tether.daemon.safety import Limiter
from tether.daemon.settings import Settings
from tether.daemon.sim.physics_options import PhysicsOptions
from tether.daemon.sim.physics_setup import PhysicsSetup, physics_setup
from tether.daemon.sim.scenario_metrics import Recording
from tether.daemon.sim.spider_model import build
from tether.daemon.sim.spider_world import Frame, SpiderWorld
from tether.planners.base import Feedback, JobSource, Motion
from tether.planners.gait.planner import GaitPlanner

#: Samples recorded per second of physics.
RECORD_HZ = 100.0
#: Tracking tolerance of the limits layer (rad), as in the daemon's default.
TRACKING_RAD = 0.05


@dataclass(frozen=True)
class OfflineRun:
    recording: Recording
    finished: bool  # the script ran to its end and the robot settled
    physics: PhysicsOptions


def run_script(settings: Settings, script: str, *, physics: PhysicsOptions | None = None,
               extra_s: float = 2.0) -> OfflineRun:
    """Run a gait script on the physics model of ``settings`` (its servo transport's ``physics`` table, or
    ``physics`` in its place) until it finishes, plus ``extra_s`` of the robot holding its last setpoints."""
    setup = physics_setup(settings)
    if physics is not None:
        setup = PhysicsSetup(setup.gait, physics, setup.transport, setup.servo_map, build(setup.gait, physics))
    axes = axis_spec(settings)
    dt_s = 1.0 / settings.loop.rate_hz
    planner = GaitPlanner(setup.gait, axes)
    limiter = Limiter(axes, np.full(len(axes.names), TRACKING_RAD))
    # Settings order -> the transport's channels -> the model's joints.
    channel_of = [list(axes.names).index(c.axis) for c in setup.servo_map.channels]
    model_of = setup.model_order()
    world = SpiderWorld(setup.spider)
    home = axes.home.copy()
    world.place(home[channel_of][model_of])
    limiter.reset(home)
    planner.begin(planner.prepare(JobSource(name="scenario", text=script)), home.copy())
    frames: list[Frame] = []
    every = max(1, round(1.0 / (RECORD_HZ * dt_s)))
    feedback = Feedback(home.copy(), np.zeros_like(home))
    tick, finished, hold_ticks = 0, False, round(extra_s / dt_s)
    while hold_ticks > 0:
        if not finished:
            result = planner.step(dt_s, Motion.FORWARD, feedback)
            output = limiter.apply(result.position, dt_s, result.velocity)
            finished = result.finished
            wire = np.rint(setup.servo_map.to_device(output[channel_of]))
            world.command(setup.servo_map.from_device(wire)[model_of])
        else:
            hold_ticks -= 1
        world.advance(dt_s)
        position = feedback.position.copy()
        position[np.array(channel_of)[model_of]] = world.joint_rad()
        feedback = Feedback(position, feedback.velocity)
        if tick % every == 0:
            frames.append(world.frame())
        tick += 1
    return OfflineRun(Recording.of(frames), finished, setup.physics)
