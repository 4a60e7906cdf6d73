"""Socket activation: tetherd serves the listening socket it is passed (LISTEN_FDS / LISTEN_PID, fd 3), and binds
its own socket (0660, the configured group) otherwise."""

from __future__ import annotations

import grp
import os
import shutil
import signal
import socket
import stat
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path

import pytest

from tests.e2e_util import PRINTER9, Daemon, DaemonFactory, StartDaemon, rpc_sync
from tether.daemon.activation import FIRST_FD, ActivationError, passed_socket
from tether.daemon.settings import load_settings

pytestmark = pytest.mark.slow


#: A launcher doing what systemd does: the socket at fd 3, LISTEN_PID naming the process that then runs tetherd.
PASS_FD = ("import os, sys; os.dup2(int(sys.argv[1]), 3); "
           "os.environ.update(LISTEN_FDS='1', LISTEN_PID=str(os.getpid())); os.execv(sys.argv[2], sys.argv[2:])")


def listening(path: str) -> socket.socket:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.bind(path)
    sock.listen()
    return sock


def test_variables_for_another_process_are_ignored_and_removed() -> None:
    env = {"LISTEN_PID": str(os.getpid() + 1), "LISTEN_FDS": "1", "LISTEN_FDNAMES": "tether"}
    assert passed_socket(env) is None
    assert env == {}


def test_more_than_one_passed_socket_is_an_error() -> None:
    with pytest.raises(ActivationError, match="LISTEN_FDS=2"):
        passed_socket({"LISTEN_PID": str(os.getpid()), "LISTEN_FDS": "2"})


def test_a_passed_socket_that_is_not_listening_is_an_error(tmp_path: Path) -> None:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.bind(str(tmp_path / "s.sock"))
    saved = os.dup(FIRST_FD) if _is_open(FIRST_FD) else None
    os.dup2(sock.fileno(), FIRST_FD)
    try:
        with pytest.raises(ActivationError, match="not listening"):
            passed_socket({"LISTEN_PID": str(os.getpid()), "LISTEN_FDS": "1"})
    finally:
        if saved is None:
            os.close(FIRST_FD)
        else:
            os.dup2(saved, FIRST_FD)
            os.close(saved)
        sock.close()


def _is_open(fd: int) -> bool:
    try:
        os.fstat(fd)
    except OSError:
        return False
    return True


def _serves_then_stops_leaving_the_socket(daemon: Daemon, path: str) -> None:
    reply = rpc_sync(path, "status", timeout=10)
    assert reply["result"]["machine"] == "printer9"
    assert daemon.wait_for_log("serving the socket systemd passed")
    daemon.exit_expected = True
    daemon.send_signal(signal.SIGTERM)
    assert daemon.wait_exit(20) == 0
    # The socket file belongs to the socket unit: it stays for the next start.
    assert stat.S_ISSOCK(os.stat(path).st_mode)


def test_tetherd_serves_a_hand_passed_socket(tetherd: StartDaemon, tmp_path: Path) -> None:
    path = str(tmp_path / "passed.sock")
    sock = listening(path)
    launcher = [sys.executable, "-c", PASS_FD, str(sock.fileno())]
    daemon = tetherd(prefix=launcher, pass_fds=(sock.fileno(),), socket_path=str(tmp_path / "unused.sock"),
                     wait=False)
    sock.close()  # only the daemon holds it now, as after systemd hands it over
    _serves_then_stops_leaving_the_socket(daemon, path)
    assert not os.path.exists(tmp_path / "unused.sock"), "tetherd bound its own socket beside the passed one"


@pytest.mark.skipif(shutil.which("systemd-socket-activate") is None,
                    reason="systemd-socket-activate is not installed (.ci/run installs it)")
