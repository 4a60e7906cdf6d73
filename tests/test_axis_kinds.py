"""Axes that turn without end (a lidar head) and speed-commanded axes (drone rotors) in settings and the limits
layer."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tether.daemon.machine import axis_spec
from tether.daemon.safety import ROUNDING, Limiter, LimitFault
from tether.daemon.settings import SettingsError, parse_settings

DT = 0.004
TAU = 2 * math.pi


def _settings(**extra_axes: dict[str, object]) -> dict[str, object]:
    return {"axes": {
        "head": {"kind": "continuous", "max_speed_rad_s": 6.0, "max_accel_rad_s2": 30.0,
                 "max_tracking_error_rad": 0.05},
        "rotor": {"kind": "velocity", "max_speed_rad_s": 900.0, "max_accel_rad_s2": 2000.0,
                  "max_tracking_error_rad_s": 20.0},
        "x": {"kind": "linear", "min_mm": -100.0, "max_mm": 100.0, "max_speed_mm_s": 50.0,
              "max_accel_mm_s2": 500.0},
        **extra_axes}}


def _limiter() -> Limiter:
    spec = axis_spec(parse_settings(_settings()))
    return Limiter(spec, np.array([0.05, 20.0, 1.0]))


def test_kinds_reach_the_axis_spec_with_their_units() -> None:
    spec = axis_spec(parse_settings(_settings()))
    assert spec.kinds == ("continuous", "velocity", "linear")
    assert spec.units == ("rad", "rad/s", "mm")
    assert spec.wraps.tolist() == [True, False, False]
    # A rotor's range is its speed range (one way unless reversible); its rate limit is its acceleration.
    assert (spec.min_pos[1], spec.max_pos[1], spec.max_speed[1]) == (0.0, 900.0, 2000.0)
    assert math.isinf(spec.min_pos[0]) and math.isinf(spec.max_pos[0])


def test_reversible_rotor_and_bad_fields_name_what_is_wrong() -> None:
    spec = axis_spec(parse_settings(_settings(r2={"kind": "velocity", "max_speed_rad_s": 10.0,
                                                  "max_accel_rad_s2": 5.0, "reversible": True})))
    assert spec.min_pos[3] == -10.0
    with pytest.raises(SettingsError, match=r"axes\.head\.min_rad"):
        parse_settings(_settings(head={"kind": "continuous", "min_rad": 0.0, "max_speed_rad_s": 6.0,
                                       "max_accel_rad_s2": 30.0}))
    with pytest.raises(SettingsError, match=r"axes\.rotor\.max_accel_rad_s2"):
        parse_settings(_settings(rotor={"kind": "velocity", "max_speed_rad_s": 10.0, "max_accel_rad_s2": -1.0}))


def test_a_continuous_axis_crosses_the_wrap_the_short_way() -> None:
    limiter = _limiter()
    limiter.reset(np.array([TAU - 0.01, 0.0, 0.0]))
    # 0.01 rad the short way round, even though the request reads as almost a whole turn back.
    out = limiter.apply(np.array([0.0001, 0.0, 0.0]), DT)
    assert out[0] > TAU - 0.01  # it moved forward, past 2π, and counts the turn
    for _ in range(200):
        out = limiter.apply(np.array([0.01, 0.0, 0.0]), DT)
    assert out[0] == pytest.approx(TAU + 0.01, abs=1e-9)


def test_a_continuous_axis_turns_for_ever_within_its_speed() -> None:
    limiter = _limiter()
    angle, speed = 0.0, 0.0
    for _ in range(5000):  # 20 s up to 4 rad/s: about 12.6 turns, requested modulo 2π
        speed = min(speed + 20.0 * DT, 4.0)
        angle += speed * DT
        limiter.apply(np.array([angle % TAU, 0.0, 0.0]), DT)
    assert limiter.position[0] == pytest.approx(angle, abs=1e-6)
    assert limiter.position[0] > 12 * TAU
    assert abs(limiter.velocity[0]) <= 6.0 * (1 + ROUNDING)


def test_a_continuous_axis_that_lags_faults_naming_it() -> None:
    limiter = _limiter()
    with pytest.raises(LimitFault, match=r"head: .*lag 1\.57 rad"):
        limiter.apply(np.array([math.pi / 2, 0.0, 0.0]), DT)


def test_a_rotor_speed_out_of_range_is_refused_and_slewed_within_its_acceleration() -> None:
    limiter = _limiter()
    with pytest.raises(LimitFault, match=r"rotor: setpoint above the maximum 900 rad/s"):
        limiter.apply(np.array([0.0, 901.0, 0.0]), DT)
    with pytest.raises(LimitFault, match=r"rotor: setpoint below the minimum 0 rad/s"):
        limiter.apply(np.array([0.0, -1.0, 0.0]), DT)
    speed = 0.0
    for _ in range(100):  # ramp requested at 1800 rad/s², inside the 2000 limit: followed exactly
        speed += 1800.0 * DT
        out = limiter.apply(np.array([0.0, min(speed, 700.0), 0.0]), DT)
    assert out[1] == pytest.approx(700.0)
    # A step of 50 rad/s is more than one tick can change (8 rad/s) and more than the tolerance (20): a fault.
    with pytest.raises(LimitFault, match="rotor: planner asked for more"):
        limiter.apply(np.array([0.0, 750.0, 0.0]), DT)


def test_a_fault_holds_rotor_speeds_while_positional_axes_brake() -> None:
    limiter = _limiter()
    for i in range(1, 60):
        limiter.apply(np.array([0.0, 1000.0 * DT * i, 20.0 * DT * i * 0.5]), DT)
    speed = limiter.position[1]
    while not limiter.at_rest:
        limiter.brake(DT)
    assert limiter.position[1] == pytest.approx(speed, rel=0.05)  # rotors keep spinning: the drone stays up
    assert limiter.velocity[2] == 0.0


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-50.0, 50.0), min_size=5, max_size=80), st.floats(0.0, TAU))
def test_whatever_angles_a_planner_sends_the_output_keeps_the_limits(requests: list[float], start: float) -> None:
    limiter = _limiter()
    limiter.reset(np.array([start, 0.0, 0.0]))
    previous_v = 0.0
    for angle in requests:
        before = limiter.position[0]
        try:
            limiter.apply(np.array([angle, 0.0, 0.0]), DT)
        except LimitFault as exc:
            assert exc.axis == "head"
            assert limiter.position[0] == before  # a refused setpoint changes nothing
            continue
        v = (limiter.position[0] - before) / DT
        assert abs(v) <= 6.0 * (1 + 1e-6)
        assert abs(v - previous_v) <= 30.0 * DT * (1 + 1e-6)
        # The output is within the tolerance of the request, modulo whole turns.
        assert abs((limiter.position[0] - angle + math.pi) % TAU - math.pi) <= 0.05 + 1e-9
        previous_v = v


def test_a_sweep_ramps_rotor_speeds_within_their_acceleration() -> None:
    from tests.machine_util import EXAMPLES, Driver, sweep
    from tether.daemon.settings import load_settings
    from tether.daemon.state import Event, State

    data = load_settings(EXAMPLES / "drone.toml").model_dump()
    data["planner"] = {"kind": "sweep", "options": {}}
    d = Driver(parse_settings(data))
    rotor = d.machine.axes.index("rotor1")
    d.load(sweep({"rotor1": 600.0}, {"rotor1": 0.0}))
    d.machine.fire(Event.START)
    speeds = []
    while d.machine.state.state is State.RUNNING:
        d.tick()
        speeds.append(d.written()[rotor])
    assert d.machine.state.state is State.IDLE, d.machine.state.reason
    # It turns at the waypoint within one tick of ramping (at the plan's half of the 2000 rad/s² limit).
    assert max(speeds) == pytest.approx(600.0, abs=1000.0 * d.period_s) and speeds[-1] == 0.0
    assert np.max(np.abs(np.diff(speeds))) <= 2000.0 * d.period_s * (1 + 1e-9)
