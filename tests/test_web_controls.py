"""The panel's controls (web/controls.py): forms from tetherd's schema, and each control enabled exactly when the
machine would accept it, checked against the gait planner itself; the program files a page may load."""

from __future__ import annotations

import asyncio
import copy
import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.test_gait import AXES, SETTINGS, Robot
from tether.daemon.machine import axis_spec
from tether.daemon.settings import load_settings
from tether.planners.base import JobError, Motion
from tether.planners.drone import DronePlanner
from tether.planners.gait import commands as c
from tether.planners.gait.planner import GaitPlanner
from tether.planners.gcode.planner import GcodePlanner
from tether.protocol.messages import MethodSpec, schema_of
from tether.web.controls import WALKS, disabled, forms, label_and_unit
from tether.web.programs import folders_of, list_programs

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def schema(planner: Any) -> dict[str, dict[str, Any]]:
    """The planner's methods as tetherd's `schema` gives them."""
    specs = {name: MethodSpec(m.params, m.result, m.access, m.summary) for name, m in planner.methods().items()}
    return json.loads(schema_of(specs).model_dump_json())["methods"]  # type: ignore[no-any-return]


def planner_of(example: str) -> Any:
    settings = load_settings(EXAMPLES / example)
    kinds = {"gait": GaitPlanner, "gcode": GcodePlanner, "drone": DronePlanner}
    cls = kinds[settings.planner.kind]
    return cls(cls.Options.model_validate(settings.planner.options), axis_spec(settings))


