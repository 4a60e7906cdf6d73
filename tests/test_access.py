"""Access control: the kernel's peer credentials on every connection, read-only and control peers from the
settings, a typed error for a refused call; limits on connections and on the request rate per connection."""

from __future__ import annotations

import asyncio
import grp
import math
import os
import pwd
import socket
import time
from typing import Any

import pytest

from tests.e2e_util import (
    Daemon,
    RawConn,
    StartDaemon,
    error_of,
    long_program,
    printer9_sweep_text,
    rpc_sync,
    run,
    until,
)
from tests.peer_util import NOBODY, as_user, calls, needs_root, start_shared
from tether.daemon.access import AccessPolicy, Peer, allows
from tether.daemon.settings import SettingsError, parse_settings
from tether.protocol.errors import ErrorCode
from tether.protocol.messages import METHODS

# ----- credentials and the policy ------------------------------------------------------------------------------


def test_peer_credentials_come_from_the_kernel() -> None:
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
    with a, b:
        peer = Peer.of(a)
    assert (peer.pid, peer.uid, peer.gid) == (os.getpid(), os.getuid(), os.getgid())
    assert peer.groups >= {os.getgid(), *os.getgroups()}


def policy(**server: Any) -> AccessPolicy:
    settings = parse_settings({"server": server, "axes": {"x": {"kind": "linear", "min_mm": 0.0, "max_mm": 1.0,
                                                                "max_speed_mm_s": 1.0, "max_accel_mm_s2": 1.0}}})
    return AccessPolicy.from_settings(settings.server)


def peer(uid: int, *groups: int) -> Peer:
    return Peer(pid=1234, uid=uid, gid=groups[0] if groups else uid, groups=frozenset(groups or (uid,)))


def test_root_and_the_daemons_own_user_always_have_control() -> None:
    strict = policy(others="none")
    assert strict.level(peer(0)) == "control"
    assert strict.level(peer(os.getuid())) == "control"
    assert strict.level(peer(4242)) == "none"


def test_users_and_groups_by_name_or_number() -> None:
    root_group = grp.getgrgid(0).gr_name
    p = policy(control_users=["4242"], control_groups=["4343"], read_users=["4444"], read_groups=[root_group],
               others="none")
    assert p.level(peer(4242)) == "control"
    assert p.level(peer(5000, 5000, 4343)) == "control"  # a supplementary group counts
    assert p.level(peer(4444)) == "read"
    assert p.level(peer(5000, 5000, 0)) == "read"
    assert p.level(peer(5000)) == "none"
    assert policy().level(peer(5000)) == "read"  # others = "read" by default: named peers get more, never less


def test_every_method_names_its_access_and_read_cannot_move_anything() -> None:
    moving = {"load", "start", "pause", "resume", "reverse", "stop", "estop", "clear", "set", "reload",
              "calibrate.tension", "calibrate.release"}  # the cables pulled in torque mode, and let go
    for name, spec in METHODS.items():
        assert allows("control", spec.access)
        assert allows("read", spec.access) == (name not in moving), name
        assert not allows("none", spec.access)


@pytest.mark.parametrize("field", ["control_users", "read_users"])
def test_an_unknown_user_is_a_settings_error_naming_the_field(field: str) -> None:
    with pytest.raises(SettingsError) as info:
        policy(**{field: ["no-such-user-here"]})
    assert info.value.errors[0][0] == f"server.{field}.0" or info.value.errors[0][0] == f"server.{field}"
    assert "no user 'no-such-user-here'" in str(info.value)


def test_an_unknown_group_is_a_settings_error() -> None:
    with pytest.raises(SettingsError, match=r"server\.control_groups.*no group 'no-such-group-here'"):
        policy(control_groups=["no-such-group-here"])


# ----- end to end, as another user -------------------------------------------------------------------------------

READ_CALLS: list[tuple[str, dict[str, Any]]] = [("ping", {}), ("status", {}), ("settings.get", {}), ("schema", {}),
                                                 ("subscribe", {"topics": ["status"], "rate_hz": 20})]
CONTROL_CALLS: list[tuple[str, dict[str, Any]]] = [
    ("load", {"program": long_program("refused")}), ("start", {}), ("pause", {}), ("stop", {}),
    ("estop", {"reason": "not yours"}), ("clear", {}), ("set", {"path": "speed_factor", "value": 2.0}),
    ("set", {"path": "logging.level", "value": "DEBUG"}), ("reload", {}),
    ("load", {"path": 42, "bogus": True})]  # refused before its params are even looked at


@needs_root
@pytest.mark.slow
def test_a_read_only_peer_may_query_and_subscribe_but_moves_nothing(tetherd: StartDaemon) -> None:
    daemon = start_shared(tetherd, 'control_groups = ["20"]')
    path = daemon.socket_path
    replies = as_user(NOBODY, NOBODY, [NOBODY], lambda: calls(path, READ_CALLS + CONTROL_CALLS))
    for (method, _), reply in zip(READ_CALLS, replies[:len(READ_CALLS)], strict=True):
        assert "result" in reply, f"{method}: {reply}"
    for (method, _), reply in zip(CONTROL_CALLS, replies[len(READ_CALLS):], strict=True):
        error = error_of(reply)
        assert error["code"] == ErrorCode.FORBIDDEN, f"{method}: {reply}"
        assert error["data"] == {"method": method, "needs": "control", "access": "read", "uid": NOBODY}
        assert "uid 65534" in error["message"] and "server.control_users" in error["message"]
    st = rpc_sync(path, "status")["result"]
    assert st["state"] == "idle" and st["job"] is None and st["reason"] is None
    assert rpc_sync(path, "settings.get")["result"]["settings"]["logging"]["level"] == "INFO"
    # Refusals are logged once per connection, naming who asked.
    assert daemon.wait_for_log(r"refused load for uid 65534 \(nobody\)")
    assert daemon.stderr().count("refused ") == 1


