"""The journal file: atomic replacement, torn and corrupt records detected, never half-used; one owner at a
time, among real tetherd processes."""

from __future__ import annotations

import asyncio
import os
import signal
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from tests.e2e_util import STOP_TIMEOUT_S, Daemon, StartDaemon, status, until, wait_state
from tests.machine_util import EXAMPLES
from tether.daemon.journal import Journal, JournalError, decode, encode
from tether.protocol.client import Client
from tether.protocol.errors import ErrorCode, RpcError

json_values = st.recursive(st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False,
                           allow_infinity=False) | st.text(), lambda inner: st.lists(inner, max_size=4)
                           | st.dictionaries(st.text(max_size=8), inner, max_size=4), max_leaves=20)


@given(st.dictionaries(st.text(max_size=10), json_values, max_size=6))
def test_records_round_trip(record: dict[str, object]) -> None:
    assert decode(encode(record)) == record


@given(st.dictionaries(st.text(max_size=10), json_values, min_size=1, max_size=6), st.data())
def test_a_record_cut_short_is_torn_never_read(record: dict[str, object], data: st.DataObject) -> None:
    blob = encode(record)
    cut = data.draw(st.integers(0, len(blob) - 1))
    with pytest.raises(JournalError):
        decode(blob[:cut])


@given(st.dictionaries(st.text(max_size=10), json_values, min_size=1, max_size=6), st.data())
def test_a_flipped_byte_is_detected(record: dict[str, object], data: st.DataObject) -> None:
    blob = bytearray(encode(record))
    i = data.draw(st.integers(0, len(blob) - 1))
    blob[i] ^= data.draw(st.integers(1, 255))
    with pytest.raises(JournalError):
        decode(bytes(blob))


def test_write_replaces_atomically_and_clear_removes(tmp_path: Path) -> None:
    journal = Journal(tmp_path / "state" / "journal")
    assert journal.read() is None
    journal.write({"line": 1})
    journal.write({"line": 2})
    assert journal.read() == {"line": 2}
    assert [p.name for p in journal.path.parent.iterdir()] == ["journal"]  # no temporary files left behind
    journal.clear()
    assert journal.read() is None


def test_a_torn_file_on_disk_is_refused_with_the_reason_and_can_be_set_aside(tmp_path: Path) -> None:
    journal = Journal(tmp_path / "journal")
    journal.write({"line": 7, "file": "/jobs/benchy.gcode", "modal": {"absolute": True, "offset": [0.0] * 4}})
    data = journal.path.read_bytes()
    journal.path.write_bytes(data[: len(data) // 2])
    with pytest.raises(JournalError, match="torn record"):
        journal.read()
    aside = journal.set_aside("torn")
    assert aside.exists() and journal.read() is None
    os.unlink(aside)


def test_a_journal_has_one_owner_and_the_others_leave_it_alone(tmp_path: Path) -> None:
    owner, other = Journal(tmp_path / "m.journal"), Journal(tmp_path / "m.journal")
    assert owner.own() is None
    owner.write({"line": 1})
    why = other.own()
    assert why is not None and f"held by tetherd pid {os.getpid()}" in why and other.disowned == why
    assert other.read() is None  # it does not see the owner's record ...
    other.write({"line": 2})
    other.clear()
    assert owner.read() == {"line": 1}  # ... nor replace it, nor remove it
    owner.release()
    assert Journal(tmp_path / "m.journal").own() is None  # released: the next one owns it


FLIGHT = "cruise_s = 4.0\n"  # the example drone's flight: about 50 s


async def _kill_mid_job(daemon: Daemon) -> None:
    async with await Client.connect(daemon.socket_path) as client:
        await client.call("load", {"program": FLIGHT, "name": "hop"})
        await client.call("start")
        await until(lambda: status(client), lambda s: s["job"]["progress"] > 0.02, timeout=20,
                    what="the flight to get on its way")
    daemon.proc.send_signal(signal.SIGKILL)
    daemon.exit_expected = True
    daemon.proc.wait(10)


@pytest.mark.slow
def test_a_second_tetherd_of_the_same_machine_leaves_the_running_ones_journal_alone(tetherd: StartDaemon,
                                                                                   tmp_path: Path) -> None:
    """Two tetherds of one drone, each with its own socket, one state folder: the one that came back after a
    crash owns the journal and its interrupted flight; the second says who owns it, does not load that flight, and
    runs its own jobs without touching the journal. The lock goes with its owner (here at a clean exit)."""
    shared = tmp_path / "state"
    shared.mkdir()
    env, config = {"STATE_DIRECTORY": str(shared)}, (EXAMPLES / "drone.toml").read_text()
    journal = shared / "drone.journal"
    asyncio.run(_kill_mid_job(tetherd(env=env, config_text=config)))
    owner = tetherd(env=env, config_text=config)
    second = tetherd(env=env, config_text=config)

    async def look() -> None:
        async with await Client.connect(owner.socket_path) as o, await Client.connect(second.socket_path) as s:
            owned = await status(o)
            assert owned["state"] == "ready" and owned["interrupted"].startswith("hop"), owned["interrupted"]
            seen = await status(s)
            assert seen["state"] == "idle" and seen["job"] is None
            assert f"is held by tetherd pid {owner.pid}" in seen["interrupted"], seen["interrupted"]
            with pytest.raises(RpcError) as caught:
                await s.call("resume", {"from_journal": True})
            assert caught.value.code == ErrorCode.NOT_FOUND and f"pid {owner.pid}" in caught.value.message
            record = journal.read_bytes()
            await s.call("load", {"program": FLIGHT, "name": "the second's"})  # each change of state is journaled
            await s.call("start")
            await asyncio.sleep(0.5)  # more than two journal intervals: a write would have landed by now
            await s.call("stop")
            await wait_state(s, "idle")
            await asyncio.sleep(0.5)
            assert journal.read_bytes() == record
            assert (shared / "drone.journal.lock").read_text().strip() == str(owner.pid)

    asyncio.run(look())
    assert second.wait_for_log(rf"held by tetherd pid {owner.pid}: this tetherd keeps no journal")
    owner.send_signal(signal.SIGTERM)
    assert owner.wait_exit(STOP_TIMEOUT_S) == 0
    owner.exit_expected = True
    third = tetherd(env=env, config_text=config)

    async def taken_over() -> None:
        async with await Client.connect(third.socket_path) as client:
            st = await status(client)
            assert st["state"] == "ready" and st["interrupted"].startswith("hop"), st["interrupted"]

    asyncio.run(taken_over())
