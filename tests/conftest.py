"""Fixtures that run tetherd as a subprocess (for the end-to-end tests in test_e2e.py).

``tetherd`` is a factory: ``tetherd()`` starts a daemon on printer9 (simulated) with its settings copied into the
test's own folder and its socket beside it, waits until it answers ``status`` and stops it at teardown (SIGTERM,
then SIGKILL on timeout). ``shared_tetherd`` is one daemon for the whole module, for tests that leave it as they
found it. A failing test's report carries the stderr (the log) of every daemon it used.
"""

from __future__ import annotations

from collections.abc import Generator, Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.e2e_util import Daemon, DaemonFactory, StartDaemon

DAEMONS = pytest.StashKey[list[Daemon]]()


@pytest.fixture(autouse=True)
def _private_state(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A service run in-process keeps its job journal in the test's folder, never in the user's state folder
    (where a later test, or the user's own tetherd, would take it for an interrupted job)."""
    monkeypatch.setenv("STATE_DIRECTORY", str(tmp_path / "state"))


def _register(node: pytest.Item | pytest.Collector, daemon: Daemon) -> None:
    node.stash.setdefault(DAEMONS, []).append(daemon)


@pytest.fixture
def tetherd(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[StartDaemon]:
    # The socket lives beside the settings file, or in a short /tmp folder when that path is too long for sun_path.
    factory = DaemonFactory(tmp_path, on_start=lambda d: _register(request.node, d))

    def start(**kwargs: Any) -> Daemon:
        return factory.start(**kwargs)

    yield start
    problems = factory.close()
    if problems:
        pytest.fail("\n".join(problems), pytrace=False)


@pytest.fixture(scope="module")
def _module_tetherd(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Daemon]:
    factory = DaemonFactory(tmp_path_factory.mktemp("shared"))
    daemon = factory.start()
    yield daemon
    problems = factory.close()
    if problems:
        pytest.fail("\n".join(problems), pytrace=False)


@pytest.fixture
def shared_tetherd(request: pytest.FixtureRequest, _module_tetherd: Daemon) -> Daemon:
    _register(request.node, _module_tetherd)
    if not _module_tetherd.alive():
        pytest.fail(f"the shared tetherd died earlier (code {_module_tetherd.proc.returncode}):\n"
                    f"{_module_tetherd.stderr_tail()}", pytrace=False)
    return _module_tetherd


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]) -> Generator[None, Any, Any]:
    report = yield
    if report.failed:
        for daemon in item.stash.get(DAEMONS, []):
            report.sections.append((f"tetherd stderr ({daemon.socket_path}, pid {daemon.pid})",
                                    daemon.stderr_tail()))
    return report
