"""The lidar: beams on the thesis's grid at any loop rate, distances from the example room, live range and speed,
pause, stop and reverse, and the head as a continuous axis through the limits layer."""

from __future__ import annotations

import asyncio
import itertools
import json
import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.machine_util import EXAMPLES, Driver
from tether.daemon.settings import load_settings, parse_settings
from tether.daemon.state import Event, State
from tether.planners.base import AxisSpec, Feedback, JobError, JobSource, Motion
from tether.planners.lidar import MAX_HISTORY, THESIS_FPS, LidarOptions, LidarPlanner, LidarUpdate, ScanParams
from tether.planners.scan import beams_crossed
from tether.protocol.framing import DEFAULT_MAX_FRAME_BYTES

HEAD = AxisSpec(("head",), ("rad",), np.array([-np.inf]), np.array([np.inf]), np.zeros(1), np.array([6.0]),
                np.array([30.0]), ("continuous",))
WALL = {"kind": "plane", "name": "wall", "point_mm": [6000.0, 0.0, 0.0], "normal": [-1.0, 0.0, 0.0]}
NOTHING = Feedback(np.full(1, np.nan), np.full(1, np.nan))


def _planner(**options: Any) -> LidarPlanner:
    return LidarPlanner(LidarOptions.model_validate({"scene": [WALL], **options}), HEAD)


def _scan(planner: LidarPlanner, hz: float, revolutions: float = 1.0, limit_s: float = 60.0) -> int:
    planner.begin(planner.prepare(JobSource("s", text=f"revolutions = {revolutions}")), np.zeros(1))
    for tick in range(int(limit_s * hz)):
        if planner.step(1.0 / hz, Motion.FORWARD, NOTHING).finished:
            return tick + 1
    raise AssertionError("the session did not end")


def test_defaults_are_the_thesis_values() -> None:
    options = LidarOptions()
    assert options.speed_deg_s / THESIS_FPS == 3.0  # 3 degrees a frame
    assert options.range_mm == 7000.0  # 700 cm
    assert options.beam_step_deg == 3.0


@pytest.mark.parametrize("hz", [25.0, 100.0, 500.0])
def test_one_turn_casts_a_beam_every_3_degrees_at_any_rate(hz: float) -> None:
    planner = _planner()
    _scan(planner, hz)
    beams = planner.log.beams()
    angles = np.degrees(beams["angle_rad"])
    np.testing.assert_allclose(angles, np.arange(1, 121) * 3.0, atol=1e-9)
    # The wall at x = 6 m: r = 6000 / cos θ where the beam points at it, and the range marker elsewhere.
    theta = np.radians(angles)
    facing = np.cos(theta) > 6000.0 / 7000.0
    ranges = np.array(beams["range_mm"])
    np.testing.assert_allclose(ranges[facing], 6000.0 / np.cos(theta[facing]), rtol=1e-12)
    assert np.all(ranges[~facing] == 7000.0)
    assert np.array(beams["object"])[~facing].tolist() == [-1] * int((~facing).sum())
    assert set(np.array(beams["object"])[facing].tolist()) == {0}
    hits = np.array(beams["point_mm"])[facing]
    np.testing.assert_allclose(hits[:, 0], 6000.0)


def test_beam_times_follow_the_head_at_cruise_speed_whatever_the_rate() -> None:
    times = {}
    for hz in (100.0, 500.0):
        planner = _planner()
        _scan(planner, hz)
        times[hz] = np.array(planner.log.beams()["t_s"])
    spin_up_s = math.radians(75.0) / math.radians(360.0)
    cruise = slice(10, 110)  # beams cast at constant speed: between ticks the head angle is linear in time
    np.testing.assert_allclose(times[100.0][cruise], times[500.0][cruise], atol=1e-9)
    # Beam k at angle 3k° at 75 °/s, after a spin-up that cost half its duration.
    k = np.arange(1, 121)[cruise]
    np.testing.assert_allclose(times[100.0][cruise], k * 3.0 / 75.0 + spin_up_s / 2, atol=1e-9)


