"""The scene model of tether-web: what the page draws, from the settings and telemetry samples."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.e2e_util import REPO
from tests.ik_oracle import foot_of
from tests.test_gait import AXES, Robot
from tether.daemon.settings import load_settings
from tether.planners.gait import commands as c
from tether.planners.gait.config import GaitOptions
from tether.planners.gcode.options import GcodeOptions
from tether.planners.gcode.tension import TensionCheck
from tether.web.scene import (
    DRONE_ARM_MM,
    GREY,
    PrinterScene,
    Scene,
    SpiderScene,
    Trail,
    rotor_centers,
    scale_color,
    scene_for,
)


def example(name: str) -> dict:  # type: ignore[type-arg]
    return load_settings(REPO / "examples" / name).model_dump(mode="json")


def by_id(scene: Scene) -> dict:  # type: ignore[type-arg]
    return {p["id"]: p for p in scene.primitives()}


SPIDER = GaitOptions.model_validate(example("spider.toml")["planner"]["options"])
PRINTER = GcodeOptions.model_validate(example("printer9.toml")["planner"]["options"])
joint_angles = st.lists(st.floats(-1.2, 1.2), min_size=3, max_size=3)


@settings(max_examples=200, deadline=None)
@given(st.lists(joint_angles, min_size=4, max_size=4))
def test_the_legs_are_drawn_where_the_closed_form_puts_them(angles: list[list[float]]) -> None:
    # The oracle: the spider's leg in closed form (tests/ik_oracle.py), for the joints the setpoints carry.
    scene = SpiderScene(SPIDER)
    axes = SPIDER.axis_names()
    by_axis = {f"{leg}.{j.name}": angles[i][k] for i, leg in enumerate(SPIDER.legs)
               for k, j in enumerate(SPIDER.joints_of(leg))}
    scene.update("setpoints", {"axes": axes, "position": [by_axis[a] for a in axes], "velocity": [0.0] * len(axes)})
    for i, (leg, points) in enumerate(zip(SPIDER.legs, scene.joints(), strict=True)):
        np.testing.assert_allclose(points[0], SPIDER.legs[leg].mount_mm, atol=1e-9)
        np.testing.assert_allclose(points[-1], foot_of(SPIDER, leg, np.array(angles[i])), atol=1e-9)


def test_the_spider_is_drawn_from_its_joint_setpoints() -> None:
    scene = SpiderScene(SPIDER)
    axes = SPIDER.axis_names()
    before = by_id(scene)["feet"]["centers_mm"]
    position = [0.3 if name.endswith("coxa") else 0.0 for name in axes]
    scene.update("setpoints", {"axes": axes, "position": position, "velocity": [0.0] * len(axes)})
    scene.update("feet", {"swinging": [True, False, False, False]})
    drawn = by_id(scene)
    assert drawn["feet"]["centers_mm"] != before
    assert len(drawn["legs"]["segments_mm"]) == 4 * 3  # every bone of every leg
    assert drawn["feet"]["colors"][0] != drawn["feet"]["colors"][1]  # the swinging foot reads differently
    assert len(drawn["support"]["strokes_mm"][0]) == 4  # the three stance feet, closed
    # A straight leg (every joint at 0) reaches out along its mount's heading by the sum of its bones.
    leg1 = drawn["feet"]["centers_mm"][0]
    mount = SPIDER.legs["leg1"]
    reach = sum(j.bone_mm[0] for j in SPIDER.joints_of("leg1"))
    heading = mount.mount_yaw_rad + 0.3
    # Until the gait places it, the body stands over the world's origin at its standing height.
    expected = [mount.mount_mm[0] + reach * math.cos(heading), mount.mount_mm[1] + reach * math.sin(heading),
                SPIDER.poses["stand"].height_mm]
    np.testing.assert_allclose(leg1, expected, atol=0.1)


def test_the_spider_is_drawn_in_the_world_where_the_gait_puts_its_feet() -> None:
    # The oracle: the gait's own feet (ground frame) placed in the world by its odometry; the drawing gets there
    # another way, from the joint setpoints through forward kinematics and the body's pose.
    robot = Robot()
    robot.stand()
    scene = SpiderScene(SPIDER)
    scene.update("feet", robot.planner._feet_sample())
    start = scene.view()["focus_mm"]
    robot.call(robot.planner._walk, c.WalkParams(direction="forward", speed_mm_s=20.0))
    for seconds, command in ((10.0, None), (15.0, c.MoveParams(vx_mm_s=5.0, yaw_rad_s=0.05))):
        if command is not None:
            robot.call(robot.planner._move, command)
        for _ in range(int(seconds / 0.5)):
            robot.run(0.5)
            scene.update("feet", robot.planner._feet_sample())
    sample = robot.planner._feet_sample()
    scene.update("setpoints", {"axes": AXES.names, "position": robot.planner.output.tolist()})
    odometry = sample["odometry"]
    yaw = odometry["yaw_rad"]
    assert yaw > 0.1 and odometry["x_mm"] > 100.0  # it walked and turned
    turn = np.array([[math.cos(yaw), -math.sin(yaw), 0.0], [math.sin(yaw), math.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    world = np.array(sample["ground_mm"]) @ turn.T + [odometry["x_mm"], odometry["y_mm"], 0.0]
    drawn = by_id(scene)
    np.testing.assert_allclose(drawn["feet"]["centers_mm"], world, atol=1.0)
    # The camera follows the body, and the floor shows the way it came: from the start to where it is now.
    assert math.dist(scene.view()["focus_mm"][:2], start[:2]) > 100.0
    (track,) = drawn["track"]["strokes_mm"]
    assert math.dist(track[0][:2], [0.0, 0.0]) < 1.0
    assert math.dist(track[-1][:2], [odometry["x_mm"], odometry["y_mm"]]) < scene.track.step_mm


def test_cables_run_from_the_anchors_to_the_effector_coloured_by_tension() -> None:
    scene = PrinterScene(PRINTER)
    assert by_id(scene)["cables"]["colors"] == [GREY] * 9  # no tension data yet
    check = TensionCheck(PRINTER.geometry(), PRINTER.tension())
    point = np.array([100.0, -50.0, 800.0])
    tensions = check.lightest(point).tensions_n.tolist()
    scene.update("print", {"effector_mm": point.tolist(), "e_mm": 0.0, "tensions_n": tensions})
    cables = by_id(scene)["cables"]
    for (anchor, end), cable in zip(cables["segments_mm"], PRINTER.cables, strict=True):
        assert anchor == pytest.approx(PRINTER.anchors_mm[cable], abs=0.05)  # sent to 0.1 mm
        assert end == pytest.approx(point.tolist(), abs=0.05)
    lo, hi = PRINTER.tension_min_n, PRINTER.tension_max_n
    assert cables["colors"] == [scale_color(t, lo, hi) for t in tensions]
    assert len(set(cables["colors"])) > 1


def test_the_printed_path_is_drawn_only_where_filament_went_out() -> None:
    scene = PrinterScene(PRINTER)
    e = 0.0
    for i, extruding in enumerate([False] * 3 + [True] * 5 + [False] * 3 + [True] * 4):
        e += 0.1 if extruding else 0.0
        scene.update("print", {"effector_mm": [10.0 * i, 0.0, 300.0], "e_mm": e})
    strokes = by_id(scene)["path"]["strokes_mm"]
    # Two beads: from where the effector was when the filament started to the last extruding sample.
    assert [[p[0] for p in s] for s in strokes] == [[20.0 + 10 * k for k in range(6)],
                                                    [100.0 + 10 * k for k in range(5)]]


def test_the_nozzle_and_a_close_up_of_the_part_show_where_the_print_is() -> None:
    scene = PrinterScene(PRINTER)
    assert scene.view()["inset"] is None  # nothing printed yet: no close-up
    e = 0.0
    for k in range(40):  # a ring of 50 mm radius on the bed, filament going out
        e += 0.1
        angle = 2 * math.pi * k / 39
        scene.update("print", {"effector_mm": [50 * math.cos(angle), 50 * math.sin(angle), 300.2], "e_mm": e})
    drawn = by_id(scene)
    assert drawn["nozzle"]["tips_mm"][0] == pytest.approx([50.0, 0.0, 300.2])  # the nozzle's tip where it is
    inset = scene.view()["inset"]
    for stroke in drawn["path"]["strokes_mm"]:
        for point in stroke:
            assert math.dist(point, inset["center_mm"]) <= inset["radius_mm"] + 1e-6
    assert inset["radius_mm"] == pytest.approx(math.hypot(100.0, 100.0) / 2, abs=1.0)  # the ring's box, not more
    (x0, y0, z0), (x1, y1, _) = PRINTER.build_volume.min_mm, PRINTER.build_volume.max_mm
    assert drawn["bed"]["strokes_mm"] == [[[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0], [x0, y0, z0]]]


def test_a_cable_at_its_tension_limit_is_drawn_red_and_named() -> None:
    scene = PrinterScene(PRINTER)
    tensions = [20.0, 20.0, 20.0, 20.0, 20.0, 20.0, 1200.0, 900.0, 1500.0]
    # The limits come with the sample: a `set` of tension_max_n applies without the scene being rebuilt.
    scene.update("print", {"effector_mm": [0.0, 0.0, 1000.0], "e_mm": 0.0, "tensions_n": tensions,
                           "tension_min_n": 20.0, "tension_max_n": 1500.0, "tension_feasible": False})
    colors = by_id(scene)["cables"]["colors"]
    assert colors[8] == "#ff2020" and colors[:6] == ["#4080ff"] * 6 and "#ff2020" not in colors[6:8]
    readout = scene.view()["readout"]["tensions"]
    assert "at the upper limit: cable9" in readout and "no set within the limits" in readout
    assert scene.view()["legend"]["high"] == "1500 N"


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(st.floats(-1e3, 1e3), st.floats(-1e3, 1e3), st.booleans()), min_size=1, max_size=400),
       st.integers(4, 60))
def test_a_trail_stays_bounded_and_keeps_its_ends(moves: list[tuple[float, float, bool]], max_points: int) -> None:
    trail = Trail(max_points=max_points, step_mm=1.0)
    added: list[tuple[float, float, float]] = []
    for x, y, lift in moves:
        if lift:
            trail.lift()
        trail.add((x, y, 0.0))
        added.append((round(x, 1), round(y, 1), 0.0))  # kept as sent, to 0.1 mm
    assert trail.count == sum(map(len, trail.strokes)) <= max_points
    assert all(p in added for s in trail.strokes for p in s)  # decimated, never invented
    assert trail.strokes[-1][0] in added and trail.strokes[0]  # the newest stroke is kept
    assert added[-1] == trail.strokes[-1][-1] or math.dist(added[-1], trail.strokes[-1][-1]) < trail.step_mm


def test_tension_colours_run_from_blue_at_the_least_to_red_at_the_most() -> None:
    assert scale_color(20.0, 20.0, 2000.0) == "#4080ff"
    assert scale_color(2000.0, 20.0, 2000.0) == "#ff2020"
    assert scale_color(1010.0, 20.0, 2000.0) == "#40d060"
    assert scale_color(-5.0, 20.0, 2000.0) == "#4080ff" and scale_color(1e6, 20.0, 2000.0) == "#ff2020"
    # Every colour of the scale stands out from the page's background as well as text must (WCAG's 4.5:1).
    for share in np.linspace(0.0, 1.0, 51):
        assert contrast(scale_color(float(share), 0.0, 1.0), "#15171c") >= 4.5


def contrast(a: str, b: str) -> float:
    """WCAG 2's contrast ratio of two sRGB colours."""
    def luminance(color: str) -> float:
        c = np.array(list(bytes.fromhex(color[1:]))) / 255.0
        linear = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
        return float(linear @ [0.2126, 0.7152, 0.0722])
    high, low = sorted((luminance(a), luminance(b)), reverse=True)
    return (high + 0.05) / (low + 0.05)


