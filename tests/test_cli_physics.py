"""``tetherctl sim report``: the physics scenarios offline and the servo sizing, as a user runs it."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "spider-physics.toml"


def tetherctl(*args: str) -> subprocess.CompletedProcess[str]:
    """The installed command, as a user runs it."""
    return subprocess.run([str(Path(sys.executable).with_name("tetherctl")), *args], capture_output=True,
                          text=True, timeout=120, check=False)


def test_the_report_sizes_the_servos_and_writes_a_plot(tmp_path: Path) -> None:
    plot = tmp_path / "sizing.png"
    done = tetherctl("sim", "report", "--config", str(EXAMPLE), "--distance-mm", "60", "--plot", str(plot), "--json")
    assert done.returncode == 0, done.stderr
    report = json.loads(done.stdout)
    names = [s["name"] for s in report["scenarios"]]
    assert names[0] == "stand"
    assert {n.split()[0] for n in names} == {"stand", "creep", "trot", "turn"}
    assert not any(s["fell"] for s in report["scenarios"])
    joints = {j["joint"]: j for j in report["joints"]}
    assert set(joints) == {"coxa", "femur", "tibia"}
    for j in joints.values():
        assert 0.0 < j["rms_N_m"] <= j["peak_N_m"] <= 1.0 and j["stall_N_m"] == 2.0 * j["peak_N_m"]
    # The femurs carry the body: they work hardest, as in the thesis's own servo choice.
    assert joints["femur"]["rms_N_m"] > joints["coxa"]["rms_N_m"]
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_settings_without_physics_are_refused_naming_what_is_missing() -> None:
    spider = EXAMPLE.with_name("spider.toml")  # the gait planner on the stand-in sim transport
    done = tetherctl("sim", "report", "--config", str(spider))
    assert done.returncode == 1
    assert "transports: no servo_serial transport has a physics table" in done.stderr
