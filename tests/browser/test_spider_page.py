"""The page against tetherd --sim on the spider: the legs are drawn joint by joint and move when the walk
buttons make the robot walk."""

from __future__ import annotations

import time
from typing import Any

import pytest

from tests.browser.harness import Web, canvas_pixels, changed_share, drawn_share
from tests.browser.test_printer_page import status, until, wait_state
from tests.e2e_util import REPO, Daemon, rpc_sync

SETTINGS = "spider.toml"
pytestmark = pytest.mark.slow


def test_walk_buttons_walk_the_spider_and_the_legs_move(page: Any, machine: tuple[Daemon, Web]) -> None:
    daemon, _ = machine
    page.wait_for_function("window.tether.lastStatus && !document.getElementById('walk-row').hidden")
    rpc_sync(daemon.socket_path, "load", {"path": str(REPO / "examples" / "spider-live.toml")}, timeout=20.0)
    page.click("button[data-event=start]")
    wait_state(daemon, "running")
    until(lambda: status(daemon)["planner"].get("live"), "the live job to begin")
    # Stand up through the page's own call (the panel has no pose buttons; the bridge forwards any method).
    assert page.evaluate("window.tether.call('pose', {name: 'stand'}).then((r) => r.name)") == "stand"
    until(lambda: status(daemon)["planner"].get("pose") == "stand", "the stand pose")
    time.sleep(3.0)  # the body rises to its standing height
    standing = canvas_pixels(page)
    assert drawn_share(standing) > 0.002, "the canvas shows nothing but background"

    page.click("button[data-walk=forward]")
    until(lambda: status(daemon)["planner"]["command"][0] > 0.0, "a forward walk command")
    time.sleep(2.5)
    walking = canvas_pixels(page)
    assert changed_share(standing, walking) > 0.0005, "the legs did not move on the page while walking"
    swinging = page.evaluate("window.tether.view.objects.get('feet').children"
                             ".map((m) => m.material.color.getHexString())")
    assert len(swinging) == 4

    page.click("button[data-walk=stop]")
    until(lambda: status(daemon)["planner"]["command"] == [0.0, 0.0, 0.0], "the walk to stop")
    page.click("button[data-event=stop]")
    wait_state(daemon, "idle", timeout=20.0)  # the feet settle to stand first
    page.wait_for_function("document.getElementById('state').textContent === 'idle'")
