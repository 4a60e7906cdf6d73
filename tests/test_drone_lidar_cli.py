"""``tetherctl lidar`` and ``tetherctl drone`` against a real tetherd on the example machines, and the scan plot."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.e2e_util import Daemon, StartDaemon, allowing_programs
from tests.machine_util import EXAMPLES
from tether.protocol.cli import main
from tether.protocol.scanplot import PlotUnavailable, plot_scan

pytestmark = pytest.mark.slow


def _ctl(capsys: pytest.CaptureFixture[str], daemon: Daemon, *argv: str) -> tuple[int, str, str]:
    code = main(["--socket", daemon.socket_path, *argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def _status(capsys: pytest.CaptureFixture[str], daemon: Daemon) -> dict[str, Any]:
    code, out, err = _ctl(capsys, daemon, "status", "--json")
    assert code == 0, err
    result: dict[str, Any] = json.loads(out)
    return result


def _wait(capsys: pytest.CaptureFixture[str], daemon: Daemon, done: Any, timeout: float = 60.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while True:
        status = _status(capsys, daemon)
        if done(status):
            return status
        assert time.monotonic() < deadline, f"timed out; last status: {status}"
        time.sleep(0.05)


def _lidar_settings() -> str:
    # The example's meshes are relative to the repository; the daemon runs in a folder of its own.
    text = (EXAMPLES / "lidar.toml").read_text()
    return text.replace('path = "examples/', f'path = "{EXAMPLES}/')


def _axis(status: dict[str, Any], name: str) -> float:
    value: float = next(a["setpoint"] for a in status["axes"] if a["name"] == name)
    return value


def test_lidar_scans_and_plots_the_room(tetherd: StartDaemon, capsys: pytest.CaptureFixture[str],
                                        tmp_path: Path) -> None:
    daemon = tetherd(config_text=allowing_programs(_lidar_settings(), EXAMPLES))
    assert _ctl(capsys, daemon, "load", str(EXAMPLES / "lidar-scan.toml"))[0] == 0
    code, out, err = _ctl(capsys, daemon, "lidar", "set", "--speed-deg-s", "300")
    assert code == 0 and "head speed 300 °/s" in out, err
    code, _, err = _ctl(capsys, daemon, "start", "--follow")
    assert code == 0, err
    status = _status(capsys, daemon)
    assert status["state"] == "idle" and status["planner"]["beams"] == 240
    for name in ("scan.png", "scan.svg"):
        code, out, err = _ctl(capsys, daemon, "lidar", "plot", str(tmp_path / name))
        assert code == 0, err
        assert f"{name}: 240 beams" in out
    assert (tmp_path / "scan.png").read_bytes().startswith(b"\x89PNG")
    assert "<svg" in (tmp_path / "scan.svg").read_text()
    code, out, err = _ctl(capsys, daemon, "subscribe", "scan", "--count", "1", "--json")
    assert code == 0, err
    sample = json.loads(out)["sample"]
    assert len(sample["ranges"]) == 120 and sample["range_max"] == 7000.0
    code, _, err = _ctl(capsys, daemon, "lidar", "set", "--speed-deg-s", "1000")
    assert code == 1 and "speed_deg_s = 1000 is above the head axis'" in err
    code, _, err = _ctl(capsys, daemon, "lidar", "plot", str(tmp_path / "scan.pdf"))
    assert code == 1 and "written as .png or .svg" in err


def test_drone_fly_hold_fly_land(tetherd: StartDaemon, capsys: pytest.CaptureFixture[str]) -> None:
    daemon = tetherd(config_text=allowing_programs((EXAMPLES / "drone.toml").read_text(), EXAMPLES))
    # A short hop (the thesis's 10 cm/s climb to 180 cm takes 18 s each way), well inside the axes' limits.
    code, out, err = _ctl(capsys, daemon, "drone", "fly", "--height-mm", "400", "--climb-mm-s", "400",
                          "--climb-accel-mm-s2", "300", "--cruise-s", "10")
    assert code == 0 and "loaded fly" in out and "running" in out, err
    _wait(capsys, daemon, lambda s: s["planner"]["stage_name"] == "cruise")
    code, out, err = _ctl(capsys, daemon, "drone", "hold")
    assert code == 0 and "paused" in out, err
    held = _wait(capsys, daemon, lambda s: s["planner"]["speed_mm_s"] == 0.0)
    assert held["planner"]["altitude_mm"] == pytest.approx(400.0) and held["state"] == "paused"
    assert _axis(held, "rotor1") > 500.0  # hovering, rotors at speed
    code, out, err = _ctl(capsys, daemon, "drone", "fly", "--speed-mm-s", "800")
    assert code == 0 and "speed_mm_s = 800.0" in out and "running" in out, err
    _wait(capsys, daemon, lambda s: s["planner"]["speed_mm_s"] == 800.0)
    code, out, err = _ctl(capsys, daemon, "drone", "land")
    assert code == 0 and "landing (stage brake)" in out, err
    landed = _wait(capsys, daemon, lambda s: s["state"] == "idle")
    assert landed["reason"] is None and _axis(landed, "z") == 0.0 and _axis(landed, "rotor3") == 0.0
    code, _, err = _ctl(capsys, daemon, "drone", "hold")
    assert code == 1 and "cannot pause while idle" in err
    code, _, err = _ctl(capsys, daemon, "drone", "set", "--speed-mm-s", "9000")
    assert code == 1 and "speed_mm_s = 9000 is outside what axis x/y allows" in err


def test_drone_land_from_a_hover_says_how_long_and_a_flight_out_of_range_is_refused(
        tetherd: StartDaemon, capsys: pytest.CaptureFixture[str]) -> None:
    daemon = tetherd(config_text=allowing_programs((EXAMPLES / "drone.toml").read_text(), EXAMPLES))
    code, _, err = _ctl(capsys, daemon, "drone", "fly", "--cruise-s", "40")
    assert code == 1 and "the flight leaves axis x's range in stage 2 cruise" in err and "beyond the maximum" in err
    assert _status(capsys, daemon)["state"] == "idle"
    code, out, err = _ctl(capsys, daemon, "drone", "fly", "--height-mm", "400", "--climb-mm-s", "400",
                          "--climb-accel-mm-s2", "300", "--speed-mm-s", "500", "--cruise-s", "1", "--finish", "hover")
    assert code == 0 and "running" in out, err
    hovering = _wait(capsys, daemon, lambda s: s["state"] == "idle")
    assert hovering["planner"]["stage_name"] == "hovering" and _axis(hovering, "z") == pytest.approx(400.0)
    code, out, err = _ctl(capsys, daemon, "drone", "land")
    # A landing is prepared apart from the live planner (in the preflight worker), from the settings' own flight
    # (down 400 mm at 100 mm/s), not from the last flight's flags; the estimate is from where the drone hovers.
    assert code == 0 and "loaded land: about 5 s" in out, out + err
    landed = _wait(capsys, daemon, lambda s: s["state"] == "idle")
    assert landed["planner"]["stage_name"] == "landed" and _axis(landed, "z") == 0.0


# ----- the plot on its own ----------------------------------------------------------------------------------


def _scan() -> dict[str, Any]:
    angles = np.radians(np.arange(0, 360, 3.0))
    hit = np.cos(angles) > 0.5
    reach = np.where(hit, 3000.0 / np.maximum(np.cos(angles), 1e-9), 7000.0)
    points = np.stack([reach * np.cos(angles), reach * np.sin(angles), np.zeros_like(angles)], axis=1)
    return {"origin_mm": [0.0, 0.0, 0.0], "range_mm": 7000.0, "object_names": ["wall"],
            "beams": {"angle_rad": angles.tolist(), "range_mm": reach.tolist(), "hit": hit.tolist(),
                      "point_mm": points.tolist(), "object": np.where(hit, 0, -1).tolist(),
                      "t_s": angles.tolist()}}


def test_the_plot_has_red_beams_and_green_hits(tmp_path: Path) -> None:
    from matplotlib.image import imread

    assert plot_scan(_scan(), tmp_path / "scan.png") == (120, int(np.sum(np.cos(np.radians(np.arange(0, 360, 3.0)))
                                                                        > 0.5)))
    pixels = imread(tmp_path / "scan.png")[..., :3]
    red = (pixels[..., 0] > 0.6) & (pixels[..., 1] < 0.3) & (pixels[..., 2] < 0.3)
    green = (pixels[..., 1] > 0.6) & (pixels[..., 0] < 0.3) & (pixels[..., 2] < 0.3)
    assert red.sum() > 1000 and green.sum() > 100
    # The hits lie on the line x = 3 m, right of the centre: green only in the right half of the plot.
    columns = np.flatnonzero(green.any(axis=0))
    assert columns.min() > pixels.shape[1] // 2


def test_without_matplotlib_the_plot_says_how_to_get_it(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "matplotlib.figure", None)
    with pytest.raises(PlotUnavailable, match=r"needs matplotlib: pip install 'tether\[plot\]'"):
        plot_scan(_scan(), tmp_path / "scan.png")
    assert not (tmp_path / "scan.png").exists()


@pytest.mark.parametrize(("edit", "expected"), [
    (('head_axis = "head"', 'head_axis = "turret"'), "planner.options: no axis named 'turret'"),
    (('path = "examples/scenes/cube.stl"', 'path = "examples/scenes/missing.stl"'),
     "planner.options.scene.7.mesh: Value error, examples/scenes/missing.stl: cannot read"),
])
def test_tetherd_refuses_a_lidar_it_cannot_run_with_exit_2(tmp_path: Path, edit: tuple[str, str],
                                                           expected: str) -> None:
    config = tmp_path / "lidar.toml"
    text = (EXAMPLES / "lidar.toml").read_text()
    assert edit[0] in text
    config.write_text(text.replace(*edit))
    sock = os.path.join(tempfile.mkdtemp(prefix="tl", dir="/tmp"), "t.sock")
    done = subprocess.run([sys.executable, "-m", "tether.daemon.main", "--config", str(config), "--socket", sock],
                          capture_output=True, text=True, timeout=30, cwd=EXAMPLES.parent)
    assert done.returncode == 2, done.stderr
    assert str(config) in done.stderr and expected in done.stderr
