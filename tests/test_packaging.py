"""The distribution as a user installs it: a wheel in a fresh venv, not the editable checkout."""

from __future__ import annotations

import subprocess
import sys
import sysconfig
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
    # The dependencies come from this venv (pip installing numpy, pydantic and the rest again is a minute of the
    # suite): a folder of links to its packages, tether's own left out, on the fresh venv's path. `pip check` then
    # holds the wheel's declared requirements against them.
    site = Path(sysconfig.get_paths()["purelib"])
    deps = tmp_path / "deps"
    deps.mkdir()
    for entry in site.iterdir():
        if not entry.name.startswith(("tether", "__editable__", "_tether")) and entry.suffix != ".pth":
            (deps / entry.name).symlink_to(entry)
    fresh_site = subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                                check=True, capture_output=True, text=True).stdout.strip()
    (Path(fresh_site) / "dependencies.pth").write_text(f"{deps}\n", encoding="utf-8")
    subprocess.run([str(python), "-m", "pip", "install", "--quiet", "--no-deps", "--no-index", str(wheel)],
                   check=True, capture_output=True)
    checked = subprocess.run([str(python), "-m", "pip", "check"], capture_output=True, text=True)
    assert checked.returncode == 0, checked.stdout + checked.stderr
    location = subprocess.run([str(python), "-c", "import tether; print(tether.__path__[0])"], check=True,
                              capture_output=True, text=True, cwd=tmp_path).stdout.strip()
    assert Path(location).is_relative_to(fresh_site)  # the wheel's copy, not the checkout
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