def test_a_fast_head_casts_a_fan_per_tick_on_the_same_grid() -> None:
    planner = _planner(speed_deg_s=300.0)
    ticks = _scan(planner, 50.0, revolutions=2)  # 6° a tick: two beams a tick at cruise speed
    assert planner.log.count == 240 and ticks < 240
    np.testing.assert_allclose(np.degrees(planner.log.beams()["angle_rad"]), np.arange(1, 241) * 3.0, atol=1e-9)


def test_the_grid_never_casts_a_beam_twice_when_the_head_turns_back() -> None:
    step = math.radians(3.0)
    k1, _, _ = beams_crossed(0.0, step, 0.0, 3 * step)  # forward onto a grid angle
    k2, _, _ = beams_crossed(0.0, step, 3 * step, 1.5 * step)  # and back from it
    k3, _, frac = beams_crossed(0.0, step, 1.5 * step, 2.5 * step)
    assert k1.tolist() == [1, 2, 3] and k2.tolist() == [2] and k3.tolist() == [2]
    assert frac.tolist() == pytest.approx([0.5])


@settings(max_examples=200, deadline=None)
@given(st.floats(-10.0, 10.0), st.floats(0.1, 40.0), st.lists(st.floats(0.0, 1.0), max_size=30),
       st.sampled_from([3.0, 0.5, 7.2]))
def test_the_beams_of_a_sweep_do_not_depend_on_how_it_is_cut_into_ticks(start: float, length: float,
                                                                      cuts: list[float], step_deg: float) -> None:
    step = math.radians(step_deg)
    points = [start, *sorted(start + c * length for c in cuts), start + length]
    whole, _, _ = beams_crossed(start, step, points[0], points[-1])
    pieces = [beams_crossed(start, step, a, b)[0] for a, b in itertools.pairwise(points)]
    assert np.concatenate(pieces).tolist() == whole.tolist()
    back = [beams_crossed(start, step, a, b)[0] for a, b in itertools.pairwise(reversed(points))]
    assert np.concatenate(back).tolist() == beams_crossed(start, step, points[-1], points[0])[0].tolist()


def test_the_longest_beam_log_fits_one_reply_frame() -> None:
    planner = _planner(beam_step_deg=0.1, history_beams=MAX_HISTORY, speed_deg_s=300.0)
    _scan(planner, 250.0, revolutions=2.5)
    assert planner.log.count == 9000
    reply = asyncio.run(planner.methods()["lidar.scan"].handler(ScanParams()))
    encoded = json.dumps({"jsonrpc": "2.0", "id": 1, "result": reply.model_dump(mode="json")})
    assert len(reply.model_dump()["beams"]["t_s"]) == MAX_HISTORY
    assert len(encoded) < DEFAULT_MAX_FRAME_BYTES


def test_scan_topic_is_a_laser_scan_of_the_latest_turn() -> None:
    planner = _planner()
    nothing = planner.topics()["scan"]()
    assert nothing["ranges"] == nothing["objects"] == [None] * 120  # nothing cast yet
    _scan(planner, 100.0)
    sample = planner.topics()["scan"]()
    assert sample["angle_increment"] == pytest.approx(math.radians(3.0))
    assert sample["angle_min"] == 0.0 and sample["angle_max"] == pytest.approx(math.radians(357.0))
    assert sample["scan_time"] == pytest.approx(360.0 / 75.0) and sample["range_max"] == 7000.0
    assert len(sample["ranges"]) == len(sample["objects"]) == 120
    assert sample["ranges"][0] == pytest.approx(6000.0) and sample["objects"][0] == 0
    assert sample["ranges"][60] is None and sample["objects"][60] == -1  # facing away: a miss, no range
    assert sample["object_names"] == ["wall"] and sample["revolution"] == 1


