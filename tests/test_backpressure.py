"""Back-pressure and fairness at the socket, end to end (daemon/server.py): an estop gets through a flooded server
and one whose connections a read-only user has taken; one pipelining client does not starve another's ping; the
work budget charges what a request really costs; a client that pipelines without end is no longer read; idle
connections and peers that never read are closed.

Timing is always compared with a baseline measured in the same run (a lone ping, a lone status), never with a
fixed wall time: this machine's speed varies tenfold with what else runs on it.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import select
import socket
import statistics
import time
from pathlib import Path
from typing import Any

import pytest

from tests.e2e_util import (
    Daemon,
    RawConn,
    StartDaemon,
    error_of,
    printer9_sweep_text,
    rpc_sync,
    rss_kib,
    run,
    sweep_program,
    until,
)
from tests.peer_util import NOBODY, Child, connect_as, needs_root, start_shared
from tether.protocol.errors import ErrorCode

pytestmark = pytest.mark.slow

#: Status requests each flooding client keeps unanswered.
BACKLOG = 3000
#: Limits lifted so that only the dispatcher's fairness holds a flood back (the budget is tested on its own).
UNLIMITED = ("max_requests_per_s = 1000000.0\nrequest_burst = 1000000\nmax_work_ms_per_s = 1000.0\n"
             "work_burst_ms = 60000.0\n")


#: Two simulated axes in-process: what is tested here is the socket, and a machine without a simulated relay
#: cannot fault on a stall of the host, which a flood on this shared VM can cause (issue 14).
MACHINE = """
[machine]
name = "two-axes"

[transports.sim]
kind = "sim"

[axes.x]
kind = "linear"
min_mm = -100.0
max_mm = 100.0
max_speed_mm_s = 50.0
max_accel_mm_s2 = 500.0

