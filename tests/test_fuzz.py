"""The fuzz run, small (make fuzz runs 100k frames): a running job and the loop's timing survive hypothesis
requests and random byte streams on the socket, and every complete frame gets exactly one reply."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.fuzz.run import run_fuzz

pytestmark = pytest.mark.slow

FRAMES = 800  # make fuzz sends 100,000


def test_the_daemon_the_job_and_the_loop_survive_fuzzing(tmp_path: Path) -> None:
    report = run_fuzz(tmp_path, FRAMES, seed_value=7)
    assert report.problems == [], "\n".join(report.lines())
    assert report.frames >= FRAMES
    assert report.jobs >= 2  # one with the fuzzer sending, one baseline at least
    # The fuzz reached the methods, not only the parser: some calls succeeded, some params were refused.
    assert report.replies.get("ok", 0) > 0 and report.replies.get("invalid_params", 0) > 0
    assert report.replies.get("parse_error", 0) > 0 and report.replies.get("invalid_request", 0) > 0
