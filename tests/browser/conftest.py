"""Fixtures of the browser tests: tetherd on a simulated machine, tether-web beside it, headless Chromium."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.browser.harness import Web, browser, chromium, start_web
from tests.e2e_util import REPO, Daemon, DaemonFactory, allowing_programs
from tether.web.app import THREE


def _missing() -> str | None:
    if chromium() is None:
        return "browser tests skipped: no Chromium on this machine (Debian: apt-get install chromium)"
    try:
        import playwright  # noqa: F401
    except ImportError:
        return "browser tests skipped: playwright is not installed (pip install '.[browser]')"
    if not (THREE / "build" / "three.module.js").is_file():
        return "browser tests skipped: three.js is not installed (`make web`, needs Node.js and npm)"
    return None


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    why = _missing()
    if why is not None:
        for item in items:
            if "tests/browser" in str(item.path):
                item.add_marker(pytest.mark.skip(reason=why))


@pytest.fixture(scope="module")
def chrome() -> Iterator[Any]:
    with browser() as chrome:
        yield chrome


@pytest.fixture(scope="module")
def machine(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Daemon, Web]]:
    """tetherd on the module's ``SETTINGS`` (an examples/ file) and tether-web with a control token."""
    folder = tmp_path_factory.mktemp("web")
    settings = REPO / "examples" / request.module.SETTINGS
    factory = DaemonFactory(folder)
    daemon = factory.start(config_text=allowing_programs(settings.read_text(encoding="utf-8"), folder,
                                                         REPO / "examples"))
    if request.module.SETTINGS == "printer9.toml":
        subprocess.run([sys.executable, str(REPO / "examples" / "vase.py"), str(folder / "vase.gcode")],
                       check=True, capture_output=True)
    web = start_web(daemon.socket_path, folder)
    yield daemon, web
    web.stop()
    problems = factory.close()
    if problems:
        pytest.fail("\n".join(problems), pytrace=False)


@pytest.fixture
def page(chrome: Any, machine: tuple[Daemon, Web]) -> Iterator[Any]:
    """A control page (it presents the token), sized as the README's screenshots."""
    context = chrome.new_context(viewport={"width": 1200, "height": 750})
    page = context.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(machine[1].url)
    page.wait_for_function("document.body.dataset.view === 'ready' && window.tether.frames.received > 0")
    yield page
    context.close()
    assert not errors, f"the page raised: {errors}"


def folder_of(machine: tuple[Daemon, Web]) -> Path:
    return Path(machine[0].settings_path).parent.parent
