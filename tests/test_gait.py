"""The gait planner on the thesis's spider (examples/spider.toml): every tick goes through the real limits layer."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
from collections.abc import Awaitable, Callable
from pathlib import Path

import numpy as np
import pytest
from pydantic import BaseModel

from tests.e2e_util import Daemon, StartDaemon, allowing_programs, rpc_sync
from tests.ik_oracle import SPIDER, closed_form, foot_of
from tether.daemon.machine import axis_spec
from tether.daemon.safety import Limiter
from tether.daemon.settings import SettingsError, load_settings, parse_settings
from tether.planners.base import Feedback, JobError, JobSource, Motion
from tether.planners.gait import commands as c
from tether.planners.gait.fabrik import forward_kinematics
from tether.planners.gait.gait import schedule
from tether.planners.gait.planner import GaitPlanner

DT = 0.004
SETTINGS = load_settings(SPIDER)
AXES = axis_spec(SETTINGS)
DIAGONALS = ({"leg1", "leg3"}, {"leg2", "leg4"})


class Robot:
    """The planner driven tick by tick, its output through the limits layer as the machine does."""

    def __init__(self, script: str = "live = true") -> None:
        self.planner = GaitPlanner(GaitPlanner.Options.model_validate(SETTINGS.planner.options), AXES)
        self.limiter = Limiter(AXES, np.full(len(AXES.names), 0.05))
        self.limiter.reset(AXES.home)
        self.planner.begin(self.planner.prepare(JobSource(name="t", text=script)), AXES.home.copy())
        self.feedback = Feedback(np.zeros(len(AXES.names)), np.zeros(len(AXES.names)))
        self.ticks: list[dict[str, object]] = []
        self.run(0.02)

    def run(self, seconds: float, motion: Motion = Motion.FORWARD) -> bool:
        """Ticks for ``seconds``; True when the planner says the motion finished. The limits layer raises on a
        setpoint out of range or one the servos cannot follow."""
        for _ in range(round(seconds / DT)):
            result = self.planner.step(DT, motion, self.feedback)
            self.limiter.apply(result.position, DT)
            snap = self.planner.snapshot()
            self.ticks.append({"swinging": set(snap["swinging"]), "margin": snap["stability_margin_mm"],
                               "velocity": self.planner.velocity.value.copy(),
                               "feet": self.planner.feet.copy(), "angles": self.planner.angles.copy()})
            if result.finished:
                return True
        return False

    def call(self, handler: Callable[[BaseModel], Awaitable[BaseModel]], params: BaseModel) -> BaseModel:
        return asyncio.run(handler(params))

    def stand(self) -> None:
        self.call(self.planner._pose, c.PoseParams(name="stand"))
        for _ in range(60):
            self.run(0.25)
            if self.planner._standing():
                return
        raise AssertionError("the robot did not stand up within 15 s")


def feet_at_stand(robot: Robot) -> float:
    return float(np.max(np.linalg.norm(robot.planner.feet - robot.planner._neutral("stand"), axis=1)))


def test_stand_walk_turn_stop_within_every_servo_limit() -> None:
    robot = Robot()
    robot.stand()
    assert feet_at_stand(robot) < 1.0
    assert robot.planner.body.value[0] == pytest.approx(90.0)
    robot.call(robot.planner._walk, c.WalkParams(direction="forward", speed_mm_s=20.0))
    robot.run(15.0)
    assert robot.planner.velocity.value[0] == pytest.approx(20.0)
    robot.call(robot.planner._walk, c.WalkParams(direction="turn-left", yaw_rate_rad_s=0.1))
    robot.run(15.0)
    assert robot.planner.velocity.value[2] == pytest.approx(0.1)
    assert robot.run(15.0, Motion.HOLD)  # stop: the body comes to rest and the feet settle to stand
    assert feet_at_stand(robot) < 1.0
    assert robot.planner.velocity.at_rest
    creep = [t for t in robot.ticks if t["margin"] is not None]
    assert min(float(t["margin"]) for t in creep) >= 15.0  # type: ignore[arg-type]


def test_creep_lifts_one_leg_at_a_time_after_shifting_the_body() -> None:
    robot = Robot()
    robot.stand()
    start = len(robot.ticks)
    robot.call(robot.planner._walk, c.WalkParams(direction="forward", speed_mm_s=20.0))
    robot.run(12.0)
    ticks = robot.ticks[start:]
    assert max(len(t["swinging"]) for t in ticks) == 1  # type: ignore[arg-type]
    lifts = [i for i in range(1, len(ticks)) if ticks[i]["swinging"] - ticks[i - 1]["swinging"]]  # type: ignore
    assert len(lifts) >= 6
    for i in lifts:  # at every lift the centre of mass is already over the other three feet, with the margin
        assert float(ticks[i]["margin"]) >= 15.0  # type: ignore[arg-type]
    order = [next(iter(ticks[i]["swinging"])) for i in lifts]  # type: ignore[call-overload]
    assert order[:4] in (["leg2", "leg1", "leg3", "leg4"], ["leg1", "leg3", "leg4", "leg2"],
                         ["leg3", "leg4", "leg2", "leg1"], ["leg4", "leg2", "leg1", "leg3"])


def test_trot_swings_diagonal_pairs() -> None:
    robot = Robot()
    robot.stand()
    start = len(robot.ticks)
    robot.call(robot.planner._walk, c.WalkParams(direction="forward", speed_mm_s=40.0, gait="trot"))
    robot.run(8.0)
    swinging = [t["swinging"] for t in robot.ticks[start:] if t["swinging"]]
    assert swinging and all(s in DIAGONALS or any(s < d for d in DIAGONALS) for s in swinging)  # type: ignore
    assert {frozenset(s) for s in swinging} >= {frozenset(d) for d in DIAGONALS}  # type: ignore[arg-type]


def test_swing_has_no_velocity_jump_at_lift_off_or_touch_down() -> None:
    """In the world, a foot rests before it lifts and after it lands: its velocity changes by a few mm/s per
    tick at most, never by the body's speed (which a jump at lift-off or touch-down would show)."""
    robot = Robot()
    robot.stand()
    start = len(robot.ticks)
    speed = 20.0
    robot.call(robot.planner._walk, c.WalkParams(direction="forward", speed_mm_s=speed))
    robot.run(14.0)
    ticks = robot.ticks[start:]
    feet = np.array([t["feet"] for t in ticks])
    world = feet.copy()
    body_vx = np.array([t["velocity"][0] for t in ticks])  # type: ignore[index]
    world[:, :, 0] += np.cumsum(body_vx * DT)[:, None]  # the ground frame moves with the body
    velocity = np.diff(world, axis=0) / DT
    jumps = np.linalg.norm(np.diff(velocity, axis=0), axis=2)
    assert jumps.max() < 0.5 * speed
    landed = [i for i in range(1, len(ticks)) if ticks[i - 1]["swinging"] - ticks[i]["swinging"]]
    assert landed
    for i in landed:  # just after touch-down the foot is still in the world
        assert np.linalg.norm(velocity[i, :, :2], axis=1).min() < 1.0


