"""Settings: every example validates; bad files are refused whole, naming file, field and reason."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.machine_util import EXAMPLES, two_axis_settings
from tether.daemon.settings import SettingsError, changed_fields, load_settings, with_value

EXAMPLE_FILES = sorted(EXAMPLES.glob("*.toml"))
MACHINES = {"printer9.toml": 10, "spider.toml": 12, "drone.toml": 8, "lidar.toml": 1}


#: The example settings files (the other .toml files there are programs: a flight, a scan, a gait script).
SETTINGS_FILES = [p for p in EXAMPLE_FILES if "\n[axes." in p.read_text(encoding="utf-8")]


def test_the_four_machines_are_there() -> None:
    assert set(MACHINES) <= {p.name for p in SETTINGS_FILES}


@pytest.mark.parametrize("path", SETTINGS_FILES, ids=lambda p: p.name)
def test_every_example_settings_file_loads_with_strict_types(path: Path) -> None:
    assert load_settings(path).axes


@pytest.mark.parametrize("name", sorted(MACHINES))
def test_example_settings_validate(name: str) -> None:
    settings = load_settings(EXAMPLES / name)
    assert len(settings.axes) == MACHINES[name]


def test_printer9_is_the_thesis_machine() -> None:
    settings = load_settings(EXAMPLES / "printer9.toml")
    assert [a for a in settings.axes] == [*(f"cable{i}" for i in range(1, 10)), "extruder"]
    assert all(a.kind == "linear" for a in settings.axes.values())
    assert settings.planner.kind == "gcode" and len(settings.planner.options["anchors_mm"]) == 9


def test_spider_has_four_legs_of_three_servos() -> None:
    names = list(load_settings(EXAMPLES / "spider.toml").axes)
    assert names == [f"leg{leg}.{j}" for leg in range(1, 5) for j in ("coxa", "femur", "tibia")]


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "machine.toml"
    path.write_text(text, encoding="utf-8")
    return path


AXIS = '[axes.x]\nkind = "linear"\nmin_mm = 0.0\nmax_mm = 10.0\nmax_speed_mm_s = 5.0\nmax_accel_mm_s2 = 50.0\n'


@pytest.mark.parametrize(("text", "field", "reason"), [
    ("[loop]\nrate_hz = 5000\n" + AXIS, "loop.rate_hz", "less than or equal to 1000"),
    ("[loop]\nrate = 250\n" + AXIS, "loop.rate", "Extra inputs are not permitted"),
    (AXIS.replace("max_mm = 10.0", "max_mm = -1.0"), "axes.x", "must be below max_mm"),
    (AXIS + 'transport = "can0"\n', "", "no transport named 'can0'"),
    (AXIS + "[planner]\nkind = \"warp\"\n", "planner.kind", "no planner named 'warp'"),
    (AXIS + "[planner.options]\nspeed_fraction = 2.0\n", "planner.options.speed_fraction", "less than or equal"),
    (AXIS + '[transports.sim]\nkind = "sim"\noptions = { lag = 1 }\n', "transports.sim.options.lag", "Extra"),
    ("[loop\n", "", "not valid TOML"),
])
def test_invalid_file_names_field_and_reason(tmp_path: Path, text: str, field: str, reason: str) -> None:
    path = write(tmp_path, text)
    with pytest.raises(SettingsError) as caught:
        load_settings(path)
    assert caught.value.source == str(path)
    assert any(f.startswith(field) and reason in r for f, r in caught.value.errors), caught.value.errors
    assert str(path) in str(caught.value)


ROTARY = '[axes.j]\nkind = "rotary"\nmin_rad = -1.0\nmax_rad = 1.0\nmax_speed_rad_s = 2.0\nmax_accel_rad_s2 = 9.0\n'
SPOOL = ("[axes.x.spool]\ndrum_radius_mm = 20.0\ncable_diameter_mm = 1.0\nwidth_mm = 30.0\n"
         "wound_at_zero_mm = 50.0\n")


@pytest.mark.parametrize(("text", "field"), [
    ('[loop]\nrate_hz = "250"\n' + AXIS, "loop.rate_hz"),  # a string is not a number
    (AXIS.replace("max_mm = 10.0", "max_mm = true"), "axes.x.max_mm"),  # nor is a boolean
    (AXIS.replace("max_speed_mm_s = 5.0", "max_speed_mm_s = nan"), "axes.x.max_speed_mm_s"),  # TOML has nan
    ("[loop]\nrate_hz = inf\n" + AXIS, "loop.rate_hz"),  # and inf
    ('[loop]\nspin_us = "fast"\n' + AXIS, "loop.spin_us"),  # a union: one error, named by the field
    ("[loop]\nuvloop = 1\n" + AXIS, "loop.uvloop"),  # 1 is not true
    ("[server]\nmax_connections = 10.0\n" + AXIS, "server.max_connections"),  # nor is 10.0 a count
    ("[machine]\nname = 5\n" + AXIS, "machine.name"),
    (AXIS + 'address = 1.5\n', "axes.x.address"),
    (AXIS + SPOOL.replace("20.0", '"20"'), "axes.x.spool.drum_radius_mm"),
    (ROTARY.replace("max_rad = 1.0", "max_rad = false"), "axes.j.max_rad"),
    ("[server]\nmax_connections = 8\nreserved_control_connections = 8\n" + AXIS,
     "server.reserved_control_connections"),
])
def test_types_are_strict_and_errors_name_the_exact_field(tmp_path: Path, text: str, field: str) -> None:
    with pytest.raises(SettingsError) as caught:
        load_settings(write(tmp_path, text))
    assert [f for f, _ in caught.value.errors] == [field], caught.value.errors


def test_integers_are_fine_floats_and_a_valid_spool_loads(tmp_path: Path) -> None:
    settings = load_settings(write(tmp_path, "[loop]\nrate_hz = 500\n" + AXIS.replace("10.0", "10") + SPOOL))
    assert settings.loop.rate_hz == 500.0 and settings.axes["x"].limits().high == 10.0


def test_set_through_the_settings_is_strict_too() -> None:
    old = two_axis_settings()
    for path, value in [("loop.rate_hz", "500"), ("loop.rate_hz", True), ("server.max_connections", 12.5),
                        ("loop.rate_hz", float("inf"))]:
        with pytest.raises(SettingsError) as caught:
            with_value(old, path, value)
        assert [f for f, _ in caught.value.errors] == [path], (path, value, caught.value.errors)
    assert with_value(old, "loop.rate_hz", 500).loop.rate_hz == 500.0


def test_the_control_reserve_defaults_to_a_quarter_of_the_connections_at_most_16() -> None:
    old = two_axis_settings()
    assert old.server.control_reserve == 16
    assert with_value(old, "server.max_connections", 8).server.control_reserve == 2
    assert with_value(old, "server.reserved_control_connections", 0).server.control_reserve == 0


def test_missing_file_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(SettingsError, match="cannot read"):
        load_settings(tmp_path / "nope.toml")


def test_changed_fields_say_which_are_live() -> None:
    old = two_axis_settings()
    new = with_value(with_value(old, "logging.level", "DEBUG"), "loop.rate_hz", 500.0)
    changes = dict(changed_fields(old, new))
    assert set(changes) == {"logging.level", "loop.rate_hz"}
    assert changes["logging.level"].get("live") and not changes["loop.rate_hz"].get("live")


def test_with_value_validates_and_rejects_unknown_paths() -> None:
    old = two_axis_settings()
    with pytest.raises(SettingsError, match=r"loop\.rate_hz"):
        with_value(old, "loop.rate_hz", 10.0)
    with pytest.raises(SettingsError, match="no such settings field"):
        with_value(old, "loop.speed", 1.0)
