"""tetherctl run in-process against the stub server, which runs on its own event loop in a thread."""

from __future__ import annotations

import argparse
import importlib
import json
import os
import subprocess
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from tests.stub_server import StubServer, socket_path, status_sample, stub_in_thread
from tether.protocol.cli import EXTENSIONS, command_group, json_or_string, main
from tether.protocol.client import client_socket_path, default_socket_path
from tether.protocol.messages import METHODS, Notification, StatusResult


@dataclass
class Run:
    code: int
    out: str
    err: str


@pytest.fixture
def stub() -> Iterator[StubServer]:
    with stub_in_thread() as server:
        yield server


Tetherctl = Callable[..., Run]


@pytest.fixture
def tetherctl(capsys: pytest.CaptureFixture[str]) -> Tetherctl:
    """Runs main(argv) and returns its exit code with what it printed."""

    def run(*argv: str) -> Run:
        code = main(list(argv))
        captured = capsys.readouterr()
        return Run(code, captured.out, captured.err)

    return run


@pytest.fixture(autouse=True)
def no_ambient_socket(monkeypatch: pytest.MonkeyPatch) -> None:
    # A developer's own TETHER_SOCKET must not leak into the tests.
    monkeypatch.delenv("TETHER_SOCKET", raising=False)


def test_status_prints_tables(stub: StubServer, tetherctl: Tetherctl) -> None:
    run = tetherctl("--socket", stub.path, "status")
    assert run.code == 0, run.err
    for expected in ("stub", "idle", "load, estop", "lateness", "85 µs (8.5%)", "2 late", "sim0", "mm", "—"):
        assert expected in run.out
    assert "/etc/tether/stub.toml" in run.out


@pytest.mark.parametrize("order", ["global", "after command"])
def test_json_output_is_the_result(stub: StubServer, tetherctl: Tetherctl, order: str) -> None:
    argv = ["--json", "status"] if order == "global" else ["status", "--json"]
    run = tetherctl("--socket", stub.path, *argv)
    assert run.code == 0, run.err
    assert json.loads(run.out) == status_sample()


def test_error_reply_exits_1_with_code_name_message_and_data(stub: StubServer, tetherctl: Tetherctl) -> None:
    run = tetherctl("--socket", stub.path, "start")
    assert run.code == 1
    assert "illegal transition: cannot start while idle" in run.err
    assert "state: idle" in run.err
    assert 'allowed: ["load", "estop", "fault"]' in run.err


def test_invalid_params_show_the_field(stub: StubServer, tetherctl: Tetherctl) -> None:
    run = tetherctl("--socket", stub.path, "set", "speed_factor", "fast")
    assert run.code == 1
    assert "invalid params: speed_factor must be a number" in run.err
    assert "field: value" in run.err


def test_no_daemon_exits_3_naming_the_socket_and_how_to_start_it(tetherctl: Tetherctl) -> None:
    with socket_path() as path:
        run = tetherctl("--socket", path, "status")
    assert run.code == 3
    assert path in run.err
    assert "tetherd --sim --config FILE" in run.err


def test_connection_lost_exits_3(stub: StubServer, tetherctl: Tetherctl) -> None:
    run = tetherctl("--socket", stub.path, "call", "drop")
    assert run.code == 3
    assert "closed the connection" in run.err


def test_timeout_exits_1(stub: StubServer, tetherctl: Tetherctl) -> None:
    run = tetherctl("--socket", stub.path, "--timeout", "0.2", "call", "gather", '{"n": 99, "value": 0}')
    assert run.code == 1
    assert "did not answer gather within 0.2 s" in run.err


def test_usage_errors_exit_2(tetherctl: Tetherctl) -> None:
    assert tetherctl().code == 2
    assert tetherctl("speed", "nan").code == 2
    assert tetherctl("call", "echo", "{not json").code == 2
    assert tetherctl("call", "echo", "[1, 2]").code == 2


def test_schema_needs_no_daemon_and_has_every_method(tetherctl: Tetherctl, monkeypatch: pytest.MonkeyPatch) -> None:
    with socket_path() as path:
        monkeypatch.setenv("TETHER_SOCKET", path)
        run = tetherctl("schema")
    assert run.code == 0, run.err
    schema = json.loads(run.out)
    assert set(schema["methods"]) == set(METHODS)
    for entry in schema["methods"].values():
        assert {"summary", "access", "params", "result"} <= set(entry)
    assert schema["notification"]["title"] == "Notification"