def test_commands_that_need_an_unreachable_pose_are_refused_naming_the_leg() -> None:
    robot = Robot()
    with pytest.raises(JobError, match="stand pose"):
        robot.call(robot.planner._walk, c.WalkParams(direction="forward"))
    robot.stand()
    with pytest.raises(JobError, match=r"leg\d: this velocity needs a \d+ mm stride") as fast:
        robot.call(robot.planner._walk, c.WalkParams(direction="forward", speed_mm_s=200.0))
    assert fast.value.data["leg"] in robot.planner.legs
    with pytest.raises(JobError, match=r"leg2: cannot reach \(-500\.0, 0\.0, 0\.0\) mm") as far:
        robot.call(robot.planner._reach_method, c.ReachParams(leg="leg2", x_mm=-500.0, y_mm=0.0, z_mm=0.0))
    assert far.value.data == {"leg": "leg2", "reason": "unreachable"}
    with pytest.raises(JobError, match="cannot reach its stand point"):
        robot.call(robot.planner._pose, c.PoseParams(name="stand", height_mm=400.0))
    with pytest.raises(JobError, match="max_tilt_rad"):
        robot.call(robot.planner._pose, c.PoseParams(name="stand", roll_rad=0.9))
    with pytest.raises(JobError, match="no leg 'leg9'"):
        robot.call(robot.planner._reach_method, c.ReachParams(leg="leg9", x_mm=0.0, y_mm=0.0, z_mm=0.0))
    # Nothing refused changed the robot: it still stands, and walks when asked properly.
    robot.call(robot.planner._walk, c.WalkParams(direction="backward", speed_mm_s=15.0))
    robot.run(10.0)
    assert robot.planner.velocity.value[0] == pytest.approx(-15.0)


