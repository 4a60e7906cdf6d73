"""The front end's packaging: three.js pinned by the lockfile, installed by npm, never in the repository."""

from __future__ import annotations

import json
import subprocess

from tests.e2e_util import REPO

FRONTEND = REPO / "web" / "frontend"


def test_the_lockfile_pins_three_0_187_and_names_no_registry() -> None:
    lock = json.loads((FRONTEND / "package-lock.json").read_text(encoding="utf-8"))
    three = lock["packages"]["node_modules/three"]
    assert three["version"].startswith("0.187.") and three["integrity"].startswith("sha512-")
    assert all("resolved" not in entry for entry in lock["packages"].values())
    assert "omit-lockfile-registry-resolved=true" in (FRONTEND / ".npmrc").read_text(encoding="utf-8").split()


def test_no_part_of_three_is_committed() -> None:
    tracked = subprocess.run(["git", "ls-files", "web"], cwd=REPO, capture_output=True, text=True, check=True)
    assert tracked.returncode == 0 and "web/frontend/package.json" in tracked.stdout.split()
    assert not [f for f in tracked.stdout.split() if "node_modules" in f or f.endswith("three.module.js")]
    page = (FRONTEND / "index.html").read_text(encoding="utf-8")
    assert '"three": "/three/build/three.module.js"' in page  # served from the npm install
