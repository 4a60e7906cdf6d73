"""The gait planner's odometry (the ground frame's place in the world, in the `feet` topic): a foot on the ground
stays where it is in the world while the robot walks and turns over it."""

from __future__ import annotations

import math

import numpy as np

from tests.test_gait import DT, Robot
from tether.planners.base import Motion
from tether.planners.gait import commands as c


def world_feet(robot: Robot) -> np.ndarray:
    """The feet (L, 2) in the world, from the `feet` sample's odometry and ground-frame feet."""
    sample = robot.planner._feet_sample()
    odometry = sample["odometry"]
    yaw = odometry["yaw_rad"]
    rotation = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
    ground = np.array(sample["ground_mm"])[:, :2]
    return np.asarray(ground @ rotation.T + np.array([odometry["x_mm"], odometry["y_mm"]]))


def walk(robot: Robot, seconds: float) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """World feet and which feet swing, tick by tick."""
    feet, swinging = [], []
    for _ in range(round(seconds / DT)):
        robot.planner.step(DT, Motion.FORWARD, robot.feedback)
        feet.append(world_feet(robot))
        swinging.append(robot.planner.swinging.copy())
    return feet, swinging


def stance_drift_mm(feet: list[np.ndarray], swinging: list[np.ndarray]) -> float:
    """The most any foot moved in the world over one stretch on the ground."""
    worst = 0.0
    for leg in range(feet[0].shape[0]):
        start = None
        for tick, (points, swing) in enumerate(zip(feet, swinging, strict=True)):
            if swing[leg]:
                start = None
            elif start is None:
                start = tick
            else:
                worst = max(worst, float(np.linalg.norm(points[leg] - feet[start][leg])))
    return worst


def test_feet_on_the_ground_stay_put_in_the_world_while_the_body_walks_and_turns_over_them() -> None:
    robot = Robot()
    robot.stand()
    before = robot.planner._feet_sample()["odometry"]
    robot.call(robot.planner._walk, c.WalkParams(direction="forward", speed_mm_s=20.0))
    forward = walk(robot, 12.0)
    robot.call(robot.planner._move, c.MoveParams(vx_mm_s=5.0, yaw_rad_s=0.05))
    turning = walk(robot, 25.0)
    after = robot.planner._feet_sample()["odometry"]

    assert stance_drift_mm(*forward) < 0.1
    assert stance_drift_mm(*turning) < 0.1
    # The feet did step (each swing moves a foot in the world), and the robot went forward and turned left.
    assert max(float(np.linalg.norm(a - b)) for a, b in zip(forward[0][-1], forward[0][0], strict=True)) > 50.0
    assert after["x_mm"] - before["x_mm"] > 150.0
    assert after["yaw_rad"] - before["yaw_rad"] > 0.4