def test_commands_need_a_running_live_job() -> None:
    planner = GaitPlanner(GaitPlanner.Options.model_validate(SETTINGS.planner.options), AXES)
    with pytest.raises(JobError, match="not under live control"):
        asyncio.run(planner._walk(c.WalkParams(direction="forward")))
    planner.begin(planner.prepare(JobSource(name="t", text="live = true")), AXES.home.copy())
    with pytest.raises(JobError, match="not running"):
        asyncio.run(planner._pose(c.PoseParams(name="stand")))
    planner.step(DT, Motion.HOLD, Feedback(np.zeros(12), np.zeros(12)))
    with pytest.raises(JobError, match="paused or stopping"):
        asyncio.run(planner._pose(c.PoseParams(name="stand")))


def test_reach_moves_one_foot_while_the_others_hold() -> None:
    robot = Robot()
    robot.stand()
    before = robot.planner.feet.copy()
    target = (200.0, 120.0, -20.0)
    robot.call(robot.planner._reach_method, c.ReachParams(leg="leg1", x_mm=target[0], y_mm=target[1],
                                                           z_mm=target[2]))
    robot.run(6.0)
    foot = forward_kinematics(robot.planner.chains, robot.planner.angles)[0, -1]
    np.testing.assert_allclose(foot, target, atol=0.5)
    np.testing.assert_allclose(robot.planner.feet[1:], before[1:], atol=1e-9)  # planted in the world
    assert min(float(t["margin"]) for t in robot.ticks[-1000:]) >= 15.0  # type: ignore[arg-type]
    robot.call(robot.planner._pose, c.PoseParams(name="stand"))  # puts the foot back and the body over the middle
    robot.run(6.0)
    assert feet_at_stand(robot) < 1.0 and robot.planner.reach_state is None


def test_a_pause_before_the_body_has_shifted_drops_the_reach_without_moving_the_foot() -> None:
    """A reach paused while the body is still to shift over the other feet never lifts the foot. The dropped
    reach used to take one step of its move anyway when the body was already at rest where the pause sends it."""
    robot = Robot()
    robot.stand()
    robot.run(3.0)  # the body at rest over the middle, where a pause sends it back
    before = robot.planner.feet.copy()
    robot.call(robot.planner._reach_method, c.ReachParams(leg="leg1", x_mm=200.0, y_mm=120.0, z_mm=-20.0))
    robot.run(DT, Motion.HOLD)
    assert robot.planner.reach_state is None
    np.testing.assert_array_equal(robot.planner.feet, before)


def test_pause_settles_and_resume_walks_on() -> None:
    robot = Robot()
    robot.stand()
    robot.call(robot.planner._walk, c.WalkParams(direction="forward", speed_mm_s=20.0))
    robot.run(8.0)
    robot.run(12.0, Motion.HOLD)
    assert robot.planner.velocity.at_rest and feet_at_stand(robot) < 1.0
    robot.run(10.0)  # resume: the live command is still in force
    assert robot.planner.velocity.value[0] == pytest.approx(20.0)


