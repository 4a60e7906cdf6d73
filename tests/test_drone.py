"""The drone: the thesis's three stages (and the landing) against closed forms, rate independence, holds, live
parameters, and whole flights through the machine and its limits layer."""

from __future__ import annotations

import asyncio
import json
import math
import re
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from tests.machine_util import EXAMPLES, Driver
from tether.daemon.settings import load_settings, parse_settings
from tether.daemon.state import Event, State
from tether.planners.base import JobError, JobSource
from tether.planners.drone import DronePlanner, FlightFields, FlightUpdate
from tether.planners.flight import THESIS_FPS, FlightParams, FlightState, Stage, fly, landing, take_off
from tether.planners.flightcheck import Bounds, check
from tether.planners.ramp import rest_to_rest_s
from tether.protocol.messages import NoParams

P = FlightParams()
SPIN_S = P.hover_rotor_rad_s / P.rotor_accel_rad_s2  # rotors reach hover speed before the drone lifts
CLIMB_END = SPIN_S + rest_to_rest_s(P.height_mm, P.climb_mm_s, P.climb_accel_mm_s2)
TURN_END = CLIMB_END + rest_to_rest_s(P.turn_rad, P.yaw_rate_rad_s, P.yaw_accel_rad_s2)
SPEED_AT = CLIMB_END + P.speed_mm_s / P.accel_mm_s2
BRAKE_AT = SPEED_AT + P.cruise_s


def _at(t_s: float, params: FlightParams = P) -> FlightState:
    return fly(take_off(0.0, 0.0, 0.0, 0.0), params, t_s)


def _trace(hz: float, until_s: float = 60.0) -> list[FlightState]:
    state, out = take_off(0.0, 0.0, 0.0, 0.0), []
    for _ in range(int(until_s * hz)):
        state = fly(state, P, 1.0 / hz)
        out.append(state)
    return out


def test_defaults_are_the_thesis_values_per_frame() -> None:
    frame = 1.0 / THESIS_FPS
    assert P.climb_mm_s * frame == pytest.approx(4.0)  # 0.4 cm a frame
    assert P.height_mm == 1800.0 and math.degrees(P.turn_rad) == pytest.approx(20.0)
    assert P.speed_mm_s * frame == pytest.approx(100.0)  # 10 units (cm) a frame


@pytest.mark.parametrize(("t_s", "before", "after"), [
    (CLIMB_END, Stage.CLIMB, Stage.TURN), (TURN_END, Stage.TURN, Stage.CRUISE), (BRAKE_AT, Stage.CRUISE, Stage.BRAKE),
])
def test_stages_change_at_the_closed_form_times(t_s: float, before: Stage, after: Stage) -> None:
    assert _at(t_s - 1e-6).stage is before
    assert _at(t_s + 1e-6).stage is after


def test_each_stage_ends_at_its_height_angle_and_speed() -> None:
    climbed = _at(CLIMB_END + 1e-9)
    assert climbed.z == pytest.approx(1800.0, abs=1e-6) and climbed.vz == pytest.approx(0.0, abs=1e-6)
    assert climbed.rotor == P.hover_rotor_rad_s
    turned = _at(TURN_END + 1e-9)
    assert turned.yaw == pytest.approx(math.radians(20.0), abs=1e-9)
    # Uniformly accelerated forward from the start of the turn.
    assert turned.speed == pytest.approx(P.accel_mm_s2 * (TURN_END - CLIMB_END), rel=1e-6)
    cruising = _at(SPEED_AT + 0.5)
    assert cruising.speed == P.speed_mm_s and cruising.stage is Stage.CRUISE
    landed = _at(200.0)
    assert landed.stage is Stage.LANDED and landed.finished and landed.z == 0.0 and landed.rotor == 0.0


