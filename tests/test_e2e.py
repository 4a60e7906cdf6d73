"""End to end: tetherd as a subprocess on the simulated printer9, driven over its socket the way users drive it.

Tests that leave the daemon as they found it share one daemon (``shared_tetherd``); tests that load jobs, change
settings, signal or flood it get their own (``tetherd()``).
"""

from __future__ import annotations

import asyncio
import itertools
import json
import os
import signal
import socket
import tempfile
import time
from pathlib import Path
from typing import Any

import pytest

from tests.e2e_util import (
    HOME_LOW,
    Daemon,
    RawConn,
    StartDaemon,
    error_of,
    long_program,
    rss_kib,
    run,
    short_program,
    status,
    until,
    wait_state,
)
from tether.protocol.client import Client
from tether.protocol.errors import ErrorCode, RpcError

pytestmark = pytest.mark.slow


# ----- helpers -----------------------------------------------------------------------------------------------


async def refused(client: Client, method: str, params: dict[str, Any] | None = None) -> RpcError:
    with pytest.raises(RpcError) as info:
        await client.call(method, params)
    return info.value


def setpoints(st: dict[str, Any]) -> list[float]:
    return [axis["setpoint"] for axis in st["axes"]]


def velocities(st: dict[str, Any]) -> list[float]:
    return [axis["velocity"] for axis in st["axes"]]


async def start_job(client: Client, program: str, name: str) -> dict[str, Any]:
    info = await client.call("load", {"program": program, "name": name})
    assert info["name"] == name
    assert (await status(client))["state"] == "ready"
    reply = await client.call("start")
    assert reply == {"state": "running", "previous": "ready"}
    return info


async def running_with_progress(client: Client, at_least: float, timeout: float = 10.0) -> dict[str, Any]:
    return await until(lambda: status(client),
                       lambda s: s["state"] == "running" and s["job"] is not None and s["job"]["progress"] >= at_least,
                       timeout=timeout, what=f"the job running at progress >= {at_least}")


async def held_still(client: Client, samples: int = 4, spacing_s: float = 0.08, *,
                     zero_velocity: bool = True) -> list[dict[str, Any]]:
    """Several status samples; fails unless the setpoints are identical (and every velocity is zero) over ticks
    that ran: sampled on (up to 2 s) until the loop has ticked, since a resting loop ticks at 10 Hz and a loaded
    host may hold a snapshot back past the first samples."""
    seen = []
    deadline = time.monotonic() + 2.0
    while len(seen) < samples or (seen[-1]["loop"]["ticks"] == seen[0]["loop"]["ticks"]
                                  and time.monotonic() < deadline):
        seen.append(await status(client))
        await asyncio.sleep(spacing_s)
    first = setpoints(seen[0])
    for st in seen[1:]:
        assert setpoints(st) == first, f"setpoints moved while held: {first} -> {setpoints(st)}"
        if zero_velocity:
            assert not any(velocities(st)), f"velocity while held: {velocities(st)}"
    assert seen[-1]["loop"]["ticks"] > seen[0]["loop"]["ticks"], "the loop did not tick while we watched"
    return seen


# ----- 1-3: malformed requests -------------------------------------------------------------------------------


def test_malformed_json_gets_parse_error_and_connection_survives(shared_tetherd: Daemon) -> None:
    async def body() -> None:
        conn = await RawConn.open(shared_tetherd.socket_path)
        try:
            for junk in (b'{"jsonrpc": "2.0", "id": 1, "method": "status"\n', b"not json at all\n",
                         b"\xff\xfe\x00garbage\n"):
                reply = await conn.exchange(junk)
                error = error_of(reply)
                assert error["code"] == ErrorCode.PARSE_ERROR, reply
                assert "JSON" in error["message"], reply
                assert reply["id"] is None
            # The same connection still serves a well-formed request.
            reply = await conn.call("status")
            assert reply["result"]["machine"] == "printer9"
            assert reply["result"]["state"] == "idle"
        finally:
            await conn.close()

    run(body())


def test_unknown_method_bad_params_and_invalid_requests(shared_tetherd: Daemon) -> None:
    async def body() -> None:
        conn = await RawConn.open(shared_tetherd.socket_path)
        try:
            reply = await conn.call("no.such.method")
            error = error_of(reply)
            assert error["code"] == ErrorCode.METHOD_NOT_FOUND
            assert "no.such.method" in error["message"]
            assert "status" in error["data"]["methods"]

            for method, params, bad_field in [
                ("subscribe", {"topics": 5}, "topics"),
                ("subscribe", {"topics": ["status"], "rate_hz": "fast"}, "rate_hz"),
                ("subscribe", {"topics": ["status"], "rate_hz": 0}, "rate_hz"),
                ("set", {"path": 3, "value": 1}, "path"),
                ("set", {"path": 3}, "path"),
                ("estop", {"reason": 7}, "reason"),
                ("status", {"verbose": True}, "verbose"),
                ("load", [1, 2], "params"),
            ]:
                error = error_of(await conn.call(method, params))
                assert error["code"] == ErrorCode.INVALID_PARAMS, (method, params, error)
                assert error["data"]["field"] == bad_field, (method, params, error)
                assert bad_field in error["message"], (method, params, error)

            # Requests that are not requests at all: the id cannot be trusted, so it is null. (Arrays are
            # batches: tests/test_framing.py.)
            for frame, what in [
                (b"42\n", "a number"),
                (b'"status"\n', "a string"),
                (b'{"id": 7, "method": "status"}\n', "no jsonrpc member"),
                (b'{"jsonrpc": "1.0", "id": 8, "method": "status"}\n', "the wrong jsonrpc version"),
                (b'{"jsonrpc": "2.0", "id": 9, "method": 5}\n', "a non-string method"),
                (b'{"jsonrpc": "2.0", "id": 10}\n', "no method"),
            ]:
                reply = await conn.exchange(frame)
                error = error_of(reply)
                assert error["code"] == ErrorCode.INVALID_REQUEST, (what, reply)
            # A request with a usable id gets that id back even when it is invalid.
            reply = await conn.exchange(b'{"id": 7, "method": "status"}\n')
            assert reply["id"] == 7 and error_of(reply)["data"]["field"] == "jsonrpc", reply

            assert (await conn.call("status"))["result"]["state"] == "idle"
        finally:
            await conn.close()

    run(body())


