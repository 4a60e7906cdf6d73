"""The page against tetherd --sim on the 9-cable printer: the 3D view renders and moves, the panel agrees with
`tetherctl status --json`, the buttons drive the state machine, and a page without the token has no control."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from tests.browser.conftest import folder_of
from tests.browser.harness import Web, canvas_pixels, changed_share, drawn_share
from tests.e2e_util import Daemon, rpc_sync

SETTINGS = "printer9.toml"
pytestmark = pytest.mark.slow


def status(daemon: Daemon) -> dict[str, Any]:
    result: dict[str, Any] = rpc_sync(daemon.socket_path, "status")["result"]
    return result


def tetherctl_status(daemon: Daemon) -> dict[str, Any]:
    out = subprocess.run([str(Path(sys.executable).parent / "tetherctl"), "--socket", daemon.socket_path, "status",
                          "--json"], check=True, capture_output=True, text=True, timeout=20).stdout
    result: dict[str, Any] = json.loads(out)
    return result


def until(check: Callable[[], Any], what: str, timeout: float = 8.0) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if value := check():
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def wait_state(daemon: Daemon, state: str, timeout: float = 8.0) -> dict[str, Any]:
    return until(lambda: (s := status(daemon))["state"] == state and s, f"state {state}", timeout)


def settled(daemon: Daemon) -> dict[str, Any]:
    """Status once progress has stopped changing (after a pause has decelerated to rest)."""
    last: list[float] = []

    def same() -> dict[str, Any] | None:
        s = tetherctl_status(daemon)
        last.append(s["job"]["progress"])
        return s if len(last) > 1 and last[-1] == last[-2] else None

    return until(same, "the job to come to rest", timeout=15.0)


def panel(page: Any, field: str) -> str:
    text: str = page.text_content(f"#{field}")
    return text


def test_view_renders_and_moves_and_the_buttons_drive_the_job(page: Any, machine: tuple[Daemon, Web]) -> None:
    daemon, _ = machine
    rpc_sync(daemon.socket_path, "load", {"path": str(folder_of(machine) / "vase.gcode")}, timeout=20.0)
    page.wait_for_function("document.getElementById('state').textContent === 'ready'")
    still = canvas_pixels(page)
    assert drawn_share(still) > 0.002, "the canvas shows nothing but background"

    page.click("button[data-event=start]")
    wait_state(daemon, "running")
    until(lambda: status(daemon)["job"]["progress"] > 0.02, "the print to get under way", timeout=20.0)
    first = canvas_pixels(page)
    time.sleep(1.5)
    second = canvas_pixels(page)
    assert drawn_share(first) > 0.002 and drawn_share(second) > 0.002
    assert changed_share(first, second) > 0.0005, "the view did not change while the effector moved"

    page.click("button[data-event=pause]")
    wait_state(daemon, "paused")
    s = settled(daemon)
    expected = f"{s['job']['progress'] * 100:.1f} %"
    page.wait_for_function(f"document.getElementById('progress').textContent === {json.dumps(expected)}")
    assert panel(page, "state") == "paused"
    assert panel(page, "speed") == f"{s['job']['speed_factor']:.2f}"
    assert panel(page, "job") == s["job"]["name"]

    page.fill("#speed-input", "1.5")
    page.click("#speed-set")
    until(lambda: status(daemon)["job"]["speed_factor"] == 1.5, "speed factor 1.5")
    page.wait_for_function("document.getElementById('speed').textContent === '1.50'")

    page.select_option("#trim-cable", "cable3")
    page.fill("#trim-mm", "2")
    page.click("#trim-add")
    until(lambda: status(daemon)["planner"]["trims_mm"]["cable3"] == 2.0, "the trim on cable3")
    page.wait_for_function("document.getElementById('trim-cable3').textContent === '2.00 mm'")
    assert tetherctl_status(daemon)["planner"]["trims_mm"]["cable3"] == 2.0

    page.click("button[data-event=reverse]")
    wait_state(daemon, "reversing")
    page.click("button[data-event=resume]")
    wait_state(daemon, "running")
    page.click("#estop")
    s = wait_state(daemon, "estop")
    assert s["reason"] == "e-stop from the web panel"
    page.wait_for_function("document.getElementById('faults').textContent.startsWith('estop')")
    until(lambda: all(abs(a["velocity"]) < 1e-9 for a in status(daemon)["axes"]), "the axes at rest")
    page.click("button[data-event=clear]")
    wait_state(daemon, "ready")  # the job survives the e-stop
    page.click("button[data-event=stop]")
    wait_state(daemon, "idle")
    page.wait_for_function("document.getElementById('state').textContent === 'idle'")


def test_a_page_without_the_token_cannot_drive_the_machine(chrome: Any, machine: tuple[Daemon, Web]) -> None:
    daemon, web = machine
    context = chrome.new_context()
    try:
        page = context.new_page()
        page.goto(web.base)
        page.wait_for_function("window.tether.frames.received > 0 && window.tether.level() === 'read'")
        assert page.is_hidden("#controls")
        before = status(daemon)["state"]
        error = page.evaluate("window.tether.call('estop', {}).then(() => null, (e) => [e.code, e.message])")
        assert error is not None and error[0] == -32005 and "read-only" in error[1]
        assert status(daemon)["state"] == before
        # Read methods still work for it.
        reply = page.evaluate("window.tether.call('ping', {})")
        assert reply["monotonic_s"] > 0
    finally:
        context.close()