def test_forward_position_matches_an_independent_integral_of_the_turn() -> None:
    # Oracle: heading and speed written out from the closed forms, integrated by a fine midpoint rule.
    a, w, dd = P.yaw_accel_rad_s2, P.yaw_rate_rad_s, P.turn_rad
    ta = w / a
    cruise = (dd - w * ta) / w

    def heading(t: float) -> float:
        if t < ta:
            return 0.5 * a * t * t
        if t < ta + cruise:
            return 0.5 * a * ta * ta + w * (t - ta)
        r = 2 * ta + cruise - t
        return dd - 0.5 * a * r * r

    n, span = 200_000, TURN_END - CLIMB_END
    t = (np.arange(n) + 0.5) * span / n
    psi = np.vectorize(heading)(t)
    speed = P.accel_mm_s2 * t
    x, y = np.sum(speed * np.cos(psi)) * span / n, np.sum(speed * np.sin(psi)) * span / n
    turned = _at(TURN_END)
    assert (turned.x, turned.y) == pytest.approx((x, y), abs=1e-4)


def test_position_and_velocity_are_continuous_across_every_stage() -> None:
    hz = 100.0
    trace = _trace(hz)
    pos = np.array([(s.x, s.y, s.z) for s in trace])
    vel = np.array([s.velocity for s in trace])
    stages = [s.stage for s in trace]
    assert {Stage.CLIMB, Stage.TURN, Stage.CRUISE, Stage.BRAKE, Stage.DESCEND, Stage.LANDED} <= set(stages)
    step = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    assert step.max() <= P.speed_mm_s / hz * (1 + 1e-9)  # no jump in position
    dv = np.abs(np.diff(vel, axis=0))
    # No jump in velocity: each component changes by at most the largest acceleration in play (forward
    # acceleration plus the turn's centripetal share) in one tick.
    bound = (P.accel_mm_s2 + P.speed_mm_s * P.yaw_rate_rad_s) / hz
    assert dv.max() <= bound
    boundaries = [i for i in range(1, len(stages)) if stages[i] != stages[i - 1]]
    assert len(boundaries) >= 5
    for i in boundaries:
        assert np.linalg.norm(vel[i] - vel[i - 1]) <= bound


def test_the_same_flight_at_100_and_500_hz_within_a_micrometre() -> None:
    slow, fast = _trace(100.0), _trace(500.0)
    for i, s in enumerate(slow):
        f = fast[5 * i + 4]  # the same instant
        assert f.t_s == pytest.approx(s.t_s, abs=1e-9)
        assert (f.x, f.y, f.z) == pytest.approx((s.x, s.y, s.z), abs=1e-3)  # 1 µm
        assert f.yaw == pytest.approx(s.yaw, abs=1e-9)
        # A stage boundary that falls on the sampling instant may read either side of it (float rounding).
        assert s.stage in {fast[j].stage for j in range(5 * i + 3, min(5 * i + 6, len(fast)))}


def test_a_hold_hovers_in_place_and_the_flight_goes_on() -> None:
    cruising = _at(SPEED_AT + 1.0)
    held = cruising
    for _ in range(1000):
        held = fly(held, P, 0.01, forward=False)
    assert held.at_rest and held.stage is Stage.CRUISE and held.z == pytest.approx(1800.0)
    assert held.rotor == P.hover_rotor_rad_s  # the rotors keep it in the air
    braking = P.speed_mm_s**2 / (2 * P.accel_mm_s2)
    travelled = math.hypot(held.x - cruising.x, held.y - cruising.y)
    assert travelled == pytest.approx(braking, rel=1e-6)
    # Resumed, it accelerates again and still cruises its full time at speed before braking.
    resumed = fly(held, P, P.speed_mm_s / P.accel_mm_s2 + (P.cruise_s - 1.0) - 1e-6)
    assert resumed.stage is Stage.CRUISE
    assert fly(resumed, P, 2e-6).stage is Stage.BRAKE