def test_oversize_frame_is_refused_and_connection_survives(shared_tetherd: Daemon) -> None:
    limit = 1 << 20  # server.max_frame_bytes default

    def frame(size: int) -> bytes:
        """A status request padded to exactly ``size`` bytes before the newline."""
        head = b'{"jsonrpc":"2.0","id":77,"method":"status","params":{"pad":"'
        tail = b'"}}'
        return head + b"x" * (size - len(head) - len(tail)) + tail + b"\n"

    async def body() -> None:
        conn = await RawConn.open(shared_tetherd.socket_path)
        before = rss_kib(shared_tetherd.pid)
        try:
            # Exactly at the limit: read and answered (status takes no params, so the pad is refused by name).
            reply = await conn.exchange(frame(limit), timeout=10)
            assert reply["id"] == 77 and error_of(reply)["code"] == ErrorCode.INVALID_PARAMS, reply
            assert error_of(reply)["data"]["field"] == "pad"

            for size in (limit + 1, 5 * limit):
                reply = await conn.exchange(frame(size), timeout=10)
                error = error_of(reply)
                assert error["code"] == ErrorCode.INVALID_REQUEST, reply
                assert str(limit) in error["message"] and error["data"]["limit"] == limit, reply
                # The rest of the oversize line was discarded, not parsed as a new request.
                reply = await conn.call("status")
                assert reply["result"]["state"] == "idle", reply
        finally:
            await conn.close()
        assert shared_tetherd.alive()
        async with await Client.connect(shared_tetherd.socket_path) as client:
            assert (await status(client))["machine"] == "printer9"
        grown_mib = (rss_kib(shared_tetherd.pid) - before) / 1024
        assert grown_mib < 64, f"tetherd grew {grown_mib:.0f} MiB reading a 5 MiB frame"

    run(body())


# ----- 4-6: clients that misbehave ---------------------------------------------------------------------------


def test_client_gone_mid_request(tetherd: StartDaemon) -> None:
    daemon = tetherd()
    big = short_program(name="abandoned")
    # Enough waypoints that parsing takes a moment: the client is gone long before the reply.
    big = big + "".join(f"\n[[waypoints]]\ncable2 = {HOME_LOW + (i % 10):.3f}\n" for i in range(3000))

    async def body() -> None:
        async with await Client.connect(daemon.socket_path) as watcher:
            ticks0 = (await status(watcher))["loop"]["ticks"]

            # A load, and the client hangs up without waiting for the reply.
            _, writer = await asyncio.open_unix_connection(daemon.socket_path)
            request = {"jsonrpc": "2.0", "id": 1, "method": "load", "params": {"program": big, "name": "abandoned"}}
            writer.write(json.dumps(request).encode() + b"\n")
            await writer.drain()
            writer.close()

            # Half a line, then gone.
            _, writer = await asyncio.open_unix_connection(daemon.socket_path)
            writer.write(b'{"jsonrpc": "2.0", "id": 2, "method": "sta')
            await writer.drain()
            writer.close()

            # A subscriber at the top rate that vanishes without reading or unsubscribing.
            _, writer = await asyncio.open_unix_connection(daemon.socket_path)
            request = {"jsonrpc": "2.0", "id": 3, "method": "subscribe",
                       "params": {"topics": ["setpoints", "status"], "rate_hz": 1000}}
            writer.write(json.dumps(request).encode() + b"\n")
            await writer.drain()
            await asyncio.sleep(0.2)
            writer.transport.abort()

            # The abandoned load still completes (in-flight requests finish; only the reply goes nowhere).
            st = await until(lambda: status(watcher), lambda s: s["state"] == "ready" and not s["planner"]["loading"],
                             timeout=10, what="the abandoned load to land")
            assert st["job"]["name"] == "abandoned"

            # Other clients are served, and the loop keeps ticking.
            async with await Client.connect(daemon.socket_path) as other:
                st = await status(other)
            await until(lambda: status(watcher), lambda s: s["loop"]["ticks"] > ticks0 + 50, timeout=5,
                        what="the loop to keep ticking")
            assert st["transports"][0]["state"] == "active"
            await watcher.call("stop")  # ready -> idle: unloads the job
            assert (await status(watcher))["state"] == "idle"
        assert daemon.alive()
        assert "Traceback" not in daemon.stderr(), daemon.stderr_tail()

    run(body())


