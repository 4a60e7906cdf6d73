"""tetherd's command line: a bad settings file is refused at start with the file, field and reason."""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest


@pytest.mark.parametrize(("text", "expected"), [
    ("[loop]\nrate_hz = 5000\n", "loop.rate_hz"),
    ("[loop\n", "not valid TOML"),
])
def test_invalid_settings_at_start_exit_2_naming_file_and_field(tmp_path: Path, text: str, expected: str) -> None:
    config = tmp_path / "bad.toml"
    config.write_text(text)
    sock = os.path.join(tempfile.mkdtemp(prefix="tc", dir="/tmp"), "t.sock")
    done = subprocess.run([sys.executable, "-m", "tether.daemon.main", "--config", str(config), "--socket", sock],
                          capture_output=True, text=True, timeout=30)
    assert done.returncode == 2
    assert str(config) in done.stderr and expected in done.stderr
    assert not os.path.exists(sock)  # nothing was served


def test_missing_settings_file_is_named(tmp_path: Path) -> None:
    done = subprocess.run([sys.executable, "-m", "tether.daemon.main", "--config", str(tmp_path / "none.toml")],
                          capture_output=True, text=True, timeout=30)
    assert done.returncode == 2
    assert "none.toml" in done.stderr and "cannot read" in done.stderr
