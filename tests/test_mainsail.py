"""Mainsail (an unmodified production build) in headless Chromium, against the real Moonraker on tetherd --sim.

The build is test material, not part of tether: ``../shared/clients/mainsail`` or the folder named by
``TETHER_MAINSAIL``. Served by a static file server on loopback, with its ``config.json`` pointing at this
Moonraker; the test is skipped, naming what is missing, when the build, Chromium or playwright is not there.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.browser.harness import browser, chromium
from tests.moonraker_util import Sandbox, serve_client
from tests.shared import SHARED

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]


def mainsail_build() -> Path:
    return Path(os.environ.get("TETHER_MAINSAIL") or SHARED / "clients" / "mainsail")


def _missing() -> str | None:
    if not (mainsail_build() / "index.html").is_file():
        return (f"no Mainsail build at {mainsail_build()} (set TETHER_MAINSAIL to a folder holding a production "
                "build's index.html)")
    if chromium() is None:
        return "no Chromium on this machine (Debian: apt-get install chromium)"
    try:
        import playwright  # noqa: F401
    except ImportError:
        return "playwright is not installed (pip install '.[browser]')"
    return None


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Sandbox, str]]:
    why = _missing()
    if why is not None:
        pytest.skip(f"Mainsail test skipped: {why}")
    box = Sandbox.create(tmp_path_factory.mktemp("mainsail"))
    try:
        box.start_tetherd()
        box.start_moonraker()
        url, server = serve_client(mainsail_build(), box.port)
        yield box, url
        server.shutdown()
    finally:
        box.close()


def test_mainsail_loads_and_connects_through_moonraker(served: tuple[Sandbox, str], tmp_path: Path) -> None:
    box, url = served
    with browser() as chrome:
        page = chrome.new_page(viewport={"width": 1280, "height": 800})
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(url)
        box.wait("Mainsail's WebSocket", lambda: box.get("/server/info")["websocket_count"], lambda n: n >= 1,
                 timeout=30)
        # The dashboard shows the toolhead's x from tether's status (printer9 at home: 125 in the G-code frame).
        page.wait_for_function("document.body.innerText.includes('125.00')", timeout=30_000)
        # A jog typed into Mainsail's console moves tether's effector, and the dashboard follows.
        console = page.locator("textarea").first
        for line in ("G91", "G1 X10 F3000", "G90"):
            console.fill(line)
            console.press("Enter")
            page.wait_for_timeout(300)
        page.wait_for_function("document.body.innerText.includes('135.00')", timeout=30_000)
        assert box.query(toolhead="position")["toolhead"]["position"][0] == pytest.approx(135.0, abs=0.05)
        page.screenshot(path=str(tmp_path / "mainsail.png"))
        assert not errors, f"Mainsail raised: {errors}"