def test_reverse_walks_back() -> None:
    robot = Robot()
    robot.stand()
    robot.call(robot.planner._walk, c.WalkParams(direction="left", speed_mm_s=15.0))
    robot.run(6.0)
    robot.run(25.0, Motion.REVERSE)  # from a stand (the feet settle first), then to the negated speed
    assert robot.planner.velocity.value[1] == pytest.approx(-15.0)


def test_a_gait_script_runs_to_its_end_and_settles() -> None:
    script = """
        name = "square"
        [[steps]]
        pose = { name = "stand" }
        for_s = 8.0
        [[steps]]
        walk = { direction = "forward", speed_mm_s = 15.0 }
        for_s = 8.0
    """
    robot = Robot(script)
    assert robot.planner.job is not None and robot.planner.job.duration_s == 16.0
    assert robot.run(40.0)
    assert feet_at_stand(robot) < 1.0
    with pytest.raises(JobError, match=r"step 2: leg\d: this velocity needs") as bad:
        robot.planner.prepare(JobSource(name="t", text=script.replace("15.0", "90.0")))
    assert bad.value.data["step"] == 2
    with pytest.raises(JobError, match="step 1: walking needs the stand pose"):
        robot.planner.prepare(JobSource(name="t", text='[[steps]]\nwalk = { direction = "forward" }\nfor_s = 1\n'))
    with pytest.raises(JobError, match="steps, or live = true"):
        robot.planner.prepare(JobSource(name="t", text="name = 'nothing'"))


@pytest.mark.parametrize("stand_s", [1.0, 2.0, 5.0])
def test_a_script_step_in_the_other_gait_waits_for_a_settled_stand(stand_s: float) -> None:
    """A trot step after a stand too short to settle (the creep, the settings' gait, still stepping its feet onto
    the stand points): the trot starts once the robot stands settled, and walks its whole step. It used to take
    over mid-swing, and the limits layer faulted on a femur's jump."""
    script = f"""
        [[steps]]
        pose = {{ name = "stand" }}
        for_s = {stand_s}
        [[steps]]
        walk = {{ direction = "forward", speed_mm_s = 40.0, gait = "trot" }}
        for_s = 6.0
    """
    robot = Robot(script)
    assert robot.run(40.0)  # the limits layer raises on any setpoint the servos cannot follow
    walking = [i for i, t in enumerate(robot.ticks) if np.any(t["velocity"])]
    assert robot.planner.gait == "trot" and walking
    assert not robot.ticks[walking[0] - 1]["swinging"]  # the walk began from a stand, nothing in the air
    moving = [robot.ticks[i] for i in walking]
    walked_s = len(moving) * DT
    assert walked_s > 6.0  # the step's whole time, ramps after it included
    assert {frozenset(t["swinging"]) for t in moving} - {frozenset()} <= {frozenset(d) for d in DIAGONALS}


def test_a_live_walk_in_another_gait_stops_the_walk_and_goes_on_in_the_new_gait() -> None:
    robot = Robot()
    robot.stand()
    robot.call(robot.planner._walk, c.WalkParams(direction="forward", speed_mm_s=15.0))
    robot.run(8.0)
    assert robot.planner.gait == "creep" and np.any(robot.planner.velocity.value)
    reply = robot.call(robot.planner._walk, c.WalkParams(direction="forward", speed_mm_s=40.0, gait="trot"))
    assert isinstance(reply, c.VelocityReply) and reply.gait == "trot"
    switched = len(robot.ticks)
    robot.run(20.0)  # the limits layer raises on any setpoint the servos cannot follow
    after = robot.ticks[switched:]
    stood = next(i for i, t in enumerate(after) if not np.any(t["velocity"]))  # it came to rest first
    assert robot.planner.gait == "trot"
    trotting = [t for t in after[stood:] if np.any(t["velocity"])]
    assert trotting and max(float(t["velocity"][0]) for t in trotting) == pytest.approx(40.0)
    pairs = {frozenset(t["swinging"]) for t in trotting} - {frozenset()}
    assert pairs and pairs <= {frozenset(d) for d in DIAGONALS}


