"""`make install` into a staging root: units, sysusers and tmpfiles entries and the example settings land where
systemd looks, with the paths filled in; systemd's own tools accept them."""

from __future__ import annotations

import os
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from tests.e2e_util import REPO
from tether.daemon import settings as settings_module
from tether.daemon.settings import load_settings

pytestmark = pytest.mark.slow


def make_install(root: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["make", "-s", "-C", str(REPO), "install", f"DESTDIR={root}", *args],
                          capture_output=True, text=True, timeout=60, check=True)


def test_files_land_where_systemd_looks_with_paths_filled_in(tmp_path: Path) -> None:
    make_install(tmp_path, "PREFIX=/usr", "BINDIR=/opt/tether/bin")
    units = tmp_path / "usr/lib/systemd/system"
    service = (units / "tetherd.service").read_text()
    assert "ExecStart=/opt/tether/bin/tetherd --config /etc/tether/tether.toml" in service
    assert "@" not in (units / "tetherd.socket").read_text()
    instance = (units / "tetherd@.service").read_text()
    assert "ExecStart=/opt/tether/bin/tetherd --config /etc/tether/%i.toml\n" in instance
    # Each instance gets its socket from systemd, with the group: the daemon itself may not chown (issue 15.16).
    assert "Requires=tetherd@%i.socket" in instance and "Also=tetherd@%i.socket" in instance
    instance_socket = (units / "tetherd@.socket").read_text()
    assert "ListenStream=/run/tether/%i.sock" in instance_socket and "SocketGroup=tether" in instance_socket
    for text in (service, instance):
        assert "@BINDIR@" not in text and "@SYSCONFDIR@" not in text
        assert "Type=notify" in text and "WatchdogSec=" in text and "RuntimeDirectoryPreserve=yes" in text
    assert (tmp_path / "usr/lib/sysusers.d/tether.conf").is_file()
    assert "z /etc/tether 2750 root tether" in (tmp_path / "usr/lib/tmpfiles.d/tether.conf").read_text()
    assert (tmp_path / "usr/share/doc/tether/realtime.conf").is_file()
    example = tmp_path / "etc/tether/tether.toml"
    assert stat.S_IMODE(example.stat().st_mode) == 0o640


def test_prefix_moves_everything_but_the_settings(tmp_path: Path) -> None:
    make_install(tmp_path)  # PREFIX=/usr/local by default
    assert "ExecStart=/usr/local/bin/tetherd" in (tmp_path / "usr/local/lib/systemd/system/tetherd.service"
                                                  ).read_text()
    assert (tmp_path / "etc/tether/tether.toml").is_file()


def test_sysconfdir_moves_the_settings_and_their_ownership_rules(tmp_path: Path) -> None:
    make_install(tmp_path, "SYSCONFDIR=/opt/etc")
    assert (tmp_path / "opt/etc/tether/tether.toml").is_file()
    rules = (tmp_path / "usr/local/lib/tmpfiles.d/tether.conf").read_text()
    assert "z /opt/etc/tether 2750 root tether" in rules and "z /opt/etc/tether/*.toml 0640 root tether" in rules


def test_an_existing_settings_file_is_never_overwritten(tmp_path: Path) -> None:
    settings = tmp_path / "etc/tether/tether.toml"
    settings.parent.mkdir(parents=True)
    settings.write_text("# the machine's own settings\n")
    make_install(tmp_path)
    assert settings.read_text() == "# the machine's own settings\n"


def test_the_example_settings_are_valid_on_a_host_with_the_tether_group(tmp_path: Path,
                                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    make_install(tmp_path)
    known = {"tether": 995}  # what systemd-sysusers creates from the installed entry

    def group_id(name: str) -> int:
        return known[name] if name in known else int(name)

    monkeypatch.setattr(settings_module, "group_id", group_id)
    settings = load_settings(tmp_path / "etc/tether/tether.toml")
    assert settings.server.socket_group == "tether" and settings.server.read_groups == ["tether"]
    assert settings.server.others == "none" and settings.server.program_dirs == ["/var/lib/tether/programs"]


@pytest.mark.skipif(shutil.which("systemd-sysusers") is None or shutil.which("systemd-tmpfiles") is None,
                    reason="systemd is not installed (.ci/run installs it)")
def test_sysusers_and_tmpfiles_create_the_user_and_folders_in_a_fresh_root(tmp_path: Path) -> None:
    make_install(tmp_path, "PREFIX=/usr")
    (tmp_path / "etc").mkdir(exist_ok=True)
    subprocess.run(["systemd-sysusers", f"--root={tmp_path}"], check=True, capture_output=True, timeout=30)
    passwd = (tmp_path / "etc/passwd").read_text()
    user = next(line.split(":") for line in passwd.splitlines() if line.startswith("tether:"))
    assert user[5] == "/var/lib/tether"
    groups = {line.split(":")[0]: line.split(":") for line in (tmp_path / "etc/group").read_text().splitlines()}
    assert "tether" in groups["dialout"][3].split(",")
    subprocess.run(["systemd-tmpfiles", f"--root={tmp_path}", "--create"], check=True, capture_output=True,
                   timeout=30)
    # The programs folder is sticky: a member of the group cannot replace another member's checked program.
    for folder, mode in (("run/tether", 0o750), ("var/lib/tether", 0o750), ("var/lib/tether/programs", 0o3770)):
        info = (tmp_path / folder).stat()
        assert stat.S_IMODE(info.st_mode) == mode, folder
        assert str(info.st_uid) == user[2] and str(info.st_gid) == user[3], folder
    # The service (user tether) reads its settings through the group; make install left them root:root.
    for path, mode in (("etc/tether", 0o2750), ("etc/tether/tether.toml", 0o640)):
        info = (tmp_path / path).stat()
        assert stat.S_IMODE(info.st_mode) == mode, path
        assert (info.st_uid, str(info.st_gid)) == (0, user[3]), path


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd is not installed (.ci/run installs it)")
def test_systemd_analyze_verify_finds_nothing_to_say_about_any_unit() -> None:
    result = subprocess.run([str(REPO / "systemd/check-units"), str(Path(sys.executable).parent)],
                            capture_output=True, text=True, timeout=120, env={**os.environ, "MAKEFLAGS": ""})
    assert result.returncode == 0, result.stderr
    assert result.stderr == ""
    assert "Overall exposure level for tetherd.service" in result.stdout