@needs_root
@pytest.mark.slow
def test_a_control_group_may_move_the_machine(tetherd: StartDaemon) -> None:
    daemon = start_shared(tetherd, 'control_groups = ["20"]')
    path = daemon.socket_path
    # nobody with dialout (gid 20) among its supplementary groups: SO_PEERGROUPS tells the daemon.
    replies = as_user(NOBODY, NOBODY, [NOBODY, 20], lambda: calls(path, [
        ("load", {"program": long_program("allowed")}), ("start", {})]))
    assert replies[1]["result"] == {"state": "running", "previous": "ready"}
    rpc_sync(path, "estop", {"reason": "test over"})


@needs_root
@pytest.mark.slow
def test_others_none_refuses_even_status_and_a_reload_applies_at_once(tetherd: StartDaemon) -> None:
    daemon = start_shared(tetherd, 'others = "read"')
    path = daemon.socket_path
    assert "result" in as_user(NOBODY, NOBODY, [NOBODY], lambda: calls(path, [("status", {})]))[0]
    daemon.write_settings(daemon.settings_text().replace('others = "read"', 'others = "none"'))
    assert "result" in rpc_sync(path, "reload")
    reply = as_user(NOBODY, NOBODY, [NOBODY], lambda: calls(path, [("status", {})]))[0]
    assert error_of(reply)["code"] == ErrorCode.FORBIDDEN
    assert error_of(reply)["data"]["access"] == "none"
    # Root, the same settings: control.
    assert rpc_sync(path, "start")["error"]["code"] == ErrorCode.ILLEGAL_TRANSITION


@needs_root
def test_a_user_outside_the_socket_group_cannot_even_connect(tetherd: StartDaemon) -> None:
    daemon = start_shared(tetherd, "")
    other = pwd.getpwnam("daemon")  # not in nogroup: the 0660 socket keeps it out before tetherd is asked
    with pytest.raises(AssertionError, match="PermissionError"):
        as_user(other.pw_uid, other.pw_gid, [other.pw_gid], lambda: calls(daemon.socket_path, [("ping", {})]))


# ----- limits ----------------------------------------------------------------------------------------------------


def limited(tetherd: StartDaemon, server: str) -> Daemon:
    return tetherd(config_text=printer9_sweep_text() + f"\n[server]\n{server}\n")


@pytest.mark.slow
def test_requests_over_the_rate_get_busy_but_estop_always_goes_through(tetherd: StartDaemon) -> None:
    daemon = limited(tetherd, "max_requests_per_s = 20.0\nrequest_burst = 10")

    async def scenario() -> None:
        flood = await RawConn.open(daemon.socket_path)
        other = await RawConn.open(daemon.socket_path)
        sent = time.monotonic()
        await flood.send(b"".join(b'{"jsonrpc":"2.0","id":%d,"method":"ping"}\n' % i for i in range(60)))
        replies = [await flood.recv_reply() for _ in range(60)]
        elapsed = time.monotonic() - sent
        ok = [r for r in replies if "result" in r]
        busy = [error_of(r) for r in replies if "error" in r]
        # The burst, plus what refilled (20/s) while the daemon worked through them.
        assert 10 <= len(ok) <= 10 + math.ceil(20 * elapsed), f"{len(ok)} of 60 pings in {elapsed:.3f} s"
        assert busy and all(e["code"] == ErrorCode.BUSY and e["data"] == {"max_requests_per_s": 20.0}
                            for e in busy)
        assert "20/s" in busy[0]["message"] and "estop is never limited" in busy[0]["message"]
        # The other connection has its own bucket; an estop on the flooded one still lands.
        assert "result" in await other.call("ping")
        reply = await flood.call("estop", {"reason": "over the rate, still stops"})
        assert reply["result"]["state"] == "estop"
        await asyncio.sleep(0.6)  # the bucket refills at 20/s
        assert "result" in await flood.call("clear")
        for conn in (flood, other):
            await conn.close()

    run(scenario())


@pytest.mark.slow
def test_connections_over_the_limit_are_refused_with_busy(tetherd: StartDaemon) -> None:
    daemon = limited(tetherd, "max_connections = 3")

    async def scenario() -> None:
        conns = [await RawConn.open(daemon.socket_path) for _ in range(3)]
        for conn in conns:
            assert "result" in await conn.call("ping")
        extra = await RawConn.open(daemon.socket_path)
        refused = error_of(await extra.recv())
        assert refused["code"] == ErrorCode.BUSY and "too many connections (limit 3)" in refused["message"]
        await conns.pop().close()
        replacement = await until(lambda: _ping_fresh(daemon.socket_path), lambda r: "result" in r, timeout=5,
                                  what="a connection once one was closed")
        assert replacement["result"]["monotonic_s"] > 0
        for conn in [*conns, extra]:
            await conn.close()

    run(scenario())


async def _ping_fresh(path: str) -> dict[str, Any]:
    conn = await RawConn.open(path)
    try:
        return await conn.exchange(b'{"jsonrpc":"2.0","id":1,"method":"ping"}\n')
    finally:
        await conn.close()
