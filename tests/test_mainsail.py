"""Mainsail (an unmodified production build) in headless Chromium, against the real Moonraker on tetherd --sim.

The build is test material, not part of tether: ``../shared/clients/mainsail`` or the folder named by
``TETHER_MAINSAIL``. Served by a static file server on loopback, with its ``config.json`` pointing at this
Moonraker; the test is skipped, naming what is missing, when the build, Chromium or playwright is not there.
"""

from __future__ import annotations

import functools
import http.server
import json
import os
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.browser.harness import browser, chromium
from tests.moonraker_util import Sandbox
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


class _Handler(http.server.SimpleHTTPRequestHandler):
    """The build as it is, but for config.json: this Moonraker's address."""

    moonraker_port = 0

    def do_GET(self) -> None:  # noqa: N802 (the standard library's name)
        if self.path.split("?")[0] == "/config.json":
            body = json.dumps({"hostname": "127.0.0.1", "port": self.moonraker_port, "path": None,
                               "instancesDB": "moonraker", "instances": []}).encode()
            self.send_response(200)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)
            return
        super().do_GET()

    def log_message(self, format: str, *args: Any) -> None:
        return


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Sandbox, str]]:
    why = _missing()
    if why is not None:
        pytest.skip(f"Mainsail test skipped: {why}")
    box = Sandbox.create(tmp_path_factory.mktemp("mainsail"))
    try:
        box.start_tetherd()
        box.start_moonraker()
        handler = type("Handler", (_Handler,), {"moonraker_port": box.port})
        server = http.server.ThreadingHTTPServer(("127.0.0.1", 0),
                                                 functools.partial(handler, directory=str(mainsail_build())))
        thread = threading.Thread(target=server.serve_forever, daemon=True)
        thread.start()
        yield box, f"http://127.0.0.1:{server.server_address[1]}/"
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