def test_landing_from_the_climb_stops_rising_then_lands() -> None:
    climbing = _at(SPIN_S + 5.0)
    assert climbing.vz > 0
    state = landing(climbing)
    peak = state.z
    for _ in range(4000):
        state = fly(state, P, 0.01)
        peak = max(peak, state.z)
    assert state.stage is Stage.LANDED and state.z == 0.0 and state.finished
    assert peak == pytest.approx(climbing.z + climbing.vz**2 / (2 * P.climb_accel_mm_s2), abs=1e-6)


# ----- the planner in the machine ------------------------------------------------------------------------------


def _drone() -> Driver:
    return Driver(load_settings(EXAMPLES / "drone.toml"))


def _run_until(d: Driver, done: object, limit: int = 10_000) -> None:
    for _ in range(limit):
        d.tick()
        if callable(done) and done():
            return
    raise AssertionError(f"not done after {limit} ticks: {d.machine.state.state} {d.machine.planner.snapshot()}")


def test_a_whole_flight_through_the_limits_layer_with_rotors_within_theirs() -> None:
    d = _drone()
    d.load('cruise_s = 1.0\nname = "hop"\n')
    d.machine.fire(Event.START)
    rotors = d.machine.axes.index("rotor1")
    stages, peak_rotor = set(), 0.0
    for _ in range(6000):
        d.tick()
        stages.add(d.machine.planner.snapshot()["stage_name"])
        peak_rotor = max(peak_rotor, d.machine.limiter.position[rotors])
        if d.machine.state.state is not State.RUNNING:
            break
    assert d.machine.state.state is State.IDLE, d.machine.state.reason
    assert stages == {"climb", "turn", "cruise", "brake", "descend", "landed"}
    assert 600.0 <= peak_rotor <= 900.0
    x, y, z, yaw = (d.written()[d.machine.axes.index(n)] for n in ["x", "y", "z", "yaw"])
    assert z == 0.0 and yaw == pytest.approx(math.radians(20.0))
    assert math.degrees(math.atan2(y, x)) == pytest.approx(20.0, abs=1.0)  # flew off along the new heading


def _flying(flight: str, stage: str) -> Driver:
    """The example drone flying ``flight``, just into ``stage``."""
    d = _drone()
    d.load(flight)
    d.machine.fire(Event.START)
    _run_until(d, lambda: d.machine.planner.snapshot()["stage_name"] == stage)
    return d


def _stopped_in(stage: str, ticks: int, flight: str = "cruise_s = 2.0\n") -> Driver:
    """A flight stopped ``ticks`` into ``stage``, come to rest: the machine idle."""
    d = _flying(flight, stage)
    d.tick(ticks)
    d.machine.fire(Event.STOP)
    _run_until(d, lambda: d.machine.state.state is State.IDLE)
    return d


def test_stop_hovers_and_ends_the_job_then_a_land_job_brings_it_down() -> None:
    d = _stopped_in("cruise", 100, "cruise_s = 15.0\n")
    z = d.machine.axes.index("z")
    assert d.written()[z] == pytest.approx(1800.0)  # hovering
    assert d.machine.limiter.position[d.machine.axes.index("rotor2")] > 500.0
    d.load('action = "land"\n')
    _, duration_s, _ = d.machine.planner.progress()
    d.machine.fire(Event.START)
    ticks = d.index
    _run_until(d, lambda: d.machine.state.state is State.IDLE)
    assert d.written()[z] == 0.0
    # The estimate is the landing's closed form: descent from 1.8 m plus spinning the rotors down.
    assert (d.index - ticks) * d.period_s == pytest.approx(duration_s, abs=0.05)