def test_a_fault_rejoins_from_where_the_servos_stopped() -> None:
    robot = Robot()
    robot.stand()
    robot.call(robot.planner._walk, c.WalkParams(direction="forward", speed_mm_s=20.0))
    robot.run(6.0)
    robot.planner.rejoin(robot.limiter.position.copy())  # after a fault: the live command is dropped
    robot.limiter.reset(robot.limiter.position)
    assert robot.run(15.0, Motion.HOLD)
    assert feet_at_stand(robot) < 1.0


def test_the_stance_angles_agree_with_the_closed_form() -> None:
    robot = Robot()
    robot.stand()
    options = robot.planner.o
    body = robot.planner._to_body(robot.planner.feet)
    for i, leg in enumerate(robot.planner.legs):
        np.testing.assert_allclose(robot.planner.angles[i], closed_form(options, leg, body[i]), atol=0.01)
        np.testing.assert_allclose(foot_of(options, leg, robot.planner.angles[i]), body[i], atol=0.1)


def test_schedules() -> None:
    options = GaitPlanner.Options.model_validate(SETTINGS.planner.options)
    mounts = np.array([leg.mount_mm for leg in options.legs.values()])
    creep = schedule("creep", options.creep, mounts)
    assert creep.order == (1, 0, 2, 3)  # left hind, left fore, right hind, right fore
    windows = np.array([creep.window(p) for p in np.linspace(0, 1, 1001, endpoint=False)])
    assert ((windows >= 0).sum(axis=1) <= 1).all()  # one leg at a time
    assert ((windows >= 0).sum(axis=1) == 0).any()  # with four-foot phases for the body shift
    trot = schedule("trot", options.trot, mounts)
    assert trot.start[0] == trot.start[2] != trot.start[1] == trot.start[3]


def with_joint(field: str, value: float) -> dict[str, object]:
    import tomllib

    data = tomllib.loads(SPIDER.read_text(encoding="utf-8"))
    data["planner"]["options"]["chain"][1][field] = value
    return data


def test_joint_limits_must_agree_with_the_axes() -> None:
    with pytest.raises(SettingsError) as exc:
        parse_settings(with_joint("max_rad", 1.3), "spider.toml")
    messages = [reason for field, reason in exc.value.errors if field == "planner.options.chain.1.max_rad"]
    assert len(messages) == 4  # the chain serves all four legs: each femur disagrees
    assert "leg1.femur: the joint's max_rad 1.3 disagrees with axes.leg1.femur.max_rad 1.4" in messages
    renamed = with_joint("min_rad", -1.2)
    renamed["planner"]["options"]["chain"][1]["name"] = "thigh"  # type: ignore[index]
    with pytest.raises(SettingsError, match=r"no axis named 'leg1\.thigh'"):
        parse_settings(renamed, "spider.toml")


def tetherctl(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(Path(sys.executable).parent / "tetherctl"), *args], capture_output=True, text=True,
                          timeout=60, check=False)


def test_tetherctl_ik_offline() -> None:
    done = tetherctl("ik", "leg1", "150", "130", "-80", "--config", str(SPIDER), "--json")
    assert done.returncode == 0, done.stderr
    report = json.loads(done.stdout)
    assert set(report) == {"angles_rad", "joints", "foot", "reached", "error_mm"}
    options = GaitPlanner.Options.model_validate(SETTINGS.planner.options)
    np.testing.assert_allclose(report["angles_rad"], closed_form(options, "leg1", np.array([150.0, 130.0, -80.0])),
                               atol=0.01)
    assert len(report["joints"]) == 4 and report["joints"][0] == [60.0, 60.0, 0.0]
    assert report["reached"] is True and report["error_mm"] < 0.1
    far = tetherctl("ik", "leg1", "900", "0", "0", "--config", str(SPIDER), "--json")
    assert far.returncode == 1 and json.loads(far.stdout)["reached"] is False
    table = tetherctl("ik", "leg3", "-150", "-130", "-80", "--config", str(SPIDER))
    assert table.returncode == 0 and "leg3.tibia" in table.stdout and "reached" in table.stdout
    assert tetherctl("ik", "leg7", "0", "0", "0", "--config", str(SPIDER)).returncode == 1
    printer = Path(__file__).resolve().parents[1] / "examples" / "printer9.toml"
    assert "not 'gait'" in tetherctl("ik", "leg1", "0", "0", "0", "--config", str(printer)).stderr


