"""The page against tetherd --sim on the 9-cable printer: the 3D view renders and moves, the panel agrees with
`tetherctl status --json`, the buttons drive the state machine, and a page without the token has no control."""

from __future__ import annotations

import io
import json
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image

from tests.browser.conftest import folder_of
from tests.browser.harness import Web, canvas_pixels, changed_share, drawn_share
from tests.e2e_util import REPO, Daemon, rpc_sync
from tether.daemon.settings import load_settings
from tether.planners.gcode.options import GcodeOptions
from tether.planners.gcode.tension import TensionCheck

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
    vase = str(folder_of(machine) / "vase.gcode")
    page.wait_for_function(f"[...document.querySelectorAll('#program option')].some((o) => o.value === {vase!r})")
    page.select_option("#program", vase)  # listed from the program folders tetherd allows
    page.click("#load")
    page.wait_for_function("document.getElementById('state').textContent === 'ready'", timeout=20000)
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

    page.select_option("#field-trim-cable", "cable3")
    page.fill("#field-trim-mm", "2")
    page.click("button[data-control=trim]")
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


def test_disabled_buttons_look_disabled_and_say_why(page: Any, machine: tuple[Daemon, Web]) -> None:
    daemon, _ = machine
    wait_state(daemon, "idle")
    page.wait_for_function("document.querySelector('button[data-control=start]').disabled")
    look = """(b) => { const s = getComputedStyle(b);
                       return [s.color, s.backgroundColor, s.borderStyle, s.textDecorationLine, s.cursor]; }"""
    off = page.eval_on_selector("button[data-control=start]", look)
    on = page.eval_on_selector("button[data-control=load]", look)
    assert all(a != b for a, b in zip(off, on, strict=True)), (off, on)  # colour, fill, border, strike, cursor
    assert off[3] == "line-through" and off[4] == "not-allowed"
    assert "not allowed while idle" in page.get_attribute("button[data-control=start]", "title")
    # And on the screen: the disabled button's label is much fainter than an enabled one's.
    assert ink(page, "button[data-control=start]") < 0.6 * ink(page, "button[data-control=load]")


def ink(page: Any, selector: str) -> float:
    """How far a button's pixels are, on average, from the panel's background."""
    pixels = np.asarray(Image.open(io.BytesIO(page.locator(selector).screenshot())).convert("RGB"), dtype=float)
    return float(np.mean(np.abs(pixels - np.array([0x1f, 0x22, 0x29]))))


def test_a_long_reply_wraps_inside_the_panel(page: Any, machine: tuple[Daemon, Web]) -> None:
    page.select_option("#program", ":other")
    missing = "/" + "/".join(["a-folder-with-a-long-name"] * 16) + "/job.gcode"
    page.fill("#program-path", missing)
    page.click("#load")
    page.wait_for_function("document.getElementById('message').textContent.includes('outside the program folders')")
    message, panel = page.locator("#message").bounding_box(), page.locator("#panel").bounding_box()
    assert message["height"] > 40.0  # it took several lines
    assert message["x"] >= panel["x"] and message["x"] + message["width"] <= panel["x"] + panel["width"] + 0.5
    widths = page.evaluate("['message', 'panel'].map((id) => { const e = document.getElementById(id); "
                           "return [e.scrollWidth, e.clientWidth]; })")
    assert all(scroll <= client for scroll, client in widths), widths  # nothing sticks out sideways


def test_a_cable_at_its_tension_limit_is_drawn_red(page: Any, machine: tuple[Daemon, Web]) -> None:
    daemon, _ = machine
    wait_state(daemon, "idle")
    # The tensions that hold the effector at home; a limit below the largest puts that cable at the limit.
    options = load_settings(REPO / "examples" / SETTINGS).planner.options
    gcode = GcodeOptions.model_validate(options)
    held = TensionCheck(gcode.geometry(), gcode.tension()).lightest(np.array(gcode.home_mm)).tensions_n
    limit = round(float(gcode.tension_min_n + 0.8 * (held.max() - gcode.tension_min_n)), 1)
    try:
        reply = rpc_sync(daemon.socket_path, "set", {"path": "planner.options.tension_max_n", "value": limit},
                         timeout=20.0)
        assert "error" not in reply, reply
        page.wait_for_function("(document.getElementById('readout-tensions') || {}).textContent"
                               "?.includes('at the upper limit')", timeout=20000)
        at_limit = page.text_content("#readout-tensions").split("at the upper limit: ")[1].split(";")[0].split(", ")
        colors = page.evaluate("""(() => {
          const a = window.tether.view.objects.get('cables').geometry.attributes.instanceColorStart;
          return [...Array(a.count).keys()].map((i) => [a.getX(i), a.getY(i), a.getZ(i)]);
        })()""")
        cables = gcode.cables
        for cable, rgb in zip(cables, colors, strict=True):
            red = rgb[0] > 0.95 and rgb[1] < 0.2 and rgb[2] < 0.2
            assert red == (cable in at_limit), (cable, rgb, at_limit)
        assert at_limit and page.text_content("#legend-high") == f"{limit:g} N"
        # Red is on the screen too, where the cable is drawn.
        pixels = canvas_pixels(page).astype(int)
        reddish = (pixels[:, :, 0] > 200) & (pixels[:, :, 1] < 90) & (pixels[:, :, 2] < 90)
        assert reddish.sum() > 50, "no red cable on the canvas"
    finally:
        rpc_sync(daemon.socket_path, "set", {"path": "planner.options.tension_max_n",
                                             "value": gcode.tension_max_n}, timeout=20.0)
