"""The installed service under a real systemd: a container (systemd-nspawn --boot) over a throwaway overlay of this
machine's own root, with systemd as its PID 1. Inside it, `make install` and the README's steps, then tetherd.socket
started, a member of the tether group connects, a G-code job from examples/ runs, the service is killed mid-job,
systemd restarts it, the job resumes from its journal, and everything stops cleanly. tetherd@ runs beside it with
`server.socket_group` set. Nothing of the container outlives the test: its root's changes live in a tmpfs."""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shlex
import shutil
import signal
import subprocess
import sys
import time
import tomllib
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.e2e_util import REPO, rpc_sync

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]

VERSION = f"{sys.version_info.major}.{sys.version_info.minor}"
#: ProtectHome= and PrivateTmp= hide these from the service: its Python and tether cannot live there.
HIDDEN_FROM_SERVICE = (Path("/root"), Path("/home"), Path("/run/user"), Path("/tmp"), Path("/var/tmp"))
#: Where the container sees the repository and the test venv's packages (bound read-only), and the service's venv.
SRC, DEPS, VENV = "/opt/tether-src", "/opt/tether-deps", "/opt/tether"
CLEAN_PATH = "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin"
BOOT_TIMEOUT_S = 90.0


def service_python() -> Path | None:
    """An interpreter of this test's Python version that the sandboxed service can run."""
    for candidate in (Path(sys.base_prefix) / "bin" / f"python{VERSION}", Path(f"/usr/bin/python{VERSION}")):
        real = candidate.resolve()
        if real.is_file() and not any(real.is_relative_to(hidden) for hidden in HIDDEN_FROM_SERVICE):
            return candidate
    return None


def missing() -> str | None:
    if os.geteuid() != 0:
        return "systemd-nspawn needs root"
    for tool, package in (("systemd-nspawn", "systemd-container"), ("nsenter", "util-linux"),
                          ("setpriv", "util-linux"), ("make", "make")):
        if shutil.which(tool) is None:
            return f"{tool} is not installed (package {package}; .ci/run installs systemd-container)"
    if not any(Path(p).is_file() for p in ("/lib/systemd/systemd", "/usr/lib/systemd/systemd")):
        return "this machine's root has no systemd to boot"
    if service_python() is None:
        return (f"no Python {VERSION} outside {', '.join(map(str, HIDDEN_FROM_SERVICE))} for the sandboxed "
                f"service (the test runs {sys.base_prefix})")
    return None