def strict_json(text: str) -> object:
    """json.loads that refuses NaN and Infinity (which Python's json would read, and other parsers refuse)."""
    def refuse(name: str) -> object:
        raise ValueError(f"{name} in JSON output")
    return json.loads(text, parse_constant=refuse)


@pytest.mark.parametrize("coordinate", ["1e308", "-1e7", "nan", "inf"])
def test_tetherctl_ik_refuses_out_of_range_numbers_up_front(coordinate: str) -> None:
    """Issue 21: `tetherctl ik leg1 1e308 1e308 1e308 --json` printed numpy overflow warnings and bare NaN."""
    refused = tetherctl("ik", "leg1", "--config", str(SPIDER), "--json", "--", coordinate, coordinate, coordinate)
    assert refused.returncode == 2  # a usage error
    assert refused.stdout == ""
    assert "argument X: must be" in refused.stderr and "Warning" not in refused.stderr
    # The RPC refuses the same, naming the field.
    with pytest.raises(ValueError, match="x_mm"):
        c.ReachParams(leg="leg1", x_mm=float(coordinate), y_mm=0.0, z_mm=0.0)


def test_tetherctl_ik_json_is_strict_json_at_the_edge_of_the_range() -> None:
    edge = tetherctl("ik", "leg1", "--config", str(SPIDER), "--json", "--", "1e6", "-1e6", "1e6")
    assert edge.returncode == 1, edge.stderr  # far out of reach, and said so in valid JSON
    report = strict_json(edge.stdout)
    assert isinstance(report, dict) and report["reached"] is False
    assert report["error_mm"] == pytest.approx(np.linalg.norm(np.array([1e6, -1e6, 1e6]) - report["foot"]))
    assert "Warning" not in edge.stderr


@pytest.mark.slow
def test_tetherctl_drives_the_simulated_spider(tetherd: StartDaemon) -> None:
    daemon: Daemon = tetherd(config_text=allowing_programs(SPIDER.read_text(), SPIDER.parent))
    sock = ["--socket", daemon.socket_path]
    refused = tetherctl(*sock, "walk", "forward")
    assert refused.returncode == 1 and "not under live control" in refused.stderr
    live = Path(__file__).resolve().parents[1] / "examples" / "spider-live.toml"
    for step in (["load", str(live)], ["start"], ["pose", "stand"]):
        done = tetherctl(*sock, *step)
        assert done.returncode == 0, done.stderr
    fast = tetherctl(*sock, "walk", "forward", "--speed", "500")
    assert fast.returncode == 1 and "stride" in fast.stderr and "leg: leg" in fast.stderr
    assert tetherctl(*sock, "walk", "forward", "--speed", "20").returncode == 0
    assert "walk" in rpc_sync(daemon.socket_path, "schema")["result"]["methods"]
    assert tetherctl(*sock, "stop").returncode == 0
    deadline = 60.0
    while deadline > 0 and rpc_sync(daemon.socket_path, "status")["result"]["state"] != "idle":
        asyncio.run(asyncio.sleep(0.5))
        deadline -= 0.5
    status = rpc_sync(daemon.socket_path, "status")["result"]
    assert status["state"] == "idle", status["reason"]


def test_the_default_walk_and_turn_are_accepted() -> None:
    robot = Robot()
    robot.stand()
    for direction in ("forward", "backward", "left", "right", "turn-left", "turn-right"):
        reply = robot.call(robot.planner._walk, c.WalkParams(direction=direction))
        assert isinstance(reply, c.VelocityReply) and reply.stride_mm > 0
