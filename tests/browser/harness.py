"""tether-web and headless Chromium for the browser tests and the README's screenshots.

Chromium is Debian's (``/usr/bin/chromium``, or ``$CHROMIUM``), driven by playwright through ``executable_path``:
playwright's own browser download is never used. Without a GPU, WebGL comes from SwiftShader (ANGLE's software
renderer), which headless Chromium only enables when asked.
"""

from __future__ import annotations

import io
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]
READY_TIMEOUT_S = 15.0


def chromium() -> str | None:
    """The Chromium executable, or None when this machine has none."""
    return os.environ.get("CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")


@dataclass
class Web:
    proc: subprocess.Popen[bytes]
    url: str  # with the control token in the fragment when started with one
    log: Path

    @property
    def base(self) -> str:
        return self.url.split("#", 1)[0]

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(5.0)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def start_web(socket_path: str, folder: Path, *, control: bool = True) -> Web:
    """tether-web on a free port for the tetherd at ``socket_path``; returns once it serves."""
    url_file, log = folder / "url", folder / "tether-web.log"
    url_file.unlink(missing_ok=True)
    command = [sys.executable, "-m", "tether.web.main", "--socket", socket_path, "--port", "0",
               "--url-file", str(url_file)]
    if control:
        command += ["--control-token-file", str(folder / "token"), "--make-token"]
    with log.open("wb") as out:
        proc = subprocess.Popen(command, stdin=subprocess.DEVNULL, stdout=out, stderr=out)
    deadline = time.monotonic() + READY_TIMEOUT_S
    while not url_file.exists() or not url_file.read_text().strip():
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            raise RuntimeError(f"tether-web did not start:\n{log.read_text(errors='replace')}")
        time.sleep(0.05)
    return Web(proc, url_file.read_text().strip(), log)


@contextmanager
def browser() -> Iterator[Any]:
    from playwright.sync_api import sync_playwright

    executable = chromium()
    assert executable is not None
    with sync_playwright() as p:
        chrome = p.chromium.launch(executable_path=executable, args=CHROMIUM_FLAGS)
        try:
            yield chrome
        finally:
            chrome.close()


def canvas_pixels(page: Any) -> np.ndarray:
    """The 3D canvas as an (h, w, 3) uint8 array, from a screenshot of it."""
    from PIL import Image

    png = page.locator("#view canvas").screenshot()
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))


def drawn_share(pixels: np.ndarray) -> float:
    """Share of the canvas that differs from its background colour (the most common pixel)."""
    flat = pixels.reshape(-1, 3)
    values, counts = np.unique(flat, axis=0, return_counts=True)
    background = values[np.argmax(counts)]
    return float(np.mean(np.any(np.abs(flat.astype(int) - background) > 8, axis=1)))


def changed_share(a: np.ndarray, b: np.ndarray) -> float:
    """Share of pixels that changed between two frames."""
    return float(np.mean(np.any(np.abs(a.astype(int) - b.astype(int)) > 8, axis=2)))