def test_hundred_concurrent_clients(shared_tetherd: Daemon) -> None:
    clients, calls = 100, 5

    async def one(index: int) -> list[dict[str, Any]]:
        async with await Client.connect(shared_tetherd.socket_path) as client:
            # Concurrent calls on each connection as well as across connections.
            return list(await asyncio.gather(*(client.call("status", timeout=20) for _ in range(calls))))

    async def body() -> None:
        started = time.monotonic()
        results = await asyncio.gather(*(one(i) for i in range(clients)), return_exceptions=True)
        elapsed = time.monotonic() - started
        errors = [r for r in results if isinstance(r, BaseException)]
        assert not errors, f"{len(errors)} of {clients} clients failed, first: {errors[0]!r}"
        replies = [st for r in results if not isinstance(r, BaseException) for st in r]
        assert len(replies) == clients * calls
        for st in replies:
            assert st["machine"] == "printer9" and st["state"] == "idle" and len(st["axes"]) == 10
        assert elapsed < 20, f"{clients * calls} status calls took {elapsed:.1f} s"
        async with await Client.connect(shared_tetherd.socket_path) as client:
            assert (await status(client))["state"] == "idle"

    run(body())


def test_subscriptions_respect_their_rate(shared_tetherd: Daemon) -> None:
    """`rate_hz` is "at most this many samples a second per topic"."""
    rates = (50, 500, 1000)

    async def body() -> None:
        async with await Client.connect(shared_tetherd.socket_path) as client:
            subs = {rate: await client.subscribe(["setpoints"], rate, queue_size=1 << 20) for rate in rates}
            counts = dict.fromkeys(rates, 0)

            async def count(rate: int) -> None:
                async for _ in subs[rate]:
                    counts[rate] += 1

            tasks = [asyncio.create_task(count(rate)) for rate in rates]
            await asyncio.sleep(0.2)  # past the first samples, which come at once
            before, started = dict(counts), time.monotonic()
            await asyncio.sleep(1.0)
            elapsed = time.monotonic() - started
            per_s = {rate: round((counts[rate] - before[rate]) / elapsed) for rate in rates}
            for task in tasks:
                task.cancel()
            for sub in subs.values():
                await sub.close()
        for rate in rates:
            assert per_s[rate] <= rate * 1.1 + 5, f"asked for {rate} Hz, got {per_s[rate]} notifications/s: {per_s}"
        assert per_s[50] >= 40, f"asked for 50 Hz, got {per_s[50]} notifications/s"

    run(body())


def drain_until_missed(sock: socket.socket, timeout: float) -> tuple[dict[str, Any] | None, dict[str, Any] | None, int]:
    """Read a raw connection until a notification reports missed > 0: (the reply, that notification, bytes read)."""
    sock.settimeout(timeout)
    deadline = time.monotonic() + timeout
    buffer = b""
    received = 0
    reply = None
    try:
        while time.monotonic() < deadline:
            chunk = sock.recv(1 << 16)
            assert chunk, "tetherd closed the slow client's connection"
            buffer += chunk
            *lines, buffer = buffer.split(b"\n")
            for line in lines:
                received += len(line) + 1
                message = json.loads(line)
                if "id" in message:
                    reply = message
                elif message["params"]["missed"] > 0:
                    return reply, message, received
    finally:
        sock.close()
    return reply, None, received


