"""sd_notify: what systemd would see, with a datagram socket standing in for it.

READY once the transports are up, STATUS with the state, WATCHDOG from the motion loop at WATCHDOG_USEC/2 and
never from a loop that does not tick, RELOADING with MONOTONIC_USEC then READY again on reload, STOPPING on stop.
"""

from __future__ import annotations

import asyncio
import itertools
import os
import signal
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.e2e_util import StartDaemon, long_program, rpc_sync, run, short_program, until
from tests.notify_util import FakeSystemd
from tether.daemon.notify import Notifier, Watchdog, watchdog_interval_ns
from tether.protocol.client import Client

WATCHDOG_USEC = 200_000  # pings every 100 ms
INTERVAL_S = WATCHDOG_USEC / 2e6


@pytest.fixture
def systemd(tmp_path: Path) -> Iterator[FakeSystemd]:
    fake = FakeSystemd.bind(tmp_path)
    yield fake
    fake.close()


# ----- the module on its own -----------------------------------------------------------------------------------


@pytest.mark.parametrize("abstract", [False, True], ids=["path", "abstract"])
def test_notifier_reaches_a_path_or_an_abstract_socket(tmp_path: Path, abstract: bool) -> None:
    fake = FakeSystemd.bind_abstract() if abstract else FakeSystemd.bind(tmp_path)
    notifier = Notifier({"NOTIFY_SOCKET": fake.path})
    try:
        notifier.ready("printer9: idle")
        notifier.reloading()
        notifier.stopping()
        fake.wait_for("STOPPING", since=0)  # all three may have arrived already
        got = [m.fields for m in fake.messages]
    finally:
        notifier.close()
        fake.close()
    assert got[0] == {"READY": "1", "STATUS": "printer9: idle"}
    assert got[1]["RELOADING"] == "1"
    # MONOTONIC_USEC is CLOCK_MONOTONIC, the clock systemd compares it with.
    assert abs(int(got[1]["MONOTONIC_USEC"]) - time.monotonic_ns() // 1000) < 5_000_000
    assert got[2] == {"STOPPING": "1"}


def test_without_notify_socket_nothing_is_sent_and_nothing_fails() -> None:
    notifier = Notifier({})
    assert not notifier.enabled
    assert notifier.send("READY=1") is False
    assert Watchdog(notifier, 1000).interval_ns is None


def test_a_vanished_systemd_never_raises(tmp_path: Path) -> None:
    notifier = Notifier({"NOTIFY_SOCKET": str(tmp_path / "gone.sock")})
    assert notifier.send("WATCHDOG=1") is False


def test_watchdog_interval_is_half_of_watchdog_usec_for_this_process_only() -> None:
    assert watchdog_interval_ns({"WATCHDOG_USEC": "200000"}) == 100_000_000
    assert watchdog_interval_ns({"WATCHDOG_USEC": "200000", "WATCHDOG_PID": str(os.getpid())}) == 100_000_000
    assert watchdog_interval_ns({"WATCHDOG_USEC": "200000", "WATCHDOG_PID": str(os.getpid() + 1)}) is None
    assert watchdog_interval_ns({"WATCHDOG_USEC": "0"}) is None
    assert watchdog_interval_ns({"WATCHDOG_USEC": "soon"}) is None
    assert watchdog_interval_ns({}) is None


def test_watchdog_pings_once_per_interval_however_often_it_ticks(systemd: FakeSystemd) -> None:
    notifier = Notifier({"NOTIFY_SOCKET": systemd.path})
    watchdog = Watchdog(notifier, 100_000_000)
    for tick in range(1000):  # 1 s of 1 kHz ticks
        watchdog.tick(tick * 1_000_000)
    notifier.close()
    time.sleep(0.2)
    assert len(systemd.messages) == 10


# ----- tetherd as systemd runs it ------------------------------------------------------------------------------


def _notify_env(systemd: FakeSystemd) -> dict[str, str]:
    return {"NOTIFY_SOCKET": systemd.path, "WATCHDOG_USEC": str(WATCHDOG_USEC)}


@pytest.mark.slow
def test_tetherd_tells_systemd_ready_status_watchdog_reload_and_stop(tetherd: StartDaemon,
                                                                    systemd: FakeSystemd) -> None:
    daemon = tetherd(env=_notify_env(systemd))
    ready = systemd.wait_for("READY", since=0)
    assert ready.fields["STATUS"] == "printer9: idle"

    time.sleep(2.0)
    pings = systemd.pings_between(ready.at_s, ready.at_s + 2.0)
    # At WATCHDOG_USEC/2: 20 in 2 s. Never more than one per interval; a loaded VM may delay a few.
    assert 12 <= len(pings) <= 21, f"{len(pings)} pings in 2 s"

    mark = len(systemd.messages)

    async def job() -> None:
        async with await Client.connect(daemon.socket_path) as client:
            await client.call("load", {"program": short_program("notify-job"), "name": "notify-job"})
            await asyncio.sleep(0.2)  # STATUS follows the state at tick boundaries: let ready be seen
            await client.call("start")
            await until(lambda: client.call("status"), lambda s: s["state"] == "idle", timeout=10,
                        what="the job to end")

    run(job())
    systemd.wait_for("STATUS", "printer9: idle", since=mark)
    statuses = [m.fields["STATUS"] for m in systemd.messages[mark:] if "STATUS" in m.fields]
    assert statuses == ["printer9: ready, job notify-job", "printer9: running, job notify-job",
                        "printer9: idle"]

    before, mark = time.monotonic_ns() // 1000, len(systemd.messages)
    daemon.send_signal(signal.SIGHUP)
    reloading = systemd.wait_for("RELOADING", since=mark)
    assert before <= int(reloading.fields["MONOTONIC_USEC"]) <= time.monotonic_ns() // 1000
    assert systemd.wait_for("READY", since=mark).at_s >= reloading.at_s

    # A stall systemd must notice: the process frozen for 1 s sends nothing, and pings resume after.
    daemon.send_signal(signal.SIGSTOP)
    frozen = time.monotonic()
    time.sleep(1.0)
    thawed = time.monotonic()
    daemon.send_signal(signal.SIGCONT)
    time.sleep(0.5)
    assert systemd.pings_between(frozen + 0.05, thawed) == []
    assert systemd.pings_between(thawed, time.monotonic())

    mark = len(systemd.messages)
    daemon.exit_expected = True
    daemon.send_signal(signal.SIGTERM)
    systemd.wait_for("STOPPING", since=mark)
    assert daemon.wait_exit(20) == 0


@pytest.mark.slow
def test_watchdog_keeps_coming_through_a_running_job(tetherd: StartDaemon, systemd: FakeSystemd) -> None:
    daemon = tetherd(env=_notify_env(systemd))
    systemd.wait_for("READY", since=0)
    rpc_sync(daemon.socket_path, "load", {"program": long_program("wd"), "name": "wd"})
    rpc_sync(daemon.socket_path, "start")
    start = time.monotonic()
    time.sleep(1.5)
    pings = systemd.pings_between(start, start + 1.5)
    assert 8 <= len(pings) <= 16, f"{len(pings)} pings in 1.5 s of a running job"
    assert max(b - a for a, b in itertools.pairwise(pings)) < 10 * INTERVAL_S
