"""The spider's MuJoCo model from settings (daemon/sim/spider_model.py) against the gait planner's own kinematics
and an independent closed form; the physics settings' validation; the scenario metrics; and offline physics
scenarios: the creep (wave gait) walks forward standing, and servos too weak for the robot let it fall."""

from __future__ import annotations

import asyncio
import math
import time
import tomllib
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.ik_oracle import foot_of
from tests.servo_util import drive
from tether.daemon.settings import SettingsError, load_settings, parse_settings
from tether.daemon.sim import physics_scenarios as sc
from tether.daemon.sim.physics_offline import run_script
from tether.daemon.sim.physics_options import PhysicsOptions
from tether.daemon.sim.physics_servos import MAX_LAG_S, RealTimePhysics
from tether.daemon.sim.physics_setup import physics_setup, real_time_physics
from tether.daemon.sim.scenario_metrics import Recording, evaluate
from tether.daemon.sim.servos import simulator_for
from tether.daemon.sim.spider_model import M_PER_MM
from tether.daemon.sim.spider_world import SpiderWorld
from tether.daemon.transports.base import bound_axes
from tether.daemon.transports.servo.options import ServoSerialOptions
from tether.daemon.transports.servo_serial import ServoSerialTransport
from tether.planners.gait.config import build_chains
from tether.planners.gait.fabrik import forward_kinematics

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "spider-physics.toml"
SETTINGS = load_settings(EXAMPLE)
SETUP = physics_setup(SETTINGS)
GAIT, SPIDER = SETUP.gait, SETUP.spider
LOWER = np.array([j.min_rad for leg in GAIT.legs for j in GAIT.joints_of(leg)])
UPPER = np.array([j.max_rad for leg in GAIT.legs for j in GAIT.joints_of(leg)])


def feet_in_body_frame(angles: np.ndarray) -> np.ndarray:
    """MuJoCo's forward kinematics of the feet (mm), the body at the world origin, level."""
    data = mujoco.MjData(SPIDER.model)
    data.qpos[3:7] = (1.0, 0.0, 0.0, 0.0)
    data.qpos[SPIDER.qpos] = angles
    mujoco.mj_kinematics(SPIDER.model, data)
    return np.asarray(data.site_xpos[SPIDER.foot_site]) / M_PER_MM


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(0.0, 1.0), min_size=12, max_size=12))
def test_mujoco_puts_every_foot_where_the_planner_and_the_closed_form_do(shares: list[float]) -> None:
    angles = LOWER + np.array(shares) * (UPPER - LOWER)
    mj = feet_in_body_frame(angles)
    planner = forward_kinematics(build_chains(GAIT), angles.reshape(4, 3))[:, -1]
    assert np.abs(mj - planner).max() < 1e-6
    for i, leg in enumerate(GAIT.legs):
        assert np.abs(mj[i] - foot_of(GAIT, leg, angles[3 * i:3 * i + 3])).max() < 1e-6


def test_joint_ranges_servo_limits_and_masses_are_the_settings() -> None:
    model, physics = SPIDER.model, SETUP.physics
    joints = model.actuator_trnid[SPIDER.actuator, 0]
    assert np.allclose(model.jnt_range[joints], np.column_stack([LOWER, UPPER]))
    assert np.allclose(model.actuator_ctrlrange[SPIDER.actuator], np.column_stack([LOWER, UPPER]))
    assert np.allclose(model.actuator_forcerange[SPIDER.actuator], [-physics.torque_limit_N_m,
                                                                    physics.torque_limit_N_m])
    assert np.allclose(model.actuator_gainprm[SPIDER.actuator, 0], physics.servo_gain_N_m_rad)
    assert np.allclose(model.dof_damping[SPIDER.dof], physics.damping_N_m_s)
    bones = sum(physics.bones[j.name].mass_kg for leg in GAIT.legs for j in GAIT.joints_of(leg))
    assert SPIDER.total_mass_kg == pytest.approx(physics.body_mass_kg + bones)
    assert SPIDER.total_mass_kg == pytest.approx(0.6 + 4 * (0.065 + 0.075 + 0.03))