@pytest.mark.parametrize(
    ("text", "value"),
    [
        ("0.5", 0.5),
        ("3", 3),
        ("true", True),
        ("null", None),
        ('{"a": [1, 2]}', {"a": [1, 2]}),
        ('"5"', "5"),
        ("debug", "debug"),
        ("NaN", "NaN"),  # not JSON, and could not be sent as a number
        ("", ""),
    ],
)
def test_set_value_is_json_when_it_parses_else_text(text: str, value: Any) -> None:
    assert json_or_string(text) == value


def test_set_sends_the_parsed_value(stub: StubServer, tetherctl: Tetherctl) -> None:
    assert tetherctl("--socket", stub.path, "set", "logging.level", "debug").out.strip() == 'logging.level = "debug"'
    assert tetherctl("--socket", stub.path, "set", "limits", '{"x": 10}').code == 0
    assert tetherctl("--socket", stub.path, "speed", "0.5").out.strip() == "speed_factor = 0.5"
    assert tetherctl("--socket", stub.path, "extrude", "1.1").out.strip() == "extrude_factor = 1.1"
    assert stub.methods("set") == [
        {"path": "logging.level", "value": "debug"},
        {"path": "limits", "value": {"x": 10}},
        {"path": "speed_factor", "value": 0.5},
        {"path": "extrude_factor", "value": 1.1},
    ]


def test_load_sends_an_absolute_path(stub: StubServer, tetherctl: Tetherctl) -> None:
    run = tetherctl("--socket", stub.path, "load", "jobs/square.gcode", "--name", "sq")
    assert run.code == 0, run.err
    assert stub.methods("load") == [{"path": os.path.abspath("jobs/square.gcode"), "name": "sq"}]
    assert "loaded sq: 1:00" in run.out


def test_transitions_print_new_and_old_state(stub: StubServer, tetherctl: Tetherctl) -> None:
    assert tetherctl("--socket", stub.path, "estop").out.strip() == "estop (was idle)"
    assert tetherctl("--socket", stub.path, "estop", "--reason", "door open").code == 0
    assert stub.methods("estop") == [{}, {"reason": "door open"}]


def test_start_follow_returns_0_when_the_job_ends(stub: StubServer, tetherctl: Tetherctl) -> None:
    tetherctl("--socket", stub.path, "load", "square.gcode")
    run = tetherctl("--socket", stub.path, "start", "--follow")
    assert run.code == 0, run.err
    assert run.out.strip().splitlines()[-1] == "done: idle, 100%"
    # The subscription ends with the command.
    assert [p["subscription"] for p in stub.methods("unsubscribe")] == [1]


def test_start_follow_returns_1_with_the_reason_when_the_job_ends_in_estop(
    stub: StubServer, tetherctl: Tetherctl
) -> None:
    stub.after_start = [("running", 0.25, None), ("estop", 0.4, "estop button")]
    tetherctl("--socket", stub.path, "load", "square.gcode")
    run = tetherctl("--socket", stub.path, "start", "--follow")
    assert run.code == 1
    assert "the job ended in estop at 40%: estop button" in run.err


def test_start_follow_json_streams_status_samples(stub: StubServer, tetherctl: Tetherctl) -> None:
    tetherctl("--socket", stub.path, "load", "square.gcode")
    run = tetherctl("--socket", stub.path, "start", "--follow", "--json")
    assert run.code == 0, run.err
    states = [StatusResult.model_validate_json(line).state for line in run.out.splitlines()]
    assert states == ["ready", "running", "idle"]


def test_subscribe_prints_count_notifications(stub: StubServer, tetherctl: Tetherctl) -> None:
    run = tetherctl("--socket", stub.path, "--json", "subscribe", "status", "--count", "1", "--rate", "5")
    assert run.code == 0, run.err
    note = Notification.model_validate_json(run.out)
    assert (note.topic, note.sample["state"]) == ("status", "idle")
    assert stub.methods("subscribe") == [{"topics": ["status"], "rate_hz": 5.0}]
    human = tetherctl("--socket", stub.path, "subscribe", "status", "--count", "1")
    assert human.out.startswith('status {"machine": "stub"')


def test_call_sends_any_method(stub: StubServer, tetherctl: Tetherctl) -> None:
    run = tetherctl("--socket", stub.path, "call", "echo", '{"value": [1, "two"]}')
    assert run.code == 0, run.err
    assert json.loads(run.out) == {"value": [1, "two"]}