def test_live_parameters_apply_next_tick_and_bad_ones_are_refused() -> None:
    d = _drone()
    d.load("cruise_s = 15.0\n")
    d.machine.fire(Event.START)
    planner = d.machine.planner
    assert isinstance(planner, DronePlanner)
    _run_until(d, lambda: planner.snapshot()["stage_name"] == "cruise" and planner.snapshot()["speed_mm_s"] == 2500)
    methods = planner.methods()
    asyncio.run(methods["drone.set"].handler(FlightUpdate(speed_mm_s=1500.0, height_mm=2500.0)))
    d.tick()
    assert planner.snapshot()["speed_mm_s"] < 2500.0  # slowing within one tick
    _run_until(d, lambda: planner.snapshot()["speed_mm_s"] == 1500.0 and planner.snapshot()["altitude_mm"] == 2500)
    with pytest.raises(JobError, match=r"speed_mm_s = 9000 is outside what axis x/y allows") as bad:
        asyncio.run(methods["drone.set"].handler(FlightUpdate(speed_mm_s=9000.0)))
    assert bad.value.data == {"field": "speed_mm_s"}
    with pytest.raises(JobError, match=r"height_mm = 30000 is outside what axis z allows"):
        asyncio.run(methods["drone.set"].handler(FlightUpdate(height_mm=30000.0)))
    result = asyncio.run(methods["drone.land"].handler(NoParams()))
    assert result.model_dump()["stage_name"] == "brake"
    _run_until(d, lambda: d.machine.state.state is State.IDLE, limit=20_000)
    assert d.machine.state.reason is None and d.written()[d.machine.axes.index("z")] == 0.0


def test_bad_flight_files_name_the_field() -> None:
    d = _drone()
    with pytest.raises(JobError, match=r"test: climb_mm_s: Input should be greater than 0"):
        d.load("climb_mm_s = -4\n")
    with pytest.raises(JobError, match=r"test: hieght_mm: Extra inputs"):
        d.load("hieght_mm = 4\n")
    with pytest.raises(JobError, match=r'action must be "fly" or "land"'):
        d.load('action = "loop"\n')
    assert d.machine.state.state is State.IDLE


def test_reverse_is_not_a_drone_motion_it_hovers_and_pauses() -> None:
    d = _flying("cruise_s = 15.0\n", "cruise")
    planner = d.machine.planner
    d.machine.fire(Event.REVERSE)
    _run_until(d, lambda: d.machine.state.state is State.PAUSED)
    assert planner.snapshot()["speed_mm_s"] == 0.0 and planner.snapshot()["altitude_mm"] == pytest.approx(1800.0)
    d.machine.fire(Event.RESUME)
    d.tick(10)
    assert planner.snapshot()["speed_mm_s"] > 0.0 and planner.snapshot()["stage_name"] == "cruise"


def test_settings_whose_axes_cannot_fly_the_flight_are_refused_whole() -> None:
    from tether.daemon.settings import SettingsError, parse_settings

    data = load_settings(EXAMPLES / "drone.toml").model_dump()
    data["planner"]["options"] = {"speed_mm_s": 5000.0}
    with pytest.raises(SettingsError, match=r"planner\.options: drone: speed_mm_s = 5000 is outside what axis x/y"):
        parse_settings(data)
    data["planner"]["options"] = {"rotor_axes": ["rotor1", "x"]}
    with pytest.raises(SettingsError, match=r"rotor_axes must be velocity axes"):
        parse_settings(data)
    data["planner"]["options"] = {"turn_deg": 200.0}
    data["axes"]["yaw"] = {"kind": "rotary", "transport": "flight", "min_rad": -3.14, "max_rad": 3.14,
                           "max_speed_rad_s": 1.5, "max_accel_rad_s2": 3.0}
    with pytest.raises(SettingsError, match=r"turn_deg = 200 is outside what axis yaw allows \[-179\.9"):
        parse_settings(data)



# ----- the flight against the axes' ranges ---------------------------------------------------------------------

POSE = ("x", "y", "z", "yaw")
STAGE = r"stage \d (climb|turn|cruise|brake|descend|landed|hovering)"