def test_tetherd_under_systemd_socket_activate(tetherd: StartDaemon, tmp_path: Path) -> None:
    path = str(tmp_path / "activated.sock")
    # systemd-socket-activate listens, and starts tetherd with the socket when the first client connects.
    daemon = tetherd(prefix=["systemd-socket-activate", "--listen", path], wait=False,
                     socket_path=str(tmp_path / "unused.sock"))
    deadline = time.monotonic() + 10
    while not os.path.exists(path):
        assert time.monotonic() < deadline and daemon.alive(), daemon.stderr_tail()
        time.sleep(0.02)
    _serves_then_stops_leaving_the_socket(daemon, path)


def test_own_socket_is_0660_with_the_configured_group(tmp_path: Path) -> None:
    group = grp.getgrgid(65534 if _has_gid(65534) else os.getgid())
    config = PRINTER9.read_text() + f'\n[server]\nsocket_group = "{group.gr_name}"\n'
    factory = DaemonFactory(tmp_path)
    try:
        daemon = factory.start(config_text=config)
        info = os.stat(daemon.socket_path)
        assert stat.S_IMODE(info.st_mode) == 0o660
        assert info.st_gid == group.gr_gid
    finally:
        assert factory.close() == []


def _has_gid(gid: int) -> bool:
    try:
        grp.getgrgid(gid)
    except KeyError:
        return False
    return True


def test_a_socket_group_that_does_not_exist_is_a_settings_error(tmp_path: Path) -> None:
    config = tmp_path / "t.toml"
    config.write_text(PRINTER9.read_text() + '\n[server]\nsocket_group = "no-such-group-here"\n')
    result = subprocess.run([sys.executable, "-m", "tether.daemon.main", "--sim", "--config", str(config),
                             "--socket", str(tmp_path / "s.sock")], capture_output=True, text=True, timeout=30)
    assert result.returncode == 2
    assert "server.socket_group" in result.stderr and "no group 'no-such-group-here'" in result.stderr


def test_a_socket_group_the_daemon_may_not_give_its_socket_to_exits_2_and_leaves_no_socket() -> None:
    """As a user outside ``server.socket_group`` (or under a system call filter that forbids chown), tetherd exits
    2 naming the setting, with no traceback, and removes the socket file it had bound."""
    group = grp.getgrgid(0)  # root's group: nobody is not in it
    if os.geteuid() != 0 and group.gr_gid in os.getgroups():
        pytest.skip("this user is in group 0, so it may give its socket to it")
    # Outside pytest's own temporary folders, which only root may enter: the daemon may run as nobody here.
    folder = Path(tempfile.mkdtemp(prefix="tether-group-"))
    try:
        folder.chmod(0o777)
        config = folder / "t.toml"
        config.write_text(PRINTER9.read_text() + f'\n[server]\nsocket_group = "{group.gr_name}"\n')
        config.chmod(0o644)
        path = folder / "s.sock"
        load_settings(config)  # imports its plugins here: nobody may not read this Python's own modules
        code, stderr = _main_as_nobody(["--config", str(config), "--socket", str(path)])
        assert code == 2, stderr
        assert "server.socket_group" in stderr and f"gid {group.gr_gid}" in stderr and "Traceback" not in stderr
        assert not path.exists(), "the socket file outlived the failed start"
    finally:
        shutil.rmtree(folder)


def _main_as_nobody(argv: list[str]) -> tuple[int, str]:
    """tetherd's main in a forked child, as nobody when the tests run as root; its exit code and stderr."""
    import tether.daemon.tetherd  # noqa: F401 (main imports it late; nobody may not read this Python's modules)
    from tether.daemon.main import main

    read, write = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: never returns into pytest
        code = 99
        try:
            os.dup2(write, 2)
            sys.stderr = open(2, "w", buffering=1, closefd=False)  # noqa: SIM115 (the child exits, closing it)
            if os.geteuid() == 0:
                os.setgroups([])
                os.setgid(65534)
                os.setuid(65534)
            code = main(argv)
        except BaseException:
            traceback.print_exc()
        finally:
            os._exit(code)
    os.close(write)
    with os.fdopen(read, errors="replace") as out:
        stderr = out.read()
    _, status = os.waitpid(pid, 0)
    return os.waitstatus_to_exitcode(status), stderr