def test_socket_option_beats_environment(
    stub: StubServer, tetherctl: Tetherctl, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("TETHER_SOCKET", stub.path)
    assert tetherctl("status").code == 0
    with socket_path() as elsewhere:
        run = tetherctl("--socket", elsewhere, "status")
    assert run.code == 3
    assert elsewhere in run.err


@pytest.mark.parametrize(
    ("env", "euid", "expected"),
    [
        ({"TETHER_SOCKET": "/x/t.sock", "XDG_RUNTIME_DIR": "/run/user/1000"}, 0, "/x/t.sock"),
        ({"XDG_RUNTIME_DIR": "/run/user/1000"}, 0, "/run/tether/tether.sock"),
        ({"XDG_RUNTIME_DIR": "/run/user/1000"}, 1000, "/run/user/1000/tether.sock"),
        ({}, 1000, "/run/tether/tether.sock"),
    ],
)
def test_default_socket_path(monkeypatch: pytest.MonkeyPatch, env: dict[str, str], euid: int, expected: str) -> None:
    monkeypatch.delenv("XDG_RUNTIME_DIR", raising=False)
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    monkeypatch.setattr(os, "geteuid", lambda: euid)
    assert default_socket_path() == expected


@pytest.mark.parametrize(("own_daemon", "expected"), [(True, "own"), (False, "/run/tether/tether.sock")])
def test_a_user_without_a_daemon_of_their_own_reaches_the_system_service(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path, own_daemon: bool, expected: str) -> None:
    monkeypatch.delenv("TETHER_SOCKET", raising=False)
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    monkeypatch.setattr(os, "geteuid", lambda: 1000)
    own = tmp_path / "tether.sock"
    if own_daemon:
        own.touch()
    assert client_socket_path() == (str(own) if expected == "own" else expected)
    monkeypatch.setenv("TETHER_SOCKET", str(tmp_path / "named.sock"))  # a named socket is used even if absent
    assert client_socket_path() == str(tmp_path / "named.sock")


# ----- what a command loads ------------------------------------------------------------------------------------

#: Modules tetherctl --help and the one-call commands must not load: they cost more than the whole call.
HEAVY = ("tether.planners", "numpy", "scipy", "rich", "pydantic", "tether.protocol.messages", "asyncio")


@pytest.mark.parametrize("argv", [["--help"], ["status"], ["status", "--json"]], ids=" ".join)
def test_help_and_status_load_no_planner_numpy_scipy_rich_or_message_models(stub: StubServer,
                                                                            argv: list[str]) -> None:
    # A fresh interpreter, as the tetherctl script starts: which modules are loaded when main returns.
    code = ("import sys\nfrom tether.protocol.cli import main\ncode = main(sys.argv[1:])\n"
            "print('MODULES', *sys.modules, file=sys.stderr)\nsys.exit(code)")
    done = subprocess.run([sys.executable, "-c", code, "--socket", stub.path, *argv], capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert ("usage: tetherctl" if argv == ["--help"] else "stub") in done.stdout
    modules = set(done.stderr.rsplit("MODULES", 1)[1].split())
    assert "tether.protocol.cli" in modules
    assert sorted(m for m in modules if any(m == h or m.startswith(h + ".") for h in HEAVY)) == []


def test_a_status_reply_that_does_not_match_the_protocol_is_an_error(stub: StubServer, tetherctl: Tetherctl) -> None:
    async def broken(connection: Any, request: dict[str, Any]) -> list[dict[str, Any]]:
        return [{"jsonrpc": "2.0", "id": request["id"], "result": {"machine": "stub"}}]

    stub._status = broken  # type: ignore[method-assign]
    run = tetherctl("--socket", stub.path, "status")
    assert run.code == 1
    assert "reply to status does not match the protocol: KeyError('state')" in run.err


def test_help_lists_every_command_and_a_modules_command_loads_its_module(tetherctl: Tetherctl) -> None:
    top = tetherctl("--help")
    assert top.code == 0
    for names in EXTENSIONS.values():
        for name, help in names.items():
            assert name in top.out and help.split(";")[0][:40] in " ".join(top.out.split())
    walk = tetherctl("walk", "--help")  # the gait module adds walk's arguments when walk is parsed
    assert walk.code == 0 and "--yaw-rate" in walk.out and "forward" in walk.out


@pytest.mark.parametrize("module", list(EXTENSIONS))
def test_each_command_module_adds_exactly_the_commands_the_help_lists(module: str) -> None:
    added: list[str] = []
    inner = command_group(argparse.ArgumentParser(), "command")

    def command(name: str, help: str | None = None, **kinds: Any) -> argparse.ArgumentParser:
        added.append(name)
        return inner(name, help or "(listed)", **kinds)

    importlib.import_module(module).register(command)
    assert added == list(EXTENSIONS[module])