[axes.y]
kind = "linear"
min_mm = -100.0
max_mm = 100.0
max_speed_mm_s = 50.0
max_accel_mm_s2 = 500.0
"""


def daemon_with(tetherd: StartDaemon, server: str) -> Daemon:
    return tetherd(config_text=MACHINE + f"\n[server]\n{server}\n")


def daemon_for_floods(tetherd: StartDaemon, server: str) -> Daemon:
    """A daemon the flooding clients can reach: as root they flood as nobody, through a shared socket."""
    return start_shared(tetherd, server, MACHINE) if os.geteuid() == 0 else daemon_with(tetherd, server)


def request(method: str, request_id: int, params: dict[str, Any] | None = None) -> bytes:
    return json.dumps({"jsonrpc": "2.0", "id": request_id, "method": method, "params": params or {}}).encode() + b"\n"


async def rtt_s(conn: RawConn, method: str, params: dict[str, Any] | None = None) -> float:
    started = time.monotonic()
    reply = await conn.call(method, params)
    assert "result" in reply, reply
    return time.monotonic() - started


async def fresh_call_s(path: str, method: str, params: dict[str, Any] | None = None) -> float:
    """The round trip of one call on a new connection, connecting included (as tetherctl does it)."""
    started = time.monotonic()
    conn = await RawConn.open(path)
    try:
        reply = await conn.call(method, params)
        assert "result" in reply, reply
    finally:
        await conn.close()
    return time.monotonic() - started


async def baselines(path: str) -> tuple[float, float]:
    """The median round trips of a lone ping (on a new connection) and of a lone status: this machine, now."""
    pings = [await fresh_call_s(path, "ping") for _ in range(20)]
    conn = await RawConn.open(path)
    try:
        statuses = [await rtt_s(conn, "status") for _ in range(10)]
    finally:
        await conn.close()
    return statistics.median(pings), statistics.median(statuses)


def flood(path: str, uid: int, gid: int, started: Path, stop: Path) -> dict[str, float]:
    """In a child process: pipeline status requests on one connection as uid/gid, keeping BACKLOG of them
    unanswered, until ``stop`` exists; then read the rest. Touches ``started`` once the first backlog is sent;
    returns how many it sent and when it began and ended (monotonic)."""
    sock = connect_as(path, uid, gid, 120.0)
    reader = sock.makefile("rb")
    began = time.monotonic()
    sock.sendall(b"".join(request("status", i) for i in range(BACKLOG)))
    sent, answered = BACKLOG, 0
    started.touch()
    while not stop.exists() or answered < sent:
        assert reader.readline(), "the daemon closed the flooding connection"
        answered += 1
        if sent - answered < BACKLOG // 2 and not stop.exists():
            sock.sendall(b"".join(request("status", sent + i) for i in range(BACKLOG // 2)))
            sent += BACKLOG // 2
    return {"requests": sent, "per_request_s": (time.monotonic() - began) / sent}


class Floods:
    """Flooding children, as nobody when the tests run as root (a read-only peer), else as ourselves: started
    when the block is entered (each has sent its first backlog), stopped when it is left; then ``results``."""

    def __init__(self, path: str, folder: Path, count: int) -> None:
        self.path, self.count = path, count
        self.marks = [folder / f"flood{i}" for i in range(count)]
        self.stop = folder / "stop"
        self.children: list[Child] = []
        self.results: list[dict[str, float]] = []

    def __enter__(self) -> Floods:
        uid, gid = (NOBODY, NOBODY) if os.geteuid() == 0 else (os.getuid(), os.getgid())
        self.children = [Child(os.geteuid(), os.getegid(), os.getgroups(),
                               lambda mark=mark: flood(self.path, uid, gid, mark, self.stop)) for mark in self.marks]
        deadline = time.monotonic() + 30
        while not all(mark.exists() for mark in self.marks):
            for child, mark in zip(self.children, self.marks, strict=True):
                if child.done() and not mark.exists():
                    child.result()  # raises what went wrong in it
            assert time.monotonic() < deadline, "the flooding clients did not start"
            time.sleep(0.01)
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.touch()
        self.results = [child.result() for child in self.children]

    def backlog_s(self) -> float:
        """How long the requests ahead of a newcomer take to serve: BACKLOG per flood at the pace measured."""
        return sum(BACKLOG * result["per_request_s"] for result in self.results)


# ----- estop ---------------------------------------------------------------------------------------------------


def test_estop_gets_through_a_flooded_server(tetherd: StartDaemon, tmp_path: Path) -> None:
    path = daemon_for_floods(tetherd, UNLIMITED).socket_path
    with Floods(path, tmp_path, 2) as floods:
        took = run(fresh_call_s(path, "estop", {"reason": "through the flood"}))
    assert rpc_sync(path, "status", timeout=60)["result"]["state"] == "estop"
    # The estop waited for a small share of the 6,000 requests ahead of it (how small, this VM's scheduler decides:
    # the flooding processes share its two cores), not for all of them as it does today.
    assert took < floods.backlog_s() / 10, \
        f"estop took {took * 1e3:.1f} ms; the backlog ahead of it takes {floods.backlog_s() * 1e3:.0f} ms to serve"


def test_an_estop_behind_its_own_connections_backlog_goes_first(tetherd: StartDaemon) -> None:
    daemon = daemon_with(tetherd, UNLIMITED)
    count = 1500

    async def scenario() -> int:
        conn = await RawConn.open(daemon.socket_path)
        try:
            await conn.send(b"".join(request("status", i) for i in range(count))
                            + request("estop", count, {"reason": "behind my own backlog"}))
            order = [(await conn.recv_reply(60))["id"] for _ in range(count + 1)]
        finally:
            await conn.close()
        return order.index(count)

    position = run(scenario(), timeout=120)
    assert rpc_sync(daemon.socket_path, "status", timeout=30)["result"]["state"] == "estop"
    # Read at once, it started ahead of most of the 1,500 requests sent before it (before: after all of them).
    # Those already started when its bytes were read still answer first: on a loaded machine that was up to a
    # ninth of them.
    assert position < count / 4, f"the estop's reply came after {position} of {count} status replies"


@needs_root
@pytest.mark.parametrize(("server", "admitted", "refusal"), [
    ("", 64, "too many connections from uid 65534 (limit 64"),  # the default per-uid budget
    ("max_connections_per_uid = 256", 240, "of which 16 are kept for control peers"),  # the default reserve
    ("max_connections_per_uid = 256\nreserved_control_connections = 0", 256, None),  # evicted for root
], ids=["per-uid budget", "control reserve", "eviction"])
def test_estop_gets_through_when_a_read_only_user_holds_every_connection(tetherd: StartDaemon, server: str,
                                                                       admitted: int, refusal: str | None) -> None:
    daemon = start_shared(tetherd, server, MACHINE)  # max_connections = 256, the default
    path = daemon.socket_path
    held: list[socket.socket] = []
    refused: list[str] = []
    try:
        for i in range(256):
            sock = connect_as(path, NOBODY, NOBODY, 10.0)
            with contextlib.suppress(BrokenPipeError):  # refused: the daemon has said why and closed it
                sock.sendall(request("ping", i))
            first = json.loads(sock.makefile("rb").readline())
            if "result" in first:
                held.append(sock)
            else:
                refused.append(error_of(first)["message"])
                sock.close()
        assert len(held) == admitted, (len(held), refused[:1])
        assert all(refusal is not None and refusal in message for message in refused), refused[:3]

        # Root connects and stops the machine at once, whatever nobody holds.
        reply = rpc_sync(path, "estop", {"reason": "the operator, past 256 idle connections"}, timeout=10)
        assert reply["result"]["state"] == "estop", reply
        if refusal is None:  # every slot was taken: the read-only connection idle longest made room
            closed = [sock for sock in held if select.select([sock], [], [], 0)[0]]
            assert len(closed) >= 1
            notice = json.loads(closed[0].makefile("rb").readline())
            assert "closed to make room for a control peer" in error_of(notice)["message"]
    finally:
        for sock in held:
            sock.close()


# ----- fairness and cost ---------------------------------------------------------------------------------------


def test_one_pipelining_client_cannot_starve_another_clients_ping(tetherd: StartDaemon, tmp_path: Path) -> None:
    path = daemon_for_floods(tetherd, UNLIMITED).socket_path
    ping_s, status_s = run(baselines(path))

    async def pings(count: int) -> list[float]:
        conn = await RawConn.open(path)
        try:
            samples = []
            for _ in range(count):
                samples.append(await rtt_s(conn, "ping"))
                await asyncio.sleep(0.02)
            return samples
        finally:
            await conn.close()

    with Floods(path, tmp_path, 1) as floods:
        samples = run(pings(30), timeout=120)
    [result] = floods.results
    median = statistics.median(samples)
    # Each ping waits for about a slice of the flood's work, not for its backlog (today: for all of it).
    assert median < ping_s + 5 * status_s + 50 * result["per_request_s"], \
        f"median ping {median * 1e3:.1f} ms during the flood; alone {ping_s * 1e3:.2f} ms, a lone status " \
        f"{status_s * 1e3:.2f} ms, a request of the flood {result['per_request_s'] * 1e3:.2f} ms"
    slow = sorted(samples)[int(0.9 * len(samples))]
    assert slow < floods.backlog_s() / 4, \
        f"a tenth of the pings waited {slow * 1e3:.0f} ms or more; the flood's backlog takes " \
        f"{floods.backlog_s() * 1e3:.0f} ms"


def test_the_work_budget_charges_what_a_request_really_costs(tetherd: StartDaemon) -> None:
    daemon = tetherd(config_text=printer9_sweep_text() + "\n[server]\nmax_requests_per_s = 1000000.0\n"
                     "request_burst = 1000000\nmax_work_ms_per_s = 1.0\nwork_burst_ms = 30.0\n")
    count = 3000
    #: Each of these validates the whole settings file again (printer9's planner built to check it fits the axes).
    expensive = ("set", {"path": "machine.description", "value": "budget test"})

    async def admitted(method: str, params: dict[str, Any] | None = None, n: int = count) -> int:
        """Of ``n`` requests pipelined on a fresh connection, how many the budget let through."""
        conn = await RawConn.open(daemon.socket_path)
        try:
            await conn.send(b"".join(request(method, i, params) for i in range(n)))
            replies = [await conn.recv_reply(60) for _ in range(n)]
        finally:
            await conn.close()
        busy = [error_of(reply) for reply in replies if "error" in reply]
        assert all(e["code"] == ErrorCode.BUSY and e["data"] == {"max_work_ms_per_s": 1.0} for e in busy), busy[:1]
        assert not busy or ("work budget" in busy[0]["message"] and "estop is never limited" in busy[0]["message"])
        return n - len(busy)

    run(admitted("ping", n=50))  # warm: a method's first calls cost more than the rest
    run(admitted(*expensive, n=5))
    pings, sets = run(admitted("ping")), run(admitted(*expensive))
    # The same budget of daemon time holds many more pings than settings changes, each of which costs the daemon
    # dozens of pings (a count limit lets as many of either through).
    assert sets >= 1 and 4 * sets < pings < count, (pings, sets)
    # The estop is never over budget.
    assert rpc_sync(daemon.socket_path, "estop", {"reason": "budget test"})["result"]["state"] == "estop"


def test_pipelined_requests_beyond_the_in_flight_cap_wait_their_turn(tetherd: StartDaemon) -> None:
    """Two loads pipelined on one connection: with a cap of one the second waits for the first and both load;
    with more in flight the second starts while the first is still being checked, and they collide (one is
    refused, or cancels the other)."""
    program = sweep_program([{"x": float(i % 7)} for i in range(400)], name="many")

    def two_loads(daemon: Daemon) -> list[dict[str, Any]]:
        async def scenario() -> list[dict[str, Any]]:
            conn = await RawConn.open(daemon.socket_path)
            try:
                await conn.send(request("load", 1, {"program": program}) + request("load", 2, {"program": program}))
                replies = [await conn.recv_reply(60) for _ in range(2)]
            finally:
                await conn.close()
            return sorted(replies, key=lambda r: r["id"])

        return run(scenario())

    capped = two_loads(daemon_with(tetherd, "max_in_flight_requests = 1"))
    assert all("result" in reply for reply in capped), capped
    uncapped = two_loads(daemon_with(tetherd, "max_in_flight_requests = 16"))
    assert not all("result" in reply for reply in uncapped), uncapped


def test_a_client_that_pipelines_without_end_is_no_longer_read(tetherd: StartDaemon) -> None:
    daemon = daemon_with(tetherd, UNLIMITED + "max_frame_bytes = 65536\nmax_connections = 2")
    before = rss_kib(daemon.pid)
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.connect(daemon.socket_path)
    sock.setblocking(False)
    chunk = b"".join(request("ping", i) for i in range(2000))  # 90 kB of pings
    accepted, stuck_since = 0, None
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:  # send, never read, until the daemon stops taking them for a second
        try:
            accepted += sock.send(chunk)
            stuck_since = None
        except BlockingIOError:
            stuck_since = stuck_since or time.monotonic()
            if time.monotonic() - stuck_since > 1.0:
                break
            time.sleep(0.01)
    try:
        assert stuck_since is not None, f"the daemon took {accepted / 1e6:.0f} MB in 20 s and still reads"
        # Socket buffers, a reader's buffer, a queue of max_frame_bytes and the replies it could not send: today
        # it reads on and buffers 16 MiB of replies before it drops the client.
        assert accepted < 4 << 20, f"the daemon took {accepted / 1e6:.1f} MB before it stopped reading"
        assert rss_kib(daemon.pid) - before < 64 << 10
        assert "result" in rpc_sync(daemon.socket_path, "ping")  # and everyone else is served
    finally:
        sock.close()

    async def both_slots_free() -> bool:  # the client went away with its queue full: its slot is free again
        conns = [await RawConn.open(daemon.socket_path) for _ in range(2)]
        try:
            return all(["result" in await conn.call("ping") for conn in conns])
        except (ConnectionError, KeyError):
            return False
        finally:
            for conn in conns:
                await conn.close()

    run(until(both_slots_free, lambda free: free, timeout=10, what="the flooding client's slot to be free"))


# ----- timeouts -------------------------------------------------------------------------------------------------


def test_an_idle_connection_is_closed_after_the_idle_timeout(tetherd: StartDaemon) -> None:
    idle_s = 1.0
    daemon = daemon_with(tetherd, f"idle_timeout_s = {idle_s}")

    async def scenario() -> None:
        idle, chatty, watching = [await RawConn.open(daemon.socket_path) for _ in range(3)]
        assert "result" in await idle.call("ping")
        last_word = time.monotonic()
        assert "result" in await watching.call("subscribe", {"topics": ["status"], "rate_hz": 2})
        while True:  # the chatty one pings now and then, the idle one says nothing
            assert "result" in await chatty.call("ping")
            try:
                notice = await idle.recv(0.25)
                break
            except TimeoutError:
                assert time.monotonic() - last_word < 30 * idle_s, "the idle connection was never closed"
        closed_after = time.monotonic() - last_word
        assert closed_after >= idle_s, f"closed after {closed_after:.2f} s, before server.idle_timeout_s"
        assert notice["id"] is None and "idle_timeout_s" in error_of(notice)["message"], notice
        with pytest.raises(ConnectionError):
            await idle.recv(5)
        # Neither a connection that talks nor one that only receives notifications is idle.
        assert "result" in await chatty.call("ping")
        assert (await watching.recv(5))["method"] == "notify"
        for conn in (idle, chatty, watching):
            await conn.close()

    run(scenario())


def test_a_client_that_never_reads_is_dropped_after_the_slow_reader_timeout(tetherd: StartDaemon) -> None:
    timeout_s = 1.0
    daemon = daemon_with(tetherd, f"slow_reader_timeout_s = {timeout_s}")
    subscribe = request("subscribe", 1, {"topics": ["status", "setpoints"], "rate_hz": 200})
    deaf = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    deaf.connect(daemon.socket_path)
    deaf.sendall(subscribe)
    subscribed_at = time.monotonic()

    async def reader_survives() -> None:
        conn = await RawConn.open(daemon.socket_path)
        try:
            await conn.send(subscribe)
            await until(lambda: asyncio.to_thread(daemon.wait_for_log, "took none of its output", 0.2),
                        lambda dropped: dropped, timeout=60, what="the deaf client to be dropped")
            dropped_after = time.monotonic() - subscribed_at
            assert dropped_after >= timeout_s
            for _ in range(20):  # the client that reads is still served, long after the deaf one went
                assert (await conn.recv(5)).get("method") in ("notify", None)
        finally:
            await conn.close()

    try:
        run(reader_survives(), timeout=90)
        deaf.settimeout(10)
        while deaf.recv(1 << 16):  # what it had been sent, then the end: the daemon closed it
            pass
    except ConnectionResetError:
        pass  # dropped with output unsent: a reset, as good as an end
    finally:
        deaf.close()