def test_slow_subscriber_is_coalesced_and_loop_keeps_time(tetherd: StartDaemon) -> None:
    daemon = tetherd()
    window_s = 2.5

    async def body() -> None:
        async with await Client.connect(daemon.socket_path) as watcher:
            sub = await watcher.subscribe(["status"], rate_hz=20)
            arrivals: list[float] = []

            async def watch() -> None:
                async for note in sub:
                    assert note.sample["state"] == "idle"
                    arrivals.append(time.monotonic())

            watching = asyncio.create_task(watch())
            # Baseline: the same window without the slow client (start-up's own skipped ticks excluded).
            await asyncio.sleep(0.5)
            s0 = await status(watcher)
            await asyncio.sleep(window_s)
            s1 = await status(watcher)
            rss_before = rss_kib(daemon.pid)

            slow = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            slow.connect(daemon.socket_path)
            request = {"jsonrpc": "2.0", "id": 1, "method": "subscribe",
                       "params": {"topics": ["setpoints", "feedback"], "rate_hz": 500}}
            slow.sendall(json.dumps(request).encode() + b"\n")
            during_from = time.monotonic()
            latencies = []
            s2 = await status(watcher)
            while time.monotonic() - during_from < window_s:
                t = time.monotonic()
                await status(watcher)
                latencies.append(time.monotonic() - t)
                await asyncio.sleep(0.1)
            s3 = await status(watcher)
            rss_during = rss_kib(daemon.pid)
            gaps = [b - a for a, b in itertools.pairwise(arrivals) if a >= during_from]
            watching.cancel()
            await sub.close()

            def delta(a: dict[str, Any], b: dict[str, Any], key: str) -> int:
                return int(b["loop"][key] - a["loop"][key])

            base_ticks, ticks = delta(s0, s1, "ticks"), delta(s2, s3, "ticks")
            skipped, late = delta(s2, s3, "skipped_ticks"), delta(s2, s3, "late_ticks")
            report = (f"baseline: {base_ticks} ticks, {delta(s0, s1, 'skipped_ticks')} skipped, "
                      f"{delta(s0, s1, 'late_ticks')} late, p99 {s1['loop']['lateness_p99_us']:.0f} us; "
                      f"with the slow client: {ticks} ticks, {skipped} skipped, {late} late, "
                      f"p99 {s3['loop']['lateness_p99_us']:.0f} us, max {s3['loop']['lateness_max_us']:.0f} us")
            expected = 250 * window_s
            assert ticks > 0.8 * expected, report
            # A loop held up by the slow client would skip or be late on most ticks; a busy shared machine costs a
            # few percent at worst, on top of the lateness the baseline window saw without the slow client.
            base_late = delta(s0, s1, "late_ticks")
            assert skipped <= max(15, 0.02 * ticks), report
            assert late <= base_late + max(40, 0.15 * ticks), report
            assert s3["loop"]["lateness_p99_us"] < s3["loop"]["period_us"], report
            # Other clients stay served: status replies come promptly and the status stream keeps flowing.
            assert max(latencies) < 0.5, f"status took up to {max(latencies):.3f} s; {report}"
            assert gaps and max(gaps) < 0.5, f"status notifications stalled up to {max(gaps, default=0):.3f} s"
            assert (rss_during - rss_before) < 20 * 1024, f"tetherd grew {(rss_during - rss_before) / 1024:.0f} MiB"

            # Now the slow client reads: first what was queued, then samples that say how many were coalesced.
            reply, first_missed, received = await asyncio.to_thread(drain_until_missed, slow, 10.0)
            assert reply is not None and reply["result"]["topics"] == ["setpoints", "feedback"], reply
            assert first_missed is not None, f"no notification reported missed > 0 after {received} bytes"
            # What was queued for the slow client stayed bounded (about the socket buffer plus the high-water
            # mark, some 500 KB); 2.5 s of both topics at 500 Hz uncoalesced would be over 1 MB.
            assert received < 768 << 10, f"{received} bytes were queued for a client that did not read"
            assert first_missed["params"]["sample"]["tick"] > s2["loop"]["ticks"]
            assert (await status(watcher))["state"] == "idle"
            # `missed` counts samples of this topic at the asked rate: it cannot exceed rate x time subscribed.
            most = 500 * (time.monotonic() - during_from) * 1.1 + 5
            missed = first_missed["params"]["missed"]
            assert missed <= most, f"missed = {missed}, but at 500 Hz at most {most:.0f} samples were due"

    run(body())


# ----- 7-8, 13: the state machine and jobs -------------------------------------------------------------------


def test_illegal_transitions_name_state_and_allowed_events(tetherd: StartDaemon) -> None:
    daemon = tetherd()

    async def body() -> None:
        async with await Client.connect(daemon.socket_path) as client:
            cases = [("idle", "start", ["load", "estop"]),
                     ("ready", "pause", ["load", "start", "resume", "stop", "estop"]),
                     ("running", "clear", ["pause", "reverse", "stop", "estop"])]
            for state, event, allowed in cases:
                if state == "ready":
                    await client.call("load", {"program": long_program(), "name": "t7"})
                elif state == "running":
                    await client.call("start")
                before = await status(client)
                assert before["state"] == state
                error = await refused(client, event)
                assert error.code == ErrorCode.ILLEGAL_TRANSITION, error
                assert error.data["state"] == state and error.data["event"] == event, error.data
                assert sorted(error.data["allowed"]) == sorted(allowed), error.data
                assert error.data["allowed"] == before["allowed"], (error.data, before["allowed"])
                assert event in error.message and state in error.message, error.message
                after = await status(client)
                assert after["state"] == state, "a refused event changed the state"
                assert (after["job"] is None) == (state == "idle")
            # Stop once the job has moved (a stop at path time 0 is a separate test: it hangs, see below).
            await running_with_progress(client, 0.01)
            await client.call("stop")
            await wait_state(client, "idle")

    run(body())


def test_stop_before_the_job_has_moved_ends_it(tetherd: StartDaemon) -> None:
    """A stop at path time 0 must come to rest and end the job like any other stop.

    Two ways to get there: stop right after start (before the first tick moved anything), and reverse all the
    way back to the start (the machine pauses there) and then stop.
    """
    daemon = tetherd()

    async def body() -> None:
        async with await Client.connect(daemon.socket_path) as client:
            try:
                await start_job(client, long_program("stopped at once"), "stopped at once")
                assert await client.call("stop") == {"state": "stopping", "previous": "running"}
                st = await wait_state(client, "idle", timeout=3)
                assert st["job"] is None

                await start_job(client, long_program("back to the start"), "back to the start")
                await running_with_progress(client, 0.02)
                await client.call("reverse")
                st = await until(lambda: status(client), lambda s: s["state"] == "paused", timeout=10,
                                 what="reverse to reach the job's start and pause")
                assert st["job"]["progress"] == 0.0
                assert await client.call("stop") == {"state": "stopping", "previous": "paused"}
                st = await wait_state(client, "idle", timeout=3)
                assert st["job"] is None
            finally:
                # A stop that never ends would make SIGTERM at teardown wait its full 10 s grace period.
                if (await status(client))["state"] == "stopping":
                    await client.call("estop", {"reason": "test cleanup: stuck in stopping"})

    run(body())