def test_range_and_speed_change_within_a_tick_and_bad_values_are_refused() -> None:
    planner = _planner()
    planner.begin(planner.prepare(JobSource("s", text="revolutions = 5")), np.zeros(1))
    for _ in range(200):
        planner.step(0.01, Motion.FORWARD, NOTHING)
    methods = planner.methods()
    result = asyncio.run(methods["lidar.set"].handler(LidarUpdate(range_mm=3000.0, speed_deg_s=150.0)))
    assert result.model_dump() == {"range_mm": 3000.0, "speed_deg_s": pytest.approx(150.0)}
    before = planner.log.count
    rate = planner.rate
    planner.step(0.01, Motion.FORWARD, NOTHING)
    assert planner.rate > rate  # speeding up from this tick on, within the head's acceleration
    assert planner.rate - rate == pytest.approx(math.radians(360.0) * 0.01)
    for _ in range(10):
        planner.step(0.01, Motion.FORWARD, NOTHING)
    new = planner.log.beams(planner.log.count - before)
    assert new["range_mm"] and all(r <= 3000.0 for r in new["range_mm"])  # the wall is beyond the new range
    with pytest.raises(JobError, match=r"speed_deg_s = 400 is above the head axis' 343\.775 °/s") as bad:
        asyncio.run(methods["lidar.set"].handler(LidarUpdate(speed_deg_s=400.0)))
    assert bad.value.data == {"field": "speed_deg_s"}


def test_pause_slows_the_head_to_rest_and_reverse_scans_back_to_the_start() -> None:
    planner = _planner()
    planner.begin(planner.prepare(JobSource("s", text="revolutions = 1")), np.zeros(1))
    for _ in range(200):
        planner.step(0.01, Motion.FORWARD, NOTHING)
    ticks = 0
    while not planner.step(0.01, Motion.HOLD, NOTHING).finished:
        ticks += 1
    assert planner.rate == 0.0 and ticks == pytest.approx(75.0 / 360.0 / 0.01, abs=1.5)
    held = planner.angle
    reached = planner.progress()[0]
    while not planner.step(0.01, Motion.REVERSE, NOTHING).finished:
        pass
    assert planner.angle == 0.0 and planner.progress()[0] == 0.0 < reached
    # Scanned on the way back, down to the start angle.
    assert planner.log.beams(3)["angle_rad"] == pytest.approx([math.radians(6.0), math.radians(3.0), 0.0])
    assert held > 0


def test_bad_sessions_and_options_name_what_is_wrong() -> None:
    planner = _planner()
    with pytest.raises(JobError, match=r"s: revolutions: Input should be greater than 0"):
        planner.prepare(JobSource("s", text="revolutions = 0"))
    with pytest.raises(JobError, match=r"s: turns: Extra inputs"):
        planner.prepare(JobSource("s", text="turns = 2"))
    with pytest.raises(ValueError, match=r"beam_step_deg \(7\) must divide 360"):
        LidarOptions(beam_step_deg=7.0)
    with pytest.raises(ValueError, match=r"lidar: speed_deg_s = 1000 is above the head axis' 343\.775 °/s"):
        _planner(speed_deg_s=1000.0)
    rotary = AxisSpec(("head",), ("rad",), np.array([-1.0]), np.array([1.0]), np.zeros(1), np.array([6.0]),
                      np.array([30.0]), ("rotary",))
    with pytest.raises(ValueError, match="must be a continuous axis"):
        LidarPlanner(LidarOptions(), rotary)


# ----- in the machine ----------------------------------------------------------------------------------------


def _example() -> Driver:
    settings = load_settings(EXAMPLES / "lidar.toml")
    data = settings.model_dump()
    for obj in data["planner"]["options"]["scene"]:  # the example's meshes, wherever the tests run from
        if obj["kind"] == "mesh":
            obj["path"] = str(EXAMPLES.parent / obj["path"])
    return Driver(parse_settings(data))