class Container:
    """A booted container: ``sh`` runs a shell command in it as root (or as ``user``)."""

    def __init__(self, leader: int) -> None:
        self.leader = leader

    def sh(self, command: str, user: str | None = None, check: bool = True,
           timeout: float = 60) -> subprocess.CompletedProcess[str]:
        if user is not None:  # the user's own groups, as at a login
            command = (f"exec setpriv --reuid={user} --regid=$(id -g {user}) --init-groups "
                       f"bash -c {shlex.quote(command)}")
        result = subprocess.run(["nsenter", f"--target={self.leader}", "--all", "bash", "-c", command],
                                capture_output=True, text=True, timeout=timeout,
                                env={"PATH": CLEAN_PATH, "LANG": "C.UTF-8"}, stdin=subprocess.DEVNULL)
        if check and result.returncode != 0:
            pytest.fail(f"in the container{f' as {user}' if user else ''}: {command}\nexit {result.returncode}\n"
                        f"{result.stdout[-3000:]}{result.stderr[-3000:]}\n{self.journal()}")
        return result

    def journal(self) -> str:
        units = self.sh("journalctl --no-pager -o cat -u 'tetherd*' | tail -n 60", check=False)
        return f"--- journal of tetherd*:\n{units.stdout}"

    def tetherctl(self, *args: str, user: str = "alice", check: bool = True) -> subprocess.CompletedProcess[str]:
        return self.sh(shlex.join([f"{VENV}/bin/tetherctl", *args]), user=user, check=check)

    def status(self, socket: str = "/run/tether/tether.sock") -> dict[str, Any]:
        """``status`` from the host, through the container's root (cheaper than a tetherctl each poll)."""
        reply = rpc_sync(f"/proc/{self.leader}/root{socket}", "status", timeout=30)
        assert "result" in reply, f"{reply}\n{self.journal()}"
        return dict(reply["result"])

    def wait_status(self, what: str, done: Callable[[dict[str, Any]], bool], timeout: float = 30) -> dict[str, Any]:
        seen: list[dict[str, Any]] = []

        def check() -> bool:
            seen.append(self.status())
            return done(seen[-1])

        self.wait_for(what, check, timeout,
                      lambda: f"last status: state {seen[-1]['state']}, job {seen[-1].get('job')}")
        return seen[-1]

    def wait_for(self, what: str, done: Callable[[], bool], timeout: float = 30,
                 detail: Callable[[], str] = lambda: "") -> None:
        deadline = time.monotonic() + timeout
        while not done():
            if time.monotonic() > deadline:
                pytest.fail(f"waited {timeout:g} s for {what}; {detail()}\n{self.journal()}")
            time.sleep(0.1)

    def edit(self, path: str, replacements: dict[str, str]) -> None:
        """Rewrite a file of the container in place: it keeps the owner and mode it has."""
        with open(f"/proc/{self.leader}/root{path}", "r+") as file:
            text = file.read()
            for old, new in replacements.items():
                assert text.count(old) == 1, f"{path} has {old!r} {text.count(old)} times"
                text = text.replace(old, new)
            file.seek(0)
            file.truncate()
            file.write(text)

    def nice(self, pid: str) -> int:
        return int(self.sh(f"cat /proc/{pid}/stat").stdout.rsplit(")", 1)[1].split()[16])

    def unit(self, name: str, *props: str) -> dict[str, str]:
        shown = self.sh(f"systemctl show {name} " + " ".join(f"-p {p}" for p in props)).stdout
        return dict(line.split("=", 1) for line in shown.splitlines())


def leader_of(nspawn: subprocess.Popen[bytes]) -> int | None:
    """The container's PID 1 (systemd), a child of systemd-nspawn, once it runs systemd."""
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            status = dict(line.split(":\t", 1) for line in (entry / "status").read_text().splitlines()
                          if ":\t" in line)
        except OSError:
            continue
        if (status.get("PPid") == str(nspawn.pid) and status.get("NSpid", "").split()[-1:] == ["1"]
                and status.get("Name") == "systemd"):
            return int(entry.name)
    return None


@contextlib.contextmanager
def overlay_of_root(folder: Path) -> Iterator[Path]:
    """This machine's root as the lower layer, changes in a tmpfs: writes in the container never reach the host."""
    folder.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "tmpfs", str(folder)], check=True)
    try:
        for name in ("upper", "work", "root"):
            (folder / name).mkdir()
        mounted = subprocess.run(["mount", "-t", "overlay", "overlay", "-o",
                                  f"lowerdir=/,upperdir={folder}/upper,workdir={folder}/work", str(folder / "root")],
                                 capture_output=True, text=True)
        if mounted.returncode != 0:
            pytest.skip(f"cannot mount an overlay of / for the container: {mounted.stderr.strip()}")
        try:
            yield folder / "root"
        finally:
            subprocess.run(["umount", str(folder / "root")], check=True)
    finally:
        subprocess.run(["umount", str(folder)], check=True)