def test_axes_report_zero_velocity_once_a_job_has_ended(tetherd: StartDaemon) -> None:
    """Idle axes hold still: the velocity in status (and the feed-forward the drives get) is zero."""
    daemon = tetherd()

    async def body() -> None:
        async with await Client.connect(daemon.socket_path) as client:
            # (The tick that ends the job still moved a little; from the next one on the axes are at rest.)
            await start_job(client, short_program("to the end"), "to the end")
            await wait_state(client, "idle")
            await until(lambda: status(client), lambda s: velocities(s) == [0.0] * 10, timeout=1,
                        what="zero velocity in idle after the job's end")
            await held_still(client)

            await start_job(client, long_program("stopped"), "stopped")
            await running_with_progress(client, 0.05)
            await client.call("stop")
            await wait_state(client, "idle")
            await until(lambda: status(client), lambda s: velocities(s) == [0.0] * 10, timeout=1,
                        what="zero velocity in idle after a stop")

    run(body())


def test_job_flow_pause_reverse_resume_stop_and_finish(tetherd: StartDaemon) -> None:
    daemon = tetherd()

    async def body() -> None:
        async with await Client.connect(daemon.socket_path) as client:
            info = await start_job(client, long_program("flow"), "flow")
            assert info["duration_s"] > 3
            st = await running_with_progress(client, 0.05)
            assert st["job"]["rate"] > 0

            # Pause: decelerates along the path, then holds still.
            assert await client.call("pause") == {"state": "paused", "previous": "running"}
            paused = await until(lambda: status(client), lambda s: s["job"]["rate"] == 0.0, timeout=5,
                                 what="the pause to come to rest")
            assert paused["state"] == "paused"
            held = await held_still(client)
            progress = held[-1]["job"]["progress"]
            assert held[0]["job"]["progress"] == progress

            # Resume: forward again.
            assert await client.call("resume") == {"state": "running", "previous": "paused"}
            st = await until(lambda: status(client), lambda s: s["job"]["progress"] > progress + 0.05, timeout=5,
                             what="progress after resume")
            assert st["state"] == "running" and st["job"]["rate"] > 0

            # Reverse: the rate goes negative and progress runs back.
            assert await client.call("reverse") == {"state": "reversing", "previous": "running"}
            st = await until(lambda: status(client), lambda s: s["job"]["rate"] < 0, timeout=5,
                             what="a negative rate")
            turned = st["job"]["progress"]
            st = await until(lambda: status(client), lambda s: s["job"]["progress"] < turned - 0.02, timeout=5,
                             what="progress to decrease while reversing")
            assert st["state"] == "reversing" and st["job"]["rate"] < 0

            # Resume: forward again.
            assert await client.call("resume") == {"state": "running", "previous": "reversing"}
            await until(lambda: status(client), lambda s: s["job"]["rate"] > 0, timeout=5, what="a positive rate")

            # Stop: stopping, then idle with the job gone and the axes at rest.
            assert await client.call("stop") == {"state": "stopping", "previous": "running"}
            st = await wait_state(client, "idle")
            assert st["job"] is None
            # (That the reported velocity is zero too is test_axes_report_zero_velocity_once_a_job_has_ended.)
            await held_still(client, zero_velocity=False)

            # Another job, this time to its end: idle, no job, and the axis at the program's target.
            target = HOME_LOW + 120.0
            await start_job(client, short_program("to the end", cable1=target), "to the end")
            st = await wait_state(client, "idle")
            assert st["job"] is None
            assert st["axes"][0]["name"] == "cable1"
            assert st["axes"][0]["setpoint"] == pytest.approx(target, abs=1e-6)
            assert st["reason"] is None and st["transports"][0]["state"] == "active"

    run(body())


def test_estop_freezes_setpoints_and_clear_keeps_the_job(tetherd: StartDaemon) -> None:
    daemon = tetherd()

    async def body() -> None:
        async with await Client.connect(daemon.socket_path) as client:
            await start_job(client, long_program("estopped"), "estopped")
            st = await running_with_progress(client, 0.05)
            assert any(velocities(st)), "the job should be moving when the e-stop comes"

            sent = time.monotonic()
            reply = await client.call("estop", {"reason": "operator pressed the button"})
            replied = time.monotonic()
            # The reply says when the core cut the drives, on this host's monotonic clock: after the request left.
            assert sent <= reply.pop("cut_at_s") <= replied
            assert reply == {"state": "estop", "previous": "running"}
            held = await held_still(client)
            st = held[-1]
            assert st["state"] == "estop" and st["reason"] == "operator pressed the button"
            assert sorted(st["allowed"]) == ["clear", "estop"]

            for event in ("start", "resume", "reverse"):
                error = await refused(client, event)
                assert error.code == ErrorCode.ILLEGAL_TRANSITION and error.data["state"] == "estop", error
            await held_still(client, samples=2)

            assert await client.call("clear") == {"state": "ready", "previous": "estop"}
            st = await status(client)
            assert st["state"] == "ready" and st["reason"] is None
            assert st["job"] is not None and st["job"]["name"] == "estopped", "clear lost the job"
            assert setpoints(st) == setpoints(held[-1]), "clear moved the axes"

            assert await client.call("start") == {"state": "running", "previous": "ready"}
            await until(lambda: status(client), lambda s: any(velocities(s)), timeout=5, what="motion after start")
            await client.call("stop")
            st = await wait_state(client, "idle")
            assert st["job"] is None

    run(body())