def test_the_example_room_is_scanned_through_the_limits_layer() -> None:
    d = _example()
    d.load("revolutions = 2")
    d.machine.fire(Event.START)
    for _ in range(5000):
        d.tick()
        if d.machine.state.state is not State.RUNNING:
            break
    assert d.machine.state.state is State.IDLE, d.machine.state.reason
    # The head axis counts its turns: two whole turns from where it started.
    assert d.written()[0] == pytest.approx(4 * math.pi)
    planner = d.machine.planner
    assert isinstance(planner, LidarPlanner)
    result = asyncio.run(planner.methods()["lidar.scan"].handler(ScanParams()))
    beams = result.model_dump()["beams"]
    assert len(beams["angle_rad"]) == 240
    names = result.model_dump()["object_names"]
    seen = {names[i] for i in beams["object"] if i >= 0}
    assert {"east wall", "crate", "ball", "pillar", "cube (STL)", "pyramid (OBJ)"} <= seen
    assert -1 in beams["object"]  # the doorway and the far corners are beyond 7 m
    assert planner.job is None and planner.log.count == 240  # the job ended; its scan stays for plots


def test_stop_mid_scan_brings_the_head_to_rest_and_clear_after_estop_goes_on_to_the_same_end() -> None:
    d = _example()
    d.load("revolutions = 1")
    d.machine.fire(Event.START)
    d.tick(500)
    d.machine.estop("test")
    d.machine.fire(Event.CLEAR)
    assert d.machine.state.state is State.READY
    d.machine.fire(Event.RESUME)  # continue the scan (start would begin it again)
    for _ in range(5000):
        d.tick()
        if d.machine.state.state is not State.RUNNING:
            break
    assert d.machine.state.state is State.IDLE and d.written()[0] == pytest.approx(2 * math.pi)
    d.load("revolutions = 3")
    d.machine.fire(Event.START)
    d.tick(300)
    d.machine.fire(Event.STOP)
    for _ in range(1000):
        d.tick()
        if d.machine.state.state is State.IDLE:
            break
    d.tick()
    assert d.machine.state.state is State.IDLE and d.machine.limiter.at_rest


def test_settings_naming_a_missing_or_wrong_head_axis_are_refused_whole() -> None:
    from tether.daemon.settings import SettingsError

    data = load_settings(EXAMPLES / "lidar.toml").model_dump()
    data["planner"]["options"] = {"head_axis": "turret"}
    with pytest.raises(SettingsError, match=r"planner\.options: no axis named 'turret'"):
        parse_settings(data)
    data["planner"]["options"] = {}
    data["axes"]["head"] = {"kind": "rotary", "transport": "head", "min_rad": -1.0, "max_rad": 1.0,
                            "max_speed_rad_s": 6.0, "max_accel_rad_s2": 30.0}
    with pytest.raises(SettingsError, match=r"planner\.options: lidar: head_axis 'head' must be a continuous"):
        parse_settings(data)


def test_a_miss_is_out_of_range_in_the_scan_topic_and_a_return_at_range_max_is_a_return() -> None:
    """sensor_msgs/LaserScan: a miss is out of [range_min, range_max] (+inf); the topic is JSON, so it is null
    there. A wall exactly at range_max is a return of range_max; the bins beside it, which miss, are not."""
    planner = _planner(range_mm=6000.0)  # the wall is 6000 mm out, straight ahead: at exactly the range
    _scan(planner, 100.0)
    sample = planner.topics()["scan"]()
    assert sample["ranges"][0] == sample["range_max"] == 6000.0 and sample["objects"][0] == 0
    misses = [i for i, o in enumerate(sample["objects"]) if o == -1]
    assert len(misses) == 119 and all(sample["ranges"][i] is None for i in misses)
    assert json.loads(json.dumps(sample, allow_nan=False)) == sample  # valid JSON, no Infinity
