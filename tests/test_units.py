import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from tether.daemon.settings import LinearAxis, RotaryAxis
from tether.daemon.transports.base import AxisBinding
from tether.daemon.transports.units import TurnsMap

finite = st.floats(-1e4, 1e4)


def _map() -> TurnsMap:
    cable = LinearAxis(min_mm=0, max_mm=5000, max_speed_mm_s=500, max_accel_mm_s2=5000, turns_per_mm=1 / 40.0,
                       turns_at_zero=-12.5)
    joint = RotaryAxis(min_rad=-1, max_rad=1, max_speed_rad_s=5, max_accel_rad_s2=50)
    return TurnsMap([AxisBinding("cable", 0, cable), AxisBinding("joint", 1, joint)])


def test_known_values() -> None:
    turns, turns_s = _map().to_turns(np.array([400.0, np.pi]), np.array([80.0, -2 * np.pi]))
    # 400 mm on a 40 mm-per-turn drum from -12.5 turns; a joint of half a turn at -1 turn/s.
    np.testing.assert_allclose(turns, [-2.5, 0.5])
    np.testing.assert_allclose(turns_s, [2.0, -1.0])


@given(finite, finite, finite, finite)
def test_round_trip(p0: float, p1: float, v0: float, v1: float) -> None:
    m = _map()
    pos, vel = np.array([p0, p1]), np.array([v0, v1])
    back_pos, back_vel = m.from_turns(*m.to_turns(pos, vel))
    np.testing.assert_allclose(back_pos, pos, atol=1e-9)
    np.testing.assert_allclose(back_vel, vel, atol=1e-9)


def _spooled() -> TurnsMap:
    spool = {"drum_radius_mm": 30.0, "cable_diameter_mm": 2.0, "width_mm": 20.0, "wound_at_zero_mm": 20000.0,
             "gear_ratio": 10.0}
    cable = LinearAxis(min_mm=300, max_mm=5000, home_mm=1000, max_speed_mm_s=500, max_accel_mm_s2=5000,
                       spool=spool)
    return TurnsMap([AxisBinding("cable", 0, cable)])


def test_spool_build_up_against_counting_turns_layer_by_layer() -> None:
    # Oracle: wind the drum one turn at a time, each turn at the radius of the cable wound so far; 10:1 gearing.
    m = _spooled()
    r0, d, width = 30.0, 2.0, 20.0
    k = d * d / (math.pi * width)
    wound_start, wound_end = 20000.0 - 300.0, 20000.0 - 1300.0  # the axis goes from 300 to 1300 mm
    turns, wound = 0.0, wound_start
    step = 0.001  # drum turns
    while wound > wound_end:
        wound -= 2 * math.pi * math.sqrt(r0 * r0 + k * wound) * step
        turns += step
    a, _ = m.to_turns(np.array([300.0]), np.array([0.0]))
    b, _ = m.to_turns(np.array([1300.0]), np.array([0.0]))
    assert (b - a)[0] == pytest.approx(10.0 * turns, rel=1e-3)


@given(st.floats(300, 5000), st.floats(-500, 500))
def test_spool_round_trip_and_rate(position: float, velocity: float) -> None:
    m = _spooled()
    turns, turns_s = m.to_turns(np.array([position]), np.array([velocity]))
    back, back_v = m.from_turns(turns, turns_s)
    assert back[0] == pytest.approx(position, abs=1e-6)
    assert back_v[0] == pytest.approx(velocity, abs=1e-6)
    # The rate is the derivative of the position map.
    h = 1e-3
    up, _ = m.to_turns(np.array([position + h]), np.array([0.0]))
    down, _ = m.to_turns(np.array([position - h]), np.array([0.0]))
    assert turns_s[0] == pytest.approx((up - down)[0] / (2 * h) * velocity, rel=1e-5, abs=1e-9)


def test_a_spool_too_small_for_the_cable_is_refused() -> None:
    spool = {"drum_radius_mm": 30.0, "cable_diameter_mm": 2.0, "width_mm": 20.0, "wound_at_zero_mm": 1000.0}
    with pytest.raises(ValueError, match="cannot pay out more cable"):
        LinearAxis(min_mm=300, max_mm=5000, home_mm=1000, max_speed_mm_s=500, max_accel_mm_s2=5000, spool=spool)


def test_a_winch_holds_its_tension_with_the_torque_that_reels_in() -> None:
    # 40 mm a turn is a 6.366 mm drum radius: 10 N is 0.0637 N m, against the turns that pay out (forward here).
    cable = _map()
    torque = cable.reel_in_torque_nm(np.array([400.0, 0.0]), np.array([10.0, 0.0]))[0]
    assert torque == pytest.approx(-10.0 * 40.0 / (2 * math.pi) / 1000.0)
    assert cable.tension_n(np.array([400.0, 0.0]), np.array([torque, 0.0]))[0] == pytest.approx(10.0)
    assert cable.tension_n(np.array([400.0, 0.0]), np.array([-torque, 0.0]))[0] == 0.0  # it pays out: no pull


@given(st.floats(300.0, 5000.0), st.floats(0.0, 2500.0))
def test_a_spool_pulls_with_its_radius_where_the_cable_leaves_it(position_mm: float, tension_n: float) -> None:
    # Oracle: the work balance T dx = τ dθ, the motor's turns for a 1 µm pay-out differenced.
    m = _spooled()
    at = np.array([position_mm])
    turns_per_mm = (m.to_turns(at + 5e-4, np.zeros(1))[0] - m.to_turns(at - 5e-4, np.zeros(1))[0])[0] / 1e-3
    torque = m.reel_in_torque_nm(at, np.array([tension_n]))[0]
    assert torque == pytest.approx(-tension_n / (2 * math.pi * turns_per_mm * 1000.0), rel=1e-5, abs=1e-12)
    assert m.tension_n(at, np.array([torque]))[0] == pytest.approx(tension_n, rel=1e-9, abs=1e-9)
