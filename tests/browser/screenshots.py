"""The README's screenshots, taken by the browser harness: ``python -m tests.browser.screenshots docs/``.

tetherd --sim runs the printer through part of the spiral vase, and the spider standing and walking; each page
is captured with its panel once the machine has moved for a while.
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from tests.browser.harness import browser, start_web
from tests.e2e_util import REPO, DaemonFactory, allowing_programs, rpc_sync


def call(socket_path: str, method: str, params: dict[str, Any] | None = None) -> None:
    reply = rpc_sync(socket_path, method, params, timeout=30.0)
    if "error" in reply:
        raise SystemExit(f"{method}: {reply['error']['message']}")


def shoot(folder: Path, out: Path) -> None:
    factory = DaemonFactory(folder)
    subprocess.run([sys.executable, str(REPO / "examples" / "vase.py"), str(folder / "vase.gcode"),
                    "--radius-mm", "60", "--height-mm", "12"], check=True, capture_output=True)
    printer = factory.start(config_text=allowing_programs((REPO / "examples" / "printer9.toml").read_text(), folder))
    spider = factory.start(config_text=allowing_programs((REPO / "examples" / "spider.toml").read_text(),
                                                         REPO / "examples"))
    webs = [start_web(printer.socket_path, folder / "p"), start_web(spider.socket_path, folder / "s")]
    try:
        call(printer.socket_path, "load", {"path": str(folder / "vase.gcode")})
        call(printer.socket_path, "set", {"path": "speed_factor", "value": 3.0})
        call(printer.socket_path, "start")
        call(spider.socket_path, "load", {"path": str(REPO / "examples" / "spider-live.toml")})
        call(spider.socket_path, "start")
        while not rpc_sync(spider.socket_path, "status")["result"]["planner"].get("live"):
            time.sleep(0.05)  # the live job begins at a tick
        call(spider.socket_path, "pose", {"name": "stand"})
        time.sleep(6.0)
        call(spider.socket_path, "walk", {"direction": "forward"})
        time.sleep(20.0)
        with browser() as chrome:
            for web, name in zip(webs, ("web-printer9.png", "web-spider.png"), strict=True):
                page = chrome.new_page(viewport={"width": 1200, "height": 750})
                page.goto(web.url)
                page.wait_for_function("document.body.dataset.view === 'ready' && window.tether.frames.received > 5")
                time.sleep(1.0)
                page.screenshot(path=str(out / name))
                print(f"wrote {out / name}")
    finally:
        for web in webs:
            web.stop()
        factory.close()


if __name__ == "__main__":
    target = Path(sys.argv[1] if len(sys.argv) > 1 else "docs")
    target.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="tw") as tmp:
        for sub in ("p", "s"):
            (Path(tmp) / sub).mkdir()
        shoot(Path(tmp), target.resolve())