def _drone_at(x_mm: float, y_mm: float, rate_hz: float = 100.0) -> Driver:
    """The example drone on the ground at (x, y): its x and y axes' home."""
    data = load_settings(EXAMPLES / "drone.toml").model_dump()
    data["axes"]["x"]["home_mm"], data["axes"]["y"]["home_mm"] = x_mm, y_mm
    data["loop"]["rate_hz"] = rate_hz
    return Driver(parse_settings(data))


def _flight_file(flight: dict[str, Any]) -> str:
    return "".join(f"{key} = {json.dumps(value)}\n" for key, value in flight.items())


def _ranges(d: Driver) -> tuple[np.ndarray, np.ndarray, list[int]]:
    axes = d.machine.axes
    index = [axes.index(n) for n in POSE]
    return d.machine.axes.min_pos[index], d.machine.axes.max_pos[index], index


def _pose(d: Driver) -> dict[str, Any]:
    sample: dict[str, Any] = d.machine.planner.topics()["pose"]()
    return sample


def _sampled_beyond(flight: dict[str, Any], start: tuple[float, float], axis: str, low: float, high: float) -> float:
    """Oracle for a refusal: fly the flight with no ranges at all, 100 ticks a second, and measure how far beyond
    [low, high] it goes on ``axis``."""
    state, p, worst = take_off(*start, 0.0, 0.0), FlightFields(**flight).params(), -math.inf
    while not state.finished:
        state = fly(state, p, 0.01)
        value = {"x": state.x, "y": state.y, "z": state.z}[axis]
        worst = max(worst, value - high, low - value)
    return worst


@st.composite
def flights(draw: st.DrawFn) -> dict[str, Any]:
    """Flights within every parameter limit of the example drone (so only their paths can be refused)."""
    speed = draw(st.floats(0.0, 3000.0))
    # The turn's centripetal acceleration stays at most 1,898 mm/s², so accel_mm_s2 has at least 101 of the
    # axes' 2,000 left: floating-point rounding at the edge cannot take the sum past the limit.
    yaw_rate = draw(st.floats(20.0, min(85.0, math.degrees(1898.0 / max(speed, 1.0)))))
    return {  # short flights (most take 10 to 40 s), ticked through the machine
        "height_mm": draw(st.floats(200.0, 1500.0)), "climb_mm_s": draw(st.floats(300.0, 1000.0)),
        "climb_accel_mm_s2": draw(st.floats(150.0, 1000.0)), "turn_deg": draw(st.floats(-180.0, 180.0)),
        "yaw_rate_deg_s": yaw_rate, "yaw_accel_deg_s2": draw(st.floats(30.0, 170.0)), "speed_mm_s": speed,
        "accel_mm_s2": draw(st.floats(100.0, 1999.0 - speed * math.radians(yaw_rate))),
        "cruise_s": draw(st.floats(0.0, 12.0)), "finish": draw(st.sampled_from(["land", "hover"])),
    }


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(flights(), st.floats(-50000.0, 50000.0), st.floats(-50000.0, 50000.0), st.none() | st.floats(0.05, 0.95))
def test_every_accepted_flight_stays_in_range_and_every_refused_one_names_its_stage(
        flight: dict[str, Any], x_mm: float, y_mm: float, hold_at: float | None) -> None:
    """Through the machine and its limits layer, at 50 Hz: an accepted flight's setpoints stay inside every axis'
    range at every tick, equal the ``pose`` topic, and the flight ends (with a hold at ``hold_at`` of the way, it
    comes to rest inside and either flies on or waits, saying why, for a stop). A refused flight names the stage
    and the axis, and flown with no ranges it does go that far beyond."""
    d = _drone_at(x_mm, y_mm, rate_hz=50.0)
    low, high, index = _ranges(d)
    try:
        d.load(_flight_file(flight))
    except JobError as exc:
        assert re.search(rf"{STAGE}", str(exc)) and exc.data["stage"] in str(exc), exc
        axis = exc.data["axis"]
        assert f"axis {axis}'s range" in str(exc) and f"{exc.data['beyond']:g}" in str(exc)
        event("refused: a hold could leave" if str(exc).startswith("test: a hold") else "refused: it leaves")
        if not str(exc).startswith("test: a hold"):
            i = POSE.index(axis)
            assert _sampled_beyond(flight, (x_mm, y_mm), axis, low[i], high[i]) >= exc.data["beyond"] - 30.0
        return
    duration_s = d.machine.planner.progress()[1]
    d.machine.fire(Event.START)
    held = resumed = False
    for tick in range(30_000):
        d.tick()
        state = d.machine.state.state
        assert state not in (State.FAULT, State.ESTOP), d.machine.state.reason
        setpoints = d.machine.limiter.position[index]
        assert np.all(setpoints[:3] >= low[:3]) and np.all(setpoints[:3] <= high[:3])
        if state is State.IDLE:
            break
        pose = _pose(d)
        np.testing.assert_allclose(setpoints, [*pose["position_mm"], pose["yaw_rad"]], rtol=0, atol=1e-6)
        at_rest = not any(pose["velocity_mm_s"]) and pose["yaw_rate_rad_s"] == 0.0
        if hold_at is not None and not held and tick * d.period_s >= hold_at * duration_s:
            d.machine.fire(Event.PAUSE)
            held = True
        elif held and not resumed and at_rest:
            d.machine.fire(Event.RESUME)
            resumed = True
        elif (blocked := d.machine.planner.snapshot().get("blocked")) is not None and state is State.RUNNING:
            assert re.search(STAGE, blocked) and "beyond the" in blocked and at_rest, blocked
            event("held, then waits for a stop")
            d.machine.fire(Event.STOP)
    assert d.machine.state.state is State.IDLE and d.machine.state.reason is None
    event("accepted" + (", held" if held else ""))
    if hold_at is None:  # the estimate is the flight's own time (the rotors settle within a few ticks)
        assert tick * d.period_s == pytest.approx(duration_s, abs=0.1)


