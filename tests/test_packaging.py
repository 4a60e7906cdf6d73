"""The distribution as a user installs it: a wheel in a fresh venv, not the editable checkout."""

from __future__ import annotations

import subprocess
import sys
import venv
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_wheel_installs_into_a_fresh_venv(tmp_path: Path) -> None:
    dist = tmp_path / "dist"
    subprocess.run([sys.executable, "-m", "build", "--wheel", "--no-isolation", "--outdir", str(dist), str(ROOT)],
                   check=True, capture_output=True, cwd=tmp_path)
    (wheel,) = dist.glob("tether-*.whl")
    top_level = {name.split("/")[0] for name in zipfile.ZipFile(wheel).namelist()}
    assert {t for t in top_level if not t.endswith(".dist-info")} == {"tether"}  # no generic names in site-packages

    env_dir = tmp_path / "venv"
    venv.create(env_dir, with_pip=True)
    python = env_dir / "bin" / "python"
    subprocess.run([str(python), "-m", "pip", "install", "--quiet", str(wheel)], check=True, capture_output=True)
    help_text = subprocess.run([str(env_dir / "bin" / "tetherctl"), "--help"], check=True, capture_output=True,
                               text=True, cwd=tmp_path).stdout
    assert "tetherctl" in help_text and "status" in help_text
    subprocess.run([str(python), "-c", "import tether.daemon, tether.protocol, tether.planners"], check=True,
                   cwd=tmp_path)
    daemon_help = subprocess.run([str(env_dir / "bin" / "tetherd"), "--help"], check=True, capture_output=True,
                                 text=True, cwd=tmp_path).stdout
    assert "--sim" in daemon_help
    # The entry points that find planners and transports survive packaging.
    found = subprocess.run([str(python), "-c", "from tether.daemon.plugins import planner_class, transport_class;"
                            "print(planner_class('sweep').__name__, transport_class('sim').__name__)"],
                           check=True, capture_output=True, text=True, cwd=tmp_path).stdout
    assert found.split() == ["SweepPlanner", "SimTransport"]