@settings(max_examples=100, deadline=None)
@given(st.floats(-700, 700), st.floats(-700, 700), st.floats(300, 3200))
def test_display_tensions_hold_the_effector_within_the_bounds(x: float, y: float, z: float) -> None:
    check = TensionCheck(PRINTER.geometry(), PRINTER.tension())
    point = np.array([x, y, z])
    shown = check.lightest(point)
    assert shown.feasible == check.solve(point).feasible
    if shown.feasible:
        t = shown.tensions_n
        assert np.all(t >= PRINTER.tension_min_n - 1e-6) and np.all(t <= PRINTER.tension_max_n + 1e-6)
        force = PRINTER.geometry().directions(point).T @ t
        np.testing.assert_allclose(force, [0.0, 0.0, PRINTER.effector_mass_kg * 9.80665], atol=1e-3)


def test_drone_rotors_sit_round_the_body_at_the_arm_length() -> None:
    hubs = rotor_centers([100.0, 200.0, 1500.0], 0.3, 4)
    np.testing.assert_allclose(np.linalg.norm(hubs[:, :2] - [100.0, 200.0], axis=1), DRONE_ARM_MM)
    np.testing.assert_allclose(hubs[:, 2], 1500.0)
    scene = scene_for(example("drone.toml"))
    scene.update("pose", {"position_mm": [0.0, 0.0, 500.0], "yaw_rad": 0.0, "rotors_rad_s": [600.0, 650.0, 600.0,
                                                                                               550.0]})
    rotors = by_id(scene)["rotors"]
    assert len(rotors["strokes_mm"]) == 4 and len(set(rotors["colors"])) == 3