def test_a_flight_that_would_leave_its_range_is_refused_at_load_naming_stage_axis_and_distance() -> None:
    """The issue's flight: a 40 s cruise from home leaves x's ±50 m; it used to fly on with its x setpoint held at
    the limit while the planner's pose went on, then jump."""
    d = _drone()
    with pytest.raises(JobError) as refused:
        d.load("cruise_s = 40.0\n")
    beyond = _sampled_beyond({"cruise_s": 40.0}, (0.0, 0.0), "x", -50000.0, 50000.0)
    assert beyond == pytest.approx(refused.value.data["beyond"], abs=1e-3)  # the brake ends 53 m beyond
    assert str(refused.value) == (f"test: the flight leaves axis x's range in stage 2 cruise: it reaches "
                                  f"{50000 + beyond:g} mm, {beyond:g} mm beyond the maximum 50000 mm")
    assert refused.value.data == {"stage": "cruise", "axis": "x", "beyond": pytest.approx(beyond, abs=1e-3)}
    assert d.machine.state.state is State.IDLE and d.machine.planner.job is None


def test_a_flight_is_checked_from_where_the_drone_is_not_from_home() -> None:
    d = _drone()
    d.load('cruise_s = 12.0\nturn_deg = 0.0\nfinish = "hover"\n')  # ends hovering 40 m out along x
    d.machine.fire(Event.START)
    _run_until(d, lambda: d.machine.state.state is State.IDLE)
    assert d.written()[0] == pytest.approx(40000.0)
    with pytest.raises(JobError, match=r"leaves axis x's range in stage 2 cruise: it reaches 80000 mm"):
        d.load('cruise_s = 12.0\nturn_deg = 0.0\nfinish = "hover"\n')  # from home it would fit