def example_data() -> dict[str, Any]:
    return tomllib.loads(EXAMPLE.read_text(encoding="utf-8"))


@pytest.mark.parametrize(("path", "value", "field"), [
    (("torque_limit_N_m",), 0.0, "physics.torque_limit_N_m"),
    (("bones", "tibia", "radius_mm"), -3.0, "physics.bones.tibia.radius_mm"),
    (("timestep_s",), 0.5, "physics.timestep_s"),
    (("foot_grip",), 1.0, "physics.foot_grip"),
])
def test_a_bad_physics_setting_is_refused_naming_the_field(path: tuple[str, ...], value: float, field: str) -> None:
    data = example_data()
    table = data["transports"]["servos"]["options"]["physics"]
    for key in path[:-1]:
        table = table[key]
    table[path[-1]] = value
    with pytest.raises(SettingsError) as caught:
        parse_settings(data, "spider")
    where = [path for path, _ in caught.value.errors]
    assert f"transports.servos.options.dynamixel.{field}" in where, caught.value


def test_a_joint_without_a_bone_or_a_robot_without_legs_is_refused_naming_the_field() -> None:
    data = example_data()
    del data["transports"]["servos"]["options"]["physics"]["bones"]["femur"]
    with pytest.raises(SettingsError, match=r"transports\.servos\.options\.physics\.bones\.femur"):
        physics_setup(parse_settings(data, "spider"))
    data = example_data()
    data["planner"] = {"kind": "sweep"}
    with pytest.raises(SettingsError, match=r"planner\.kind"):
        physics_setup(parse_settings(data, "spider"))


def test_physics_that_falls_behind_the_wall_clock_says_so_and_catches_up() -> None:
    now = [0.0]
    world = SpiderWorld(SPIDER)
    world.place(np.tile([0.0, 1.0, -2.0], 4))
    physics = RealTimePhysics(world, clock=lambda: now[0])
    physics.start()
    try:
        now[0] = 0.05  # within reach: physics steps up to the clock
        deadline = 0
        while world.time_s < 0.049 and deadline < 500:
            deadline += 1
            time.sleep(0.01)
        assert world.time_s == pytest.approx(0.05, abs=SPIDER.model.opt.timestep)
        assert physics.dropped_s == 0.0
        now[0] = 5.05  # the thread was not scheduled for 5 s: that time is given up, not stepped through
        while physics.dropped_s == 0.0 and deadline < 1000:
            deadline += 1
            time.sleep(0.01)
    finally:
        physics.stop()
    assert physics.dropped_s == pytest.approx(5.0, abs=MAX_LAG_S)
    assert world.time_s < 1.0


def synthetic(tilt_rad: float, slide_mm: float) -> Recording:
    """Two seconds: the body goes 100 mm forward and 10 mm left, tilting to ``tilt_rad``; foot 0 slides."""
    n = 201
    t = np.linspace(0.0, 2.0, n)
    body = np.column_stack([np.linspace(0, 100, n), np.linspace(0, 10, n), np.full(n, 90.0)])
    tilt = np.linspace(0, tilt_rad, n)
    rot = np.array([[[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]] for a in tilt])
    feet = np.zeros((n, 4, 3))
    feet[:, 0, 0] = np.linspace(0, slide_mm, n)
    contact = np.ones((n, 4), dtype=bool)
    contact[100:, 1] = False
    feet[100:, 1, 0] = 50.0  # foot 1 moves only while lifted: no slip
    torque = np.tile(np.linspace(-1.0, 1.0, n)[:, None], (1, 12))
    return Recording(t, body, rot, feet, contact, np.zeros(n, dtype=bool), np.ones((n, 12)), torque)