def by_id(items: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    return {i.get("id") or i["name"]: i for i in items}


def test_field_labels_carry_their_units() -> None:
    assert label_and_unit("speed_mm_s") == ("speed", "mm/s")
    assert label_and_unit("yaw_rate_rad_s") == ("yaw rate", "rad/s")
    assert label_and_unit("climb_accel_mm_s2") == ("climb accel", "mm/s²")
    assert label_and_unit("turn_deg") == ("turn", "°") and label_and_unit("cruise_s") == ("cruise", "s")
    assert label_and_unit("mm") == ("mm", "mm") and label_and_unit("leg") == ("leg", "")


def test_the_spider_panel_has_a_button_per_pose_and_direction_and_the_walk_speed_and_yaw_rate() -> None:
    panel = by_id(forms("spider", schema(planner_of("spider.toml")), {"leg": ["leg1", "leg2", "leg3", "leg4"]}))
    assert list(panel) == ["pose", "walk", "move", "reach"]
    walk = panel["walk"]
    assert [a["id"] for a in walk["actions"]] == [f"walk:{d}" for d in ("forward", "backward", "left", "right",
                                                                        "turn-left", "turn-right", "stop")]
    assert walk["actions"][0]["params"] == {"direction": "forward"}
    fields = by_id(walk["fields"])
    assert fields["speed_mm_s"]["value"] == 15.0 and fields["speed_mm_s"]["unit"] == "mm/s"
    assert fields["speed_mm_s"]["minimum"] == 0.0 and fields["speed_mm_s"]["maximum"] == 10000.0
    assert fields["yaw_rate_rad_s"]["value"] == 0.08 and fields["yaw_rate_rad_s"]["label"] == "yaw rate"
    assert fields["gait"]["options"] == ["", "creep", "trot"]  # blank: the settings' gait
    pose = panel["pose"]
    assert [a["label"] for a in pose["actions"]] == ["stand", "sit", "rest"]
    assert [f["name"] for f in pose["fields"]] == ["height_mm", "roll_rad", "pitch_rad"]
    assert by_id(pose["fields"])["height_mm"]["optional"] and by_id(pose["fields"])["height_mm"]["value"] is None
    reach = by_id(panel["reach"]["fields"])
    assert reach["leg"]["options"] == ["leg1", "leg2", "leg3", "leg4"] and not reach["x_mm"]["optional"]
    assert panel["reach"]["actions"] == [{"id": "reach", "label": "reach", "method": "reach", "params": {}}]


def test_the_printer_trims_a_named_cable_and_the_drone_sets_its_flight_and_lands() -> None:
    trim = by_id(forms("printer", schema(planner_of("printer9.toml")), {"cable": ["cable1", "cable2"]}))["trim"]
    fields = by_id(trim["fields"])
    assert fields["cable"]["options"] == ["cable1", "cable2"] and fields["mm"]["value"] == 1.0
    assert fields["relative"]["type"] == "checkbox" and fields["relative"]["value"] is True
    drone = by_id(forms("drone", schema(planner_of("drone.toml")), {}))
    flight = by_id(drone["drone.set"]["fields"])
    assert flight["height_mm"]["optional"] and flight["height_mm"]["value"] is None  # blank: unchanged
    assert flight["finish"]["options"] == ["", "land", "hover"]
    land = by_id(drone["drone.land"]["actions"])
    assert land["drone.land"]["method"] == "drone.land"
    assert json.loads(land["drone.land:load"]["params"]["program"]) == {"action": "land"}  # a flight file's form
    assert forms("lidar", {}, {}) == []  # a tetherd without the method offers no form for it


def test_the_state_machine_buttons_follow_the_allowed_events() -> None:
    status = {"state": "ready", "allowed": ["load", "start", "stop", "estop", "fault"], "job": {"name": "x"}}
    off = disabled("printer", status)
    assert set(off) == {"pause", "resume", "reverse", "clear"}
    assert "while ready" in off["pause"] and "load, start, stop" in off["pause"]
    idle = disabled("printer", {"state": "idle", "allowed": ["load", "estop"], "job": None})
    assert "start" in idle and "speed" in idle and "load" not in idle


# ----- the spider's controls against the gait planner's own answers --------------------------------------------

REACH_LEG = "leg1"


def calls(planner: GaitPlanner) -> dict[str, tuple[Any, Any]]:
    """Every spider control as the call its button makes (the form's defaults; move with a forward speed)."""
    foot = planner._to_body(planner.feet)[0] + np.array([0.0, 0.0, 20.0])  # just above where leg1's foot is
    table: dict[str, tuple[Any, Any]] = {
        f"pose:{name}": (GaitPlanner._pose, c.PoseParams(name=name)) for name in ("stand", "sit", "rest")}
    table.update({f"walk:{d}": (GaitPlanner._walk, c.WalkParams(direction=d))  # type: ignore[arg-type]
                  for d in ("forward", "backward", "left", "right", "turn-left", "turn-right", "stop")})
    table["move"] = (GaitPlanner._move, c.MoveParams(vx_mm_s=10.0))
    table["reach"] = (GaitPlanner._reach_method, c.ReachParams(leg=REACH_LEG, x_mm=foot[0], y_mm=foot[1],
                                                               z_mm=foot[2]))
    return table


def accepted(planner: GaitPlanner, handler: Any, params: Any) -> bool:
    try:
        asyncio.run(handler(copy.deepcopy(planner), params))
    except JobError:
        return False
    return True


@pytest.fixture(scope="module")
def situations() -> dict[str, tuple[str, GaitPlanner]]:
    """(state, planner) in the situations an operator meets."""
    out: dict[str, tuple[str, GaitPlanner]] = {}
    idle = GaitPlanner(GaitPlanner.Options.model_validate(SETTINGS.planner.options), AXES)
    out["no job"] = ("idle", idle)
    robot = Robot()
    out["live, resting"] = ("running", copy.deepcopy(robot.planner))
    robot.stand()
    out["standing"] = ("running", copy.deepcopy(robot.planner))
    held = copy.deepcopy(robot.planner)
    held.motion = Motion.HOLD
    out["paused"] = ("paused", held)
    walker = copy.deepcopy(robot)
    walker.call(walker.planner._walk, c.WalkParams(direction="forward"))
    walker.run(3.0)
    out["walking"] = ("running", walker.planner)
    reacher = copy.deepcopy(robot)
    reacher.call(reacher.planner._reach_method, calls(reacher.planner)["reach"][1])
    reacher.run(2.0)
    out["reaching"] = ("running", reacher.planner)
    script = Robot('live = true\n[[steps]]\npose = { name = "stand" }\nfor_s = 30.0\n')
    out["script steps"] = ("running", script.planner)
    return out


@pytest.mark.parametrize("situation", ["no job", "live, resting", "standing", "paused", "walking", "reaching",
                                       "script steps"])
def test_a_spider_control_is_enabled_exactly_when_the_gait_planner_accepts_it(
        situation: str, situations: dict[str, tuple[str, GaitPlanner]]) -> None:
    state, planner = situations[situation]
    status = {"state": state, "allowed": ["estop"], "job": None, "planner": {"kind": "gait", **planner.snapshot()}}
    off = disabled("spider", status)
    for control, (handler, params) in calls(planner).items():
        assert (control not in off) == accepted(planner, handler, params), (situation, control, off.get(control))
    if situation == "live, resting":
        assert "stand pose" in off["walk:forward"] and set(WALKS) <= set(off)


# ----- program files --------------------------------------------------------------------------------------------


def test_the_program_list_has_the_planners_files_under_the_allowed_folders(tmp_path: Path) -> None:
    jobs = tmp_path / "jobs"
    (jobs / "vases" / "deep" / "deeper").mkdir(parents=True)
    for name in ("b.gcode", "a.GCODE", "notes.txt", ".hidden.gcode", "vases/v1.gcode", "vases/deep/d.nc",
                 "vases/deep/deeper/too-deep.gcode"):
        (jobs / name).write_text("G28\n")
    (jobs / ".cache").mkdir()
    (jobs / ".cache" / "c.gcode").write_text("G28\n")
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    (outside / "o.gcode").write_text("G28\n")
    (jobs / "link").symlink_to(outside, target_is_directory=True)  # a folder link is not followed
    settings = tmp_path / "etc" / "tether.toml"
    settings.parent.mkdir()
    reply = {"source": str(settings), "settings": {"server": {"program_dirs": ["../jobs", str(tmp_path / "gone")]}}}
    folders = folders_of(reply)
    assert folders == [jobs.resolve(), (tmp_path / "gone").resolve()]  # relative to the settings file, as tetherd
    listing = list_programs(folders, (".gcode", ".nc"))
    assert [f["name"] for f in listing["files"]] == ["a.GCODE", "b.gcode", "vases/deep/d.nc", "vases/v1.gcode"]
    assert listing["files"][1]["path"] == str(jobs.resolve() / "b.gcode")
    assert len(listing["errors"]) == 1 and "gone" in listing["errors"][0] and not listing["truncated"]
    cut = list_programs(folders, (".gcode", ".nc"), limit=2)
    assert len(cut["files"]) == 2 and cut["truncated"]


def test_no_folder_configured_means_the_settings_files_own_folder(tmp_path: Path) -> None:
    (tmp_path / "walk.toml").write_text("live = true\n")
    reply = {"source": str(tmp_path / "tether.toml"), "settings": {"server": {"program_dirs": []}}}
    listing = list_programs(folders_of(reply), (".toml", ".json"))
    assert [f["name"] for f in listing["files"]] == ["walk.toml"]
    assert os.path.isabs(listing["files"][0]["path"])