def test_drone_set_that_would_leave_the_range_is_refused_and_the_flight_goes_on() -> None:
    d = _flying("cruise_s = 10.0\n", "cruise")
    planner = d.machine.planner
    with pytest.raises(JobError, match=r"^drone.set: the flight leaves axis x's range in stage 2 cruise"):
        asyncio.run(planner.methods()["drone.set"].handler(FlightUpdate(cruise_s=30.0)))
    _run_until(d, lambda: d.machine.state.state is State.IDLE)
    assert d.machine.state.reason is None and d.written()[0] < 40000.0  # flew its 10 s cruise, and landed


def test_a_hold_that_would_carry_the_flight_out_of_range_waits_hovering_until_told() -> None:
    """A hold in the cruise brakes and accelerates again: the cruise still gets its time at speed, so the flight
    ends 10 m further on. Checked again where it came to rest, that no longer fits: it hovers, says why, and a
    landing brings it down where it is."""
    d = _flying("cruise_s = 15.6\nturn_deg = 0.0\n", "cruise")  # ends 49 m out along x
    planner = d.machine.planner
    _run_until(d, lambda: planner.snapshot()["speed_mm_s"] == 2500)
    d.machine.fire(Event.PAUSE)
    _run_until(d, lambda: planner.snapshot()["speed_mm_s"] == 0.0)
    d.machine.fire(Event.RESUME)
    _run_until(d, lambda: planner.snapshot().get("blocked") is not None)
    held_x = d.written()[0]
    d.tick(100)
    assert d.machine.state.state is State.RUNNING and d.written()[0] == held_x  # hovering in place
    assert planner.snapshot()["blocked"].startswith("the flight leaves axis x's range in stage 2 cruise")
    result = asyncio.run(planner.methods()["drone.land"].handler(NoParams()))
    assert result.model_dump()["stage_name"] == "brake" and "blocked" not in planner.snapshot()
    _run_until(d, lambda: d.machine.state.state is State.IDLE, limit=5000)
    assert d.machine.state.reason is None and d.written()[0] == held_x and d.written()[2] == 0.0


def test_a_land_job_from_idle_knows_how_long_it_takes() -> None:
    """It used to plan the landing from the axes' home (on the ground: "about 0 s")."""
    d = _stopped_in("descend", 300)
    altitude = d.written()[d.machine.axes.index("z")]
    assert 100.0 < altitude < 1800.0
    job = d.machine.planner.prepare(JobSource(name="land", text='action = "land"\n'))
    d.machine.begin(job)
    assert job.duration_s > 1.0
    d.machine.fire(Event.START)
    ticks = d.index
    _run_until(d, lambda: d.machine.state.state is State.IDLE)
    assert (d.index - ticks) * d.period_s == pytest.approx(job.duration_s, abs=0.05)


def test_a_stop_in_the_descent_says_hovering_not_descending() -> None:
    d = _stopped_in("descend", 300)
    assert d.machine.planner.snapshot()["stage_name"] == "hovering" and d.machine.planner.snapshot()["stage"] == 6
    assert _pose(d)["stage_name"] == "hovering"
    # A flight stopped before it lifts off (the rotors spinning up) is on the ground, not hovering.
    assert _stopped_in("climb", 20).machine.planner.snapshot()["stage_name"] == "landed"


def test_a_hold_at_the_top_of_the_climb_goes_on_to_the_turn() -> None:
    """Held a hair below the height (closer than rounding), the climb used to wait there for ever."""
    held = _at(CLIMB_END - 1e-4)
    assert held.stage is Stage.CLIMB and held.vz > 0.0
    for _ in range(10):
        held = fly(held, P, 0.01, forward=False)
    assert held.at_rest and held.z != P.height_mm and held.z == pytest.approx(P.height_mm, abs=1e-5)
    assert fly(held, P, 0.01).stage is Stage.TURN