def test_metrics_of_a_known_recording() -> None:
    m = evaluate(synthetic(0.1, 7.0), 1.0)
    assert (m.forward_mm, m.lateral_mm) == pytest.approx((100.0, 10.0))
    assert m.course_error_rad == pytest.approx(math.atan2(10, 100))
    assert m.tilt_max_rad == pytest.approx(0.1) and not m.fell
    assert m.slip_mm == pytest.approx([7.0, 0.0, 0.0, 0.0]) and m.slip_max_mm == pytest.approx(7.0)
    assert m.peak_torque_N_m == pytest.approx(np.ones(12))
    assert m.rms_torque_N_m == pytest.approx(np.full(12, math.sqrt((np.linspace(-1, 1, 201) ** 2).mean())))
    fallen = evaluate(synthetic(1.0, 0.0), 1.0)
    assert fallen.fell and fallen.fell_at_s == pytest.approx(1.2, abs=0.02)


def test_the_creep_walks_forward_standing_and_straight() -> None:
    scenario = sc.walk("creep", 250.0, 20.0)
    run = run_script(SETTINGS, scenario.script)
    m = evaluate(run.recording, run.physics.torque_limit_N_m, start_s=scenario.walk_from_s)
    assert run.finished and not m.fell
    assert 200.0 < m.forward_mm < 300.0, m  # asked: 250 mm
    assert m.course_error_rad is not None and abs(m.course_error_rad) < 0.1, m
    assert abs(m.heading_change_rad) < 0.05, m
    assert m.tilt_max_rad < 0.1 and m.height_min_mm > 80.0, m
    assert float(m.peak_torque_N_m.max()) < run.physics.torque_limit_N_m  # never at the servos' limit


def test_servos_too_weak_for_the_robot_cannot_stand_it_up() -> None:
    scenario = sc.stand(4.0)
    strong = run_script(SETTINGS, scenario.script, extra_s=0.5)
    weak_physics = SETUP.physics.model_copy(update={"torque_limit_N_m": 0.15})
    weak = run_script(SETTINGS, scenario.script, physics=weak_physics, extra_s=0.5)
    stood, slumped = (evaluate(r.recording, r.physics.torque_limit_N_m) for r in (strong, weak))
    assert not stood.fell and stood.height_max_mm > 85.0
    assert slumped.fell and slumped.height_max_mm < 60.0  # the body lies on the floor
    assert float(slumped.saturated_share.max()) > 0.5  # the servos strained at their limit
    assert isinstance(weak.physics, PhysicsOptions)


def test_an_ssc32_simulator_with_physics_moves_the_joints_through_its_channel_map(tmp_path: Path) -> None:
    """The pulse controllers take the same backing: group moves on the pty turn the model's joints, through the
    SSC-32U example's channel table (mirrored femurs and tibias, offset neutrals)."""
    ssc32 = tomllib.loads((EXAMPLE.parent / "spider-ssc32.toml").read_text(encoding="utf-8"))
    data = example_data()
    options = ssc32["transports"]["servos"]["options"]
    data["transports"]["servos"]["options"] = {**options, "physics": {}}  # the physics defaults
    machine = parse_settings(data, "spider-ssc32-physics")
    axes = [b for _, b in bound_axes(machine.axes, "servos")]
    physics = real_time_physics(machine, "servos", axes, "test")
    order = [a.name for a in axes]
    target = np.array([a.settings.limits().home for a in axes])
    target[[order.index(f"{leg}.coxa") for leg in ("leg1", "leg2", "leg3", "leg4")]] = (0.3, -0.2, 0.25, -0.35)

    async def body() -> None:
        sim = simulator_for(ServoSerialOptions.model_validate(data["transports"]["servos"]["options"]).root, axes,
                            str(tmp_path / "ssc32-tty"), physics=physics)
        reached = await sim.start()
        transport = ServoSerialTransport("servos", reached, axes)
        try:
            await transport.open()
            await drive(transport, lambda t: target, 1.0, dt_s=0.01)
        finally:
            await transport.close()
            await sim.stop()

    asyncio.run(body())
    rad = dict(zip(SPIDER.axes, physics.state()[0], strict=True))
    # The coxas turn level, with no load: they reach their targets. Every joint turned the commanded way.
    for leg, want in zip(("leg1", "leg2", "leg3", "leg4"), (0.3, -0.2, 0.25, -0.35), strict=True):
        assert rad[f"{leg}.coxa"] == pytest.approx(want, abs=0.02)
    assert [rad[n] for n in order] == pytest.approx(list(target), abs=0.15)