def test_speed_factor_is_capped_and_validated(tetherd: StartDaemon) -> None:
    daemon = tetherd()

    async def body() -> None:
        async with await Client.connect(daemon.socket_path) as client:
            await start_job(client, long_program("speeds", swings=4), "speeds")
            await running_with_progress(client, 0.02)

            reply = await client.call("set", {"path": "speed_factor", "value": 0.5})
            assert reply == {"path": "speed_factor", "value": 0.5}
            st = await until(lambda: status(client), lambda s: s["job"]["rate"] == pytest.approx(0.5, abs=1e-6),
                             timeout=5, what="the path rate to settle at 0.5")
            assert st["job"]["speed_factor"] == 0.5

            reply = await client.call("set", {"path": "speed_factor", "value": 100})
            st = await status(client)
            cap = st["planner"]["rate_cap"]
            assert 1.0 <= cap < 100
            assert reply == {"path": "speed_factor", "value": cap}, f"expected the factor capped at {cap}"
            assert st["job"]["speed_factor"] == cap

            for bad in (0, -1, "fast", True, None, [2]):
                error = await refused(client, "set", {"path": "speed_factor", "value": bad})
                assert error.code == ErrorCode.INVALID_PARAMS, (bad, error)
                assert error.data["field"] == "value", (bad, error.data)
                assert "speed" in error.message, (bad, error.message)
            assert (await status(client))["job"]["speed_factor"] == cap, "a refused value changed the factor"

            # At the capped speed the job still runs within the limits: it ends normally, without a fault.
            st = await until(lambda: status(client), lambda s: s["state"] != "running", timeout=15,
                             what="the job to end at the capped speed")
            assert st["state"] == "idle" and st["reason"] is None, f"the job ended {st['state']}: {st['reason']}"

    run(body())


# ----- 9: settings -------------------------------------------------------------------------------------------


def test_reload_refuses_invalid_settings_and_keeps_the_old(tetherd: StartDaemon) -> None:
    daemon = tetherd()
    good = daemon.settings_text()
    path = str(daemon.settings_path)

    async def body() -> None:
        async with await Client.connect(daemon.socket_path) as client:
            before = await client.call("settings.get")
            loaded_at = (await status(client))["settings"]["loaded_at"]

            bad_rate = good.replace("rate_hz = 250", "rate_hz = 5000")
            assert bad_rate != good
            for text, bad_field in [
                (good + "\n[loop\nrate_hz = 1\n", ""),
                (bad_rate, "loop.rate_hz"),
                (good.replace("[loop]", "[loop]\nrate_hzz = 300"), "loop.rate_hzz"),
                (good.replace('level = "INFO"', "") + '\n[logging]\nlevel = "LOUD"\n', "logging.level"),
            ]:
                daemon.write_settings(text)
                error = await refused(client, "reload")
                assert error.code == ErrorCode.INVALID_SETTINGS, error
                assert error.data["file"] == path and path in error.message, error
                fields = [e["field"] for e in error.data["errors"]]
                assert bad_field in fields, (bad_field, error.data)
                if bad_field:
                    assert bad_field in error.message, error.message
                else:
                    assert "TOML" in error.message, error.message
                st = await status(client)
                assert st["settings"]["last_error"] is not None and path in st["settings"]["last_error"]
                if bad_field:
                    assert bad_field in st["settings"]["last_error"]
                assert st["settings"]["loaded_at"] == loaded_at
                assert st["loop"]["rate_hz"] == 250
                assert await client.call("settings.get") == before, "a refused reload changed the settings"

            # A valid change of a live field goes through and clears the error.
            daemon.write_settings(good.replace('[machine]', '[logging]\nlevel = "DEBUG"\n\n[machine]'))
            await client.call("reload")  # (`changed` may be empty: the file watcher may have been first)
            current = await client.call("settings.get")
            assert current["settings"]["logging"]["level"] == "DEBUG"
            # (transports: see test_reload_under_sim_keeps_the_simulated_transports)
            unchanged = ("machine", "loop", "server", "planner", "axes")
            assert {k: current["settings"][k] for k in unchanged} == {k: before["settings"][k] for k in unchanged}
            st = await status(client)
            assert st["settings"]["last_error"] is None and st["settings"]["loaded_at"] > loaded_at

    run(body())