@settings(max_examples=30, deadline=None)
@given(flights(), st.lists(st.floats(20.0, 60000.0), min_size=4, max_size=4))
def test_the_check_holds_for_every_sampled_point_and_for_holds_from_them(flight: dict[str, Any],
                                                                         margins: list[float]) -> None:
    """The path check on its own, against ranges drawn around the start (so that flights graze them): for an
    accepted flight, every point sampled at 50 Hz, and holds from 20 points along it, stay inside; a refused path
    does go out by what the refusal says; the duration is the flight's."""
    p = FlightFields(**flight).params()
    low, high = (-margins[0], -margins[1], 0.0, -math.inf), (margins[2], margins[3], 20000.0, math.inf)
    result = check(take_off(0.0, 0.0, 0.0, 0.0), p, Bounds(low, high))
    event("accepted" if result.excursion is None else "refused, a hold" if result.excursion.by_hold else "refused")
    state, samples = take_off(0.0, 0.0, 0.0, 0.0), []
    while not state.finished:
        state = fly(state, p, 0.02)
        samples.append(state)
    assert state.t_s == pytest.approx(result.duration_s, abs=0.02)

    def beyond(points: list[FlightState], axis: int) -> float:
        values = np.array([(s.x, s.y, s.z)[axis] for s in points])
        return float(max(np.max(values - high[axis]), np.max(low[axis] - values)))

    if result.excursion is None:
        holds = []
        for start in samples[:: max(1, len(samples) // 20)]:
            while not start.at_rest:
                start = fly(start, p, 0.02, forward=False)
                holds.append(start)
        assert all(beyond(samples + holds, axis) <= 1e-6 for axis in range(3))
    elif not result.excursion.by_hold:
        speed = max(p.speed_mm_s, p.climb_mm_s)
        assert beyond(samples, result.excursion.axis) >= result.excursion.beyond - speed * 0.02


def test_a_hold_that_would_brake_off_the_curve_out_of_range_is_refused_even_when_the_path_fits() -> None:
    """A half turn while accelerating: the path curves back before x = 5.23 m, but a hold on the way goes straight
    on and brakes past it. The check refuses the flight for the hold (flying it, then holding, would fault)."""
    p = FlightParams(turn_rad=math.pi, yaw_rate_rad_s=math.radians(20.0), yaw_accel_rad_s2=math.radians(100.0),
                     accel_mm_s2=1000.0, speed_mm_s=3000.0, cruise_s=0.0, height_mm=500.0, climb_mm_s=500.0)
    wall = 5227.8
    result = check(take_off(0.0, 0.0, 0.0, 0.0), p, Bounds((-1e6, -1e6, 0.0, -math.inf), (wall, 1e6, 2e4, math.inf)))
    assert result.excursion is not None and result.excursion.by_hold and result.excursion.stage is Stage.TURN
    assert result.excursion.axis == 0 and result.excursion.bound == wall
    state, path_x, hold_x = take_off(0.0, 0.0, 0.0, 0.0), [], []
    while not state.finished:
        state = fly(state, p, 0.02)
        path_x.append(state.x)
        held = state
        while held.stage is Stage.TURN and not held.at_rest:
            held = fly(held, p, 0.02, forward=False)
            hold_x.append(held.x)
    assert max(path_x) < wall - 400.0 and max(hold_x) > wall + 400.0


def test_a_land_job_after_a_flight_that_ended_hovering_lands() -> None:
    """The landing used to take the last flight's ``finish = "hover"`` and end at once, still in the air."""
    d = _drone()
    d.load('cruise_s = 1.0\nfinish = "hover"\n')
    d.machine.fire(Event.START)
    _run_until(d, lambda: d.machine.state.state is State.IDLE)
    z = d.machine.axes.index("z")
    assert d.written()[z] == pytest.approx(1800.0)
    d.load('action = "land"\n')
    d.machine.fire(Event.START)
    _run_until(d, lambda: d.machine.state.state is State.IDLE, limit=5000)
    assert d.written()[z] == 0.0 and d.machine.planner.snapshot()["stage_name"] == "landed"