@contextlib.contextmanager
def booted(root: Path, log: Path) -> Iterator[Container]:
    deps = Path(subprocess.run([sys.executable, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               capture_output=True, text=True, check=True).stdout.strip())
    argv = ["systemd-nspawn", "--quiet", "--register=no", f"--machine=tether-test-{uuid.uuid4().hex[:8]}",
            f"--directory={root}", "--private-network", f"--bind-ro={REPO}:{SRC}", f"--bind-ro={deps}:{DEPS}",
            # A controller's systemd may raise these limits for the unit's LimitNICE= and the realtime drop-in;
            # nspawn's own PID 1 may not (it lacks CAP_SYS_RESOURCE), so the container starts with what nspawn
            # could give it (where nspawn itself lacks CAP_SYS_RESOURCE, the limits stay as they were).
            "--rlimit=NICE=30", "--rlimit=RTPRIO=50", "--rlimit=MEMLOCK=infinity"]
    if not Path("/run/systemd/system").is_dir():  # no systemd on the host to ask for a scope: stay in ours
        argv.append("--keep-unit")
    # basic.target: sockets, timers and paths, none of the host's services (they would only cost time).
    argv += ["--boot", "--", "--unit=basic.target"]
    with log.open("wb") as out:
        nspawn = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + BOOT_TIMEOUT_S
        leader = None
        while leader is None and nspawn.poll() is None and time.monotonic() < deadline:
            leader = leader_of(nspawn)
            time.sleep(0.1)
        if leader is None:
            pytest.skip(f"systemd-nspawn could not boot this machine's root: {log.read_text(errors='replace')[-800:]}")
        container = Container(leader)
        state = ""
        while state not in ("running", "degraded") and nspawn.poll() is None and time.monotonic() < deadline:
            # Until the manager listens, systemctl cannot reach it ("offline"); then --wait waits for the boot.
            state = container.sh("systemctl is-system-running --wait", check=False, timeout=BOOT_TIMEOUT_S
                                 ).stdout.strip()
            time.sleep(0.1)
        if state not in ("running", "degraded"):
            pytest.skip(f"the container's systemd did not finish booting ({state or 'no answer'}): "
                        f"{log.read_text(errors='replace')[-800:]}")
        yield container
    finally:
        nspawn.send_signal(signal.SIGTERM)  # nspawn asks the container's systemd to power off
        try:
            nspawn.wait(30)
        except subprocess.TimeoutExpired:
            nspawn.kill()
            nspawn.wait(10)


@pytest.fixture
def container(tmp_path: Path) -> Iterator[Container]:
    reason = missing()
    if reason is not None:
        pytest.skip(reason)
    # One container at a time on this machine (they would share nspawn's cgroups when the host has no systemd).
    with open("/run/lock/tether-nspawn-test.lock" if Path("/run/lock").is_dir() else "/run/tether-nspawn-test.lock",
              "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        with overlay_of_root(tmp_path / "overlay") as root, booted(root, tmp_path / "nspawn.log") as booted_one:
            yield booted_one


def install(c: Container) -> None:
    """The README's installation, with the service's venv made from this test's packages instead of pip."""
    python = service_python()
    scripts = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    layout = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"]
    lines = [f"{python} -m venv --without-pip {VENV}",
             f"site=$({VENV}/bin/python -c 'import sysconfig; print(sysconfig.get_paths()[\"purelib\"])')",
             # tether's packages from the repository (as pip's editable install maps them), the rest from the venv
             f"printf '%s\\n' /opt/tether-lib {DEPS} > $site/tether.pth"]
    for package, folder in layout.items():
        target = Path("/opt/tether-lib", *package.split("."))
        lines += [f"mkdir -p {target.parent}", f"ln -s {SRC}/{folder} {target}"]
    for name, entry in scripts.items():
        module, function = entry.split(":")
        body = f"#!{VENV}/bin/python\nimport sys\nfrom {module} import {function}\nsys.exit({function}())\n"
        lines += [f"printf %s {shlex.quote(body)} > {VENV}/bin/{name}", f"chmod 0755 {VENV}/bin/{name}"]
    lines += [f"make -s -C {SRC} install BINDIR={VENV}/bin",  # the README's steps from here on
              "systemd-sysusers", "systemd-tmpfiles --create", "systemctl daemon-reload"]
    c.sh(" && ".join(lines))


def simulated(c: Container, unit: str) -> None:
    """A drop-in that runs the installed ExecStart with --sim (no winches on this machine)."""
    exec_start = next(line for line in c.sh(f"systemctl cat {unit}").stdout.splitlines()
                      if line.startswith("ExecStart="))
    command = exec_start.removeprefix("ExecStart=").replace("/tetherd ", "/tetherd --sim ", 1)
    c.sh(f"mkdir -p /etc/systemd/system/{unit}.d && printf '[Service]\\nExecStart=\\nExecStart=%s\\n' "
         f"{shlex.quote(command)} > /etc/systemd/system/{unit}.d/sim.conf")


def test_the_installed_service_runs_restarts_and_resumes_a_job(container: Container) -> None:
    c = container
    install(c)
    settings = c.sh("stat -c '%a %U:%G' /etc/tether /etc/tether/tether.toml").stdout.split("\n")
    assert settings[:2] == ["2750 root:tether", "640 root:tether"], "the service's group cannot read its settings"
    assert c.sh("stat -c '%a %U:%G' /var/lib/tether/programs").stdout.strip() == "3770 tether:tether"
    simulated(c, "tetherd.service")
    simulated(c, "tetherd@.service")
    # alice reaches the socket through group tether; she may move the machine because the settings name her. The
    # simulated relay's watchdogs get 5 s instead of 0.5 s: a loaded CI machine stalls processes that long.
    c.sh("useradd --no-create-home --groups tether alice")
    c.edit("/etc/tether/tether.toml", {"control_users = []": 'control_users = ["alice"]',
                                       "watchdog_ms = 500\n": "watchdog_ms = 5000\nrelay_heartbeat_timeout_s = 5.0\n"
                                                             "feedback_timeout_s = 5.0\n"})

    c.sh("systemctl start tetherd.socket")
    assert c.sh("stat -c '%a %U:%G' /run/tether/tether.sock").stdout.strip() == "660 root:tether"
    outsider = c.sh("python3 -c 'import socket; socket.socket(socket.AF_UNIX).connect(\"/run/tether/tether.sock\")'",
                    user="nobody", check=False)
    assert "PermissionError" in outsider.stderr, "a user outside group tether reached the socket"
    status = json.loads(c.tetherctl("--json", "status").stdout)  # the first connection starts tetherd.service
    assert status["machine"] == "printer9" and status["state"] == "idle"
    assert c.unit("tetherd.service", "ActiveState")["ActiveState"] == "active"
    # The priority lanes hold inside the unit's sandbox (setpriority is let through its filter): the preflight
    # worker behind the soft side, and the core ahead of it where the manager could grant the unit's LimitNICE=
    # (a controller's systemd can; one in a container without CAP_SYS_RESOURCE cannot, and the core says so).
    daemon = c.sh("systemctl show -p MainPID --value tetherd.service").stdout.strip()
    assert c.nice(daemon) == 0
    worker = c.sh(f"pgrep -P {daemon} -f 'tether.daemon.worker'").stdout.split()[0]
    c.wait_for("the preflight worker to lower its priority", lambda: c.nice(worker) == 10)
    core = c.sh(f"pgrep -P {daemon} -f 'tether.daemon.core'").stdout.split()[0]
    if c.sh(f"cat /proc/{daemon}/limits").stdout.count("Max nice priority         30"):
        assert c.nice(core) == -10, c.journal()
    else:
        assert c.nice(core) == 0
        assert "real-time core: nice 0 (nice -10 was refused: Permission denied)" in c.journal()

    # A short job from examples/, written by alice into the programs folder.
    c.sh(f"{VENV}/bin/python {SRC}/examples/vase.py /var/lib/tether/programs/vase.gcode --height-mm 0.3 "
         "--radius-mm 10", user="alice")
    c.tetherctl("load", "/var/lib/tether/programs/vase.gcode")
    c.tetherctl("start")
    before = c.wait_status("the job to get under way", lambda s: s["state"] == "running"
                           and s["job"]["progress"] > 0.05)["job"]["progress"]

    # Power-loss style: SIGKILL (SIGTERM would end the job). systemd restarts tetherd on the socket it kept.
    c.sh("systemctl kill -s KILL tetherd.service")
    restarted = c.wait_status("tetherd to come back with the interrupted job",
                              lambda s: s["state"] == "ready" and bool(s.get("interrupted")))
    assert "vase.gcode" in restarted["interrupted"]
    assert c.unit("tetherd.service", "NRestarts")["NRestarts"] == "1"
    c.tetherctl("resume", "--from-journal")
    resumed = c.status()
    assert resumed["state"] == "running"
    assert resumed["job"]["progress"] >= before - 0.02, "the job started over instead of resuming"
    c.tetherctl("stop")
    c.wait_status("the stopped job to end", lambda s: s["state"] == "idle")

    # A second machine on tetherd@, its settings with server.socket_group: systemd's socket carries the group.
    c.sh("cp /etc/tether/tether.toml /etc/tether/bench.toml && grep -q '^socket_group = \"tether\"' "
         "/etc/tether/bench.toml && systemctl start tetherd@bench.socket")
    assert c.sh("stat -c '%a %U:%G' /run/tether/bench.sock").stdout.strip() == "660 root:tether"
    assert json.loads(c.tetherctl("--socket", "/run/tether/bench.sock", "--json", "status").stdout
                      )["machine"] == "printer9"

    # The realtime drop-in as the README says to install it (with --sim kept): only the core runs SCHED_FIFO.
    c.sh("cp /usr/local/share/doc/tether/realtime.conf /etc/systemd/system/tetherd.service.d/")
    realtime = next(line for line in c.sh("cat /etc/systemd/system/tetherd.service.d/realtime.conf").stdout
                    .splitlines() if line.startswith("ExecStart=/"))
    c.sh("printf '[Service]\\nExecStart=\\n%s\\n' " + shlex.quote(realtime.replace("/tetherd ", "/tetherd --sim ", 1))
         + " > /etc/systemd/system/tetherd.service.d/zz-sim.conf && systemctl daemon-reload "
         "&& systemctl restart tetherd.service")
    c.wait_status("tetherd back with the realtime drop-in", lambda s: s["state"] in ("idle", "ready"))
    shown = c.unit("tetherd.service", "LimitRTPRIO", "LimitMEMLOCK", "RestrictRealtime")
    assert shown == {"LimitRTPRIO": "50", "LimitMEMLOCK": "infinity", "RestrictRealtime": "no"}, shown
    daemon = c.sh("systemctl show -p MainPID --value tetherd.service").stdout.strip()
    core = c.sh(f"pgrep -P {daemon} -f 'tether.daemon.core'").stdout.split()[0]
    assert "SCHED_OTHER" in c.sh(f"chrt -p {daemon}").stdout, "the soft side must stay an ordinary process"
    granted = [line for line in c.journal().splitlines() if "real-time core:" in line]
    assert granted, "the core did not say what real-time scheduling it got"
    # Where the kernel grants it (a controller; not every container), the core alone runs SCHED_FIFO 50.
    if "SCHED_FIFO 50" in granted[-1] and "no SCHED_FIFO" not in granted[-1]:
        assert "SCHED_FIFO" in c.sh(f"chrt -p {core}").stdout

    c.sh("systemctl stop tetherd@bench.service tetherd@bench.socket tetherd.service tetherd.socket")
    for unit in ("tetherd.service", "tetherd@bench.service"):
        shown = c.unit(unit, "ActiveState", "Result", "ExecMainStatus")
        assert shown == {"ActiveState": "inactive", "Result": "success", "ExecMainStatus": "0"}, unit
    assert c.sh("ls -A /run/tether").stdout.split() == [], "a socket file outlived its stopped unit"
    journal = c.journal()
    assert "Traceback" not in journal and "mode is different" not in journal, journal