def test_reload_of_idle_only_field_is_busy_during_a_job(tetherd: StartDaemon) -> None:
    daemon = tetherd()
    good = daemon.settings_text()

    async def body() -> None:
        async with await Client.connect(daemon.socket_path) as client:
            await start_job(client, long_program("busy"), "busy")
            daemon.write_settings(good.replace("rate_hz = 250", "rate_hz = 200"))
            error = await refused(client, "reload")
            assert error.code == ErrorCode.BUSY, error
            # (exactly ["loop.rate_hz"] once the --sim reload bug is fixed; see the test after this one)
            assert "loop.rate_hz" in error.data["fields"], error.data
            assert "loop.rate_hz" in error.message and "running" in error.message, error.message
            st = await status(client)
            assert st["state"] == "running" and st["loop"]["rate_hz"] == 250
            assert "loop.rate_hz" in (st["settings"]["last_error"] or "")
            assert (await client.call("settings.get"))["settings"]["loop"]["rate_hz"] == 250

            # `set` on the same field is refused the same way.
            error = await refused(client, "set", {"path": "loop.rate_hz", "value": 200})
            assert error.code == ErrorCode.BUSY and "loop.rate_hz" in error.message, error

            # A live field may change mid-job.
            assert await client.call("set", {"path": "logging.level", "value": "WARNING"}) == \
                {"path": "logging.level", "value": "WARNING"}
            assert (await status(client))["state"] == "running"

            await client.call("stop")
            await wait_state(client, "idle")
            await client.call("reload")
            st = await until(lambda: status(client), lambda s: s["loop"]["rate_hz"] == 200, timeout=5,
                             what="the loop to run at the reloaded 200 Hz")
            assert st["loop"]["period_us"] == pytest.approx(5000)
            assert st["settings"]["last_error"] is None
            assert (await client.call("settings.get"))["settings"]["loop"]["rate_hz"] == 200

    run(body())


def test_reload_under_sim_keeps_the_simulated_transports(tetherd: StartDaemon) -> None:
    """`tetherd --sim` replaces every transport by the simulator; a reload must not bring the file's back.

    Otherwise every reload sees `transports` as changed: a reload (SIGHUP, a file edit) of nothing but a live
    field is refused as BUSY during a job, and when idle it rebuilds the machine on the file's transports, i.e.
    on the real hardware of a real machine's settings.
    """
    daemon = tetherd()
    good = daemon.settings_text()

    async def body() -> None:
        async with await Client.connect(daemon.socket_path) as client:
            before = await client.call("settings.get")
            transports = before["settings"]["transports"]
            # The relay runs against its protocol simulator; the extruder's drive has none, so it is the sim model.
            assert transports["winches"]["kind"] == "arduino_uart"
            assert transports["winches"]["options"]["port"] != "/dev/ttyACM0"
            assert transports["extruder"] == {"kind": "sim", "options": {}}
            try:
                # A loaded job is enough to make the machine not idle.
                await client.call("load", {"program": long_program("live reload"), "name": "live reload"})
                daemon.write_settings(good.replace("[machine]", '[logging]\nlevel = "DEBUG"\n\n[machine]'))
                result = await client.call("reload")
                assert set(result["changed"]) <= {"logging.level"}, result
                current = await client.call("settings.get")
                assert current["settings"]["logging"]["level"] == "DEBUG"
                assert current["settings"]["transports"] == before["settings"]["transports"]
            finally:
                await client.call("stop")
                await wait_state(client, "idle")
            daemon.write_settings(good)
            await client.call("reload")
            result = await client.call("reload")  # the file is as at start-up (bar the level): nothing changes
            assert result["changed"] == [], result
            current = await client.call("settings.get")
            assert current["settings"]["transports"] == before["settings"]["transports"], \
                "the reload replaced the simulated transports with the file's"

    run(body())


def test_subscriptions_keep_sampling_after_a_structural_reload(tetherd: StartDaemon) -> None:
    """A reload that rebuilds the machine (an axis limit changed, idle) must not leave subscribers on the old one."""
    daemon = tetherd()
    good = daemon.settings_text()
    slower = good.replace("max_speed_mm_s = 400.0", "max_speed_mm_s = 390.0", 1)
    assert slower != good

    async def body() -> None:
        async with await Client.connect(daemon.socket_path) as client:
            sub = await client.subscribe(["setpoints"], rate_hz=50)
            first = await asyncio.wait_for(anext(sub), 5)
            daemon.write_settings(slower)
            await client.call("reload")
            assert (await client.call("settings.get"))["settings"]["axes"]["cable1"]["max_speed_mm_s"] == 390
            ticks_now = (await status(client))["loop"]["ticks"]
            await start_job(client, short_program("after rebuild"), "after rebuild")
            await wait_state(client, "idle")
            target = (await status(client))["axes"][0]["setpoint"]
            # Skip what was queued before; the newest samples must show the new machine's ticks and position.
            note = await until(lambda: asyncio.wait_for(anext(sub), 5), lambda n: n.sample["tick"] > ticks_now,
                               timeout=3, what="a setpoints sample from after the reload", interval=0)
            assert note.sample["tick"] > first.sample["tick"]
            await until(lambda: asyncio.wait_for(anext(sub), 5), lambda n: n.sample["position"][0] == target,
                        timeout=3, what=f"the setpoints topic to show cable1 at {target}", interval=0)
            await sub.close()

    run(body())