def test_lidar_beams_end_where_they_hit() -> None:
    scene = scene_for(example("lidar.toml"))
    ranges = [1000.0, None, 7000.0, 2000.0]
    scene.update("scan", {"ranges": ranges, "objects": [0, -1, -1, 1], "angle_min": 0.0,
                          "angle_increment": math.pi / 2, "range_max": 7000.0, "head_angle": math.pi})
    drawn = by_id(scene)
    origin = np.array(example("lidar.toml")["planner"]["options"]["origin_mm"])
    np.testing.assert_allclose(drawn["hits"]["points_mm"], origin + np.array([[1000.0, 0, 0], [0, -2000.0, 0]]),
                               atol=0.05)
    assert len(drawn["beams"]["segments_mm"]) == 2


@pytest.mark.parametrize(("file", "kind"), [("printer9.toml", "printer"), ("spider.toml", "spider"),
                                            ("drone.toml", "drone"), ("lidar.toml", "lidar"),
                                            ("printer9-can.toml", "printer")])
def test_every_example_machine_gets_its_drawing(file: str, kind: str) -> None:
    scene = scene_for(example(file))
    assert scene.kind == kind
    lo, hi = scene.extent_mm()
    assert all(a < b for a, b in zip(lo, hi, strict=True))


def test_the_lidar_is_drawn_whatever_its_mesh_paths_are_relative_to() -> None:
    settings = example("lidar.toml")
    settings["planner"]["options"]["scene"] = [{"kind": "mesh", "path": "only/tetherd/knows/where.stl"}]
    assert scene_for(settings).kind == "lidar"
