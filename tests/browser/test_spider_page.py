"""The page against tetherd --sim on the spider, driven by clicks alone: load the live script from the program
list, start, stand, walk at the speed and yaw rate typed in, stop; every control disabled while the state forbids
it; the spider drawn in the world, its body crossing the floor grid as it walks."""

from __future__ import annotations

from typing import Any

import pytest

from tests.browser.harness import Web, canvas_pixels, changed_share, drawn_share
from tests.browser.test_printer_page import status, until, wait_state
from tests.e2e_util import REPO, Daemon

SETTINGS = "spider.toml"
pytestmark = pytest.mark.slow
#: The centre of the drawn body outline (the leg mounts), world frame, mm.
BODY_CENTRE_JS = """(() => {
  const a = window.tether.view.objects.get('body').geometry.attributes.instanceStart;
  let x = 0, y = 0;
  for (let i = 0; i < a.count; i++) { x += a.getX(i); y += a.getY(i); }
  return [1000 * x / a.count, 1000 * y / a.count];
})()"""


def button(page: Any, control: str) -> Any:
    return page.locator(f"button[data-control='{control}']")


def disabled_because(page: Any, control: str, why: str) -> None:
    """The control is disabled and its tooltip says why (waits for the frame that says so)."""
    page.wait_for_function(f"(() => {{ const b = document.querySelector(\"button[data-control='{control}']\"); "
                           f"return b.disabled && b.title.includes({why!r}); }})()")


def enabled(page: Any, control: str) -> None:
    page.wait_for_function(f"!document.querySelector(\"button[data-control='{control}']\").disabled")


def body_centre(page: Any) -> tuple[float, float]:
    x, y = page.evaluate(BODY_CENTRE_JS)
    return float(x), float(y)


def test_the_panel_alone_loads_stands_walks_and_stops_the_spider(page: Any, machine: tuple[Daemon, Web]) -> None:
    daemon, _ = machine
    # Idle: nothing but load is possible, and each button says why not.
    disabled_because(page, "walk:forward", "no gait job")
    disabled_because(page, "pose:stand", "no gait job")
    disabled_because(page, "start", "not allowed while idle")
    live = str(REPO / "examples" / "spider-live.toml")
    page.wait_for_function(f"[...document.querySelectorAll('#program option')].some((o) => o.value === {live!r})")
    page.select_option("#program", live)
    page.click("#load")
    wait_state(daemon, "ready")
    disabled_because(page, "walk:forward", "start it first")
    page.click("button[data-control=start]")
    wait_state(daemon, "running")
    # Live, but resting: walking needs the stand pose first.
    disabled_because(page, "walk:forward", "stand pose")
    disabled_because(page, "move", "stand pose")
    enabled(page, "walk:stop")
    page.click("button[data-control='pose:stand']")
    until(lambda: status(daemon)["planner"].get("pose") == "stand", "the stand pose")
    until(lambda: status(daemon)["planner"]["height_mm"] > 89.0, "the body risen to its standing height", 15.0)
    enabled(page, "walk:forward")
    standing = canvas_pixels(page)
    assert drawn_share(standing) > 0.002, "the canvas shows nothing but background"
    start = body_centre(page)
    grid = page.evaluate("window.tether.view.grid.position.toArray()")

    page.fill("#field-walk-speed_mm_s", "20")
    page.click("button[data-control='walk:forward']")
    until(lambda: status(daemon)["planner"]["command"] == [20.0, 0.0, 0.0], "a 20 mm/s forward walk")
    disabled_because(page, "pose:sit", "walking")
    disabled_because(page, "reach", "walking")
    # The body crosses the grid: its drawn world position moves on by more than a cell (50 mm) while the grid
    # stays where it is.
    until(lambda: body_centre(page)[0] - start[0] > 80.0, "the drawn body to walk 80 mm forward", 25.0)
    assert abs(body_centre(page)[1] - start[1]) < 30.0  # the creep sways over its support feet; this is no turn
    assert page.evaluate("window.tether.view.grid.position.toArray()") == grid
    assert changed_share(standing, canvas_pixels(page)) > 0.0005, "the canvas did not change while walking"
    assert page.text_content("#readout-position").startswith("x ")

    page.fill("#field-walk-yaw_rate_rad_s", "0.06")
    page.click("button[data-control='walk:turn-left']")
    until(lambda: status(daemon)["planner"]["command"] == [0.0, 0.0, 0.06], "a 0.06 rad/s turn")
    page.click("button[data-control='walk:stop']")
    until(lambda: status(daemon)["planner"]["command"] == [0.0, 0.0, 0.0], "the walk to stop")
    page.click("button[data-control=stop]")
    wait_state(daemon, "idle", timeout=30.0)  # the feet settle to stand first
    disabled_because(page, "walk:forward", "no gait job")
    disabled_because(page, "stop", "not allowed while idle")
    assert page.get_attribute("#message", "class") != "down", page.text_content("#message")  # no call refused