def test_sighup_reloads_the_settings(tetherd: StartDaemon) -> None:
    daemon = tetherd()

    async def body() -> None:
        async with await Client.connect(daemon.socket_path) as client:
            loaded_at = (await status(client))["settings"]["loaded_at"]
            daemon.send_signal(signal.SIGHUP)  # the file is unchanged: only the signal can cause a reload
            st = await until(lambda: status(client), lambda s: s["settings"]["loaded_at"] > loaded_at, timeout=5,
                             what="SIGHUP to reload the settings")
            assert st["settings"]["last_error"] is None
        assert daemon.wait_for_log(r"settings reloaded \(SIGHUP\)"), daemon.stderr_tail()

    run(body())


def test_editing_the_settings_file_reloads_it(tetherd: StartDaemon) -> None:
    daemon = tetherd()
    good = daemon.settings_text()

    async def body() -> None:
        async with await Client.connect(daemon.socket_path) as client:
            assert (await client.call("settings.get"))["settings"]["machine"]["name"] == "printer9"
            daemon.write_settings(good.replace('name = "printer9"', 'name = "printer9-edited"'))
            st = await until(lambda: status(client), lambda s: s["machine"] == "printer9-edited", timeout=5,
                             what="the edited file to be reloaded", interval=0.05)
            assert st["settings"]["last_error"] is None
            # An edit that breaks the file is refused and reported, and the machine keeps its settings.
            daemon.write_settings(good.replace("rate_hz = 250", "rate_hz = 5000"))
            st = await until(lambda: status(client), lambda s: s["settings"]["last_error"] is not None, timeout=5,
                             what="the broken edit to be reported", interval=0.05)
            assert "loop.rate_hz" in st["settings"]["last_error"]
            assert st["machine"] == "printer9-edited" and st["loop"]["rate_hz"] == 250

    run(body())


# ----- 10-12: process lifecycle ------------------------------------------------------------------------------


def test_sigterm_during_a_job_pauses_it_and_the_next_tetherd_resumes_it(tetherd: StartDaemon,
                                                                        tmp_path: Path) -> None:
    """`systemctl restart` or a UPS-triggered shutdown mid-print loses nothing: the job pauses on its path,
    its journal stays, and the next tetherd offers it to `resume`."""
    from tests.test_gcode_journal import journaled_printer, spiral

    (tmp_path / "spiral.gcode").write_text(spiral()[0], encoding="utf-8")
    settings = journaled_printer(tmp_path)
    daemon = tetherd(config_text=settings)

    async def first() -> None:
        async with await Client.connect(daemon.socket_path) as client:
            await client.call("load", {"path": str(tmp_path / "spiral.gcode")})
            await client.call("start")
            await running_with_progress(client, 0.1)
            daemon.exit_expected = True
            daemon.send_signal(signal.SIGTERM)
            rc = await asyncio.to_thread(daemon.wait_exit, 15)
            assert rc == 0, daemon.stderr()

    run(first())
    log = daemon.stderr()
    assert not os.path.exists(daemon.socket_path), "the socket file was left behind"
    assert "pause: running -> paused" in log, f"the job was not paused on its path:\n{log}"
    assert "e-stop" not in log and "Traceback" not in log, log
    assert (tmp_path / "journal").exists(), "the journal was deleted"

    again = tetherd(config_text=settings)

    async def second() -> None:
        async with await Client.connect(again.socket_path) as client:
            st = await status(client)
            assert st["state"] == "ready" and st["interrupted"] and "spiral" in st["interrupted"], st
            await client.call("resume")
            st = await wait_state(client, "running")
            assert st["job"]["progress"] > 0.05  # continued, not from the start

    run(second())


def test_stale_socket_file_is_replaced(tetherd: StartDaemon) -> None:
    # A short folder of its own: AF_UNIX paths end at 107 bytes, and tmp_path can be longer.
    path = os.path.join(tempfile.mkdtemp(prefix="stale", dir="/tmp"), "s.sock")
    leftover = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    leftover.bind(path)
    leftover.close()  # the file stays, nobody listens: what a crashed daemon leaves behind
    assert os.path.exists(path)

    daemon = tetherd(socket_path=path)

    async def body() -> None:
        async with await Client.connect(path) as client:
            assert (await status(client))["state"] == "idle"

    run(body())
    assert daemon.wait_for_log("stale socket"), daemon.stderr_tail()


def test_second_daemon_on_the_same_socket_is_refused(tetherd: StartDaemon) -> None:
    first = tetherd()

    async def body() -> None:
        async with await Client.connect(first.socket_path) as client:
            ticks = (await status(client))["loop"]["ticks"]
            started = time.monotonic()
            second = tetherd(socket_path=first.socket_path, wait=False)
            second.exit_expected = True
            rc = await asyncio.to_thread(second.wait_exit, 10)
            took = time.monotonic() - started
            assert rc != 0, second.stderr()
            assert first.socket_path in second.stderr(), second.stderr()
            assert took < 10
            # The first keeps serving: the same connection, a new connection, and its socket file is still there.
            assert os.path.exists(first.socket_path)
            st = await status(client)
            assert st["loop"]["ticks"] > ticks
        async with await Client.connect(first.socket_path) as client:
            assert (await status(client))["state"] == "idle"

    run(body())

