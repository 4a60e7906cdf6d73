"""The Klippy API's framing (JSON + 0x03) and the console's G-code parsing, against independent oracles."""

from __future__ import annotations

import asyncio
import json
from dataclasses import replace
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.e2e_util import PRINTER9, printer9_sweep_text, rpc_sync
from tests.moonraker_util import Sandbox
from tether.daemon.klippy.console import Console
from tether.daemon.klippy.framing import ETX, FrameError, Splitter, decode, encode
from tether.daemon.klippy.gcode import Command, GcodeSyntaxError, parse_line, parse_script
from tether.daemon.klippy.machine import Geometry
from tether.daemon.settings import SettingsError, load_settings
from tether.daemon.snapshot import Snapshot
from tether.protocol.states import State

json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**53), 2**53) | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(), lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(), inner, max_size=4),
    max_leaves=20)
messages = st.dictionaries(st.text(), json_values, max_size=6)


@given(st.lists(messages, min_size=1, max_size=8), st.data())
def test_messages_survive_any_split_of_the_stream(batch: list[dict[str, Any]], data: st.DataObject) -> None:
    stream = b"".join(encode(m) for m in batch)
    assert stream.count(ETX) == len(batch)  # the terminator never occurs inside a message
    cuts = sorted(data.draw(st.lists(st.integers(0, len(stream)), max_size=10)))
    splitter = Splitter(1 << 20)
    frames: list[bytes] = []
    for start, end in zip([0, *cuts], [*cuts, len(stream)], strict=True):
        frames += splitter.feed(stream[start:end])
    assert [decode(f) for f in frames] == [json.loads(json.dumps(m)) for m in batch]


@given(st.binary(max_size=200))
def test_any_bytes_give_messages_or_a_frame_error_never_anything_else(junk: bytes) -> None:
    splitter = Splitter(64)
    try:
        for frame in splitter.feed(junk):
            assert isinstance(decode(frame), dict)
    except FrameError as exc:
        assert str(exc)


def test_bad_frames_say_what_is_wrong() -> None:
    with pytest.raises(FrameError, match="JSON object, not list"):
        decode(b"[1, 2]")
    with pytest.raises(FrameError, match="NaN is not a JSON number"):
        decode(b'{"x": NaN}')
    with pytest.raises(FrameError, match="not JSON"):
        decode(b'{"id": 1,')
    with pytest.raises(FrameError, match="over 16 bytes"):
        Splitter(16).feed(b"x" * 17)
    with pytest.raises(ValueError):
        encode({"x": float("nan")})


# ----- G-code --------------------------------------------------------------------------------------------------

numbers = st.floats(-1e4, 1e4, allow_nan=False).map(lambda v: f"{v:.3f}")
axes = st.dictionaries(st.sampled_from("XYZEF"), numbers, min_size=1, max_size=5)


@given(st.sampled_from(["G0", "G1", "g1", "G92", "M220"]), axes, st.booleans(), st.sampled_from(["", " ; comment"]))
def test_traditional_commands_spaced_or_packed(name: str, words: dict[str, str], packed: bool, tail: str) -> None:
    text = ("" if packed else " ").join([name, *(f"{k}{v}" for k, v in words.items())]) + tail
    command = parse_line(text)
    assert command is not None and command.name == name.upper()
    assert command.params == words
    assert all(command.number(k) == pytest.approx(float(v)) for k, v in words.items())


keys = st.from_regex(r"[A-Z][A-Z0-9_]{0,10}", fullmatch=True)
values = st.text(st.characters(whitelist_categories=["L", "N"], whitelist_characters="._-/ "), max_size=20)


@given(st.from_regex(r"[A-Z_]{2,8}_[A-Z]{1,8}", fullmatch=True), st.dictionaries(keys, values, max_size=4))
def test_extended_commands_with_quoted_values(name: str, params: dict[str, str]) -> None:
    text = " ".join([name, *(f'{k}="{v}"' for k, v in params.items())])
    command = parse_line(text)
    assert command == Command(name, params, "", text)


def test_what_the_console_sends() -> None:
    assert parse_script("G91\nG1 X10 F3000\n\n; note\nG90") == [
        Command("G91", {}, "", "G91"), Command("G1", {"X": "10", "F": "3000"}, "", "G1 X10 F3000"),
        Command("G90", {}, "", "G90")]
    printing = parse_line('SDCARD_PRINT_FILE FILENAME="my part; v2.gcode"')
    assert printing is not None and printing.params == {"FILENAME": "my part; v2.gcode"}
    message = parse_line("M117 Layer 3 of 40")
    assert message is not None and message.message == "Layer 3 of 40"
    numbered = parse_line("N7 G28 X*57")
    assert numbered is not None and numbered.name == "G28" and numbered.params == {"X": ""}
    assert parse_line("   ") is None


def test_bad_lines_are_named() -> None:
    with pytest.raises(GcodeSyntaxError, match="Unable to parse 'ten' as a number for X"):
        command = parse_line("SET_THING X=ten")
        assert command is not None
        command.number("X")
    with pytest.raises(GcodeSyntaxError, match="Malformed command 'FOO=1'"):
        parse_line("FOO=1")
    with pytest.raises(GcodeSyntaxError, match="expected KEY=VALUE"):
        parse_line('SET_X A="b')


# ----- settings ------------------------------------------------------------------------------------------------


def test_the_endpoint_is_off_by_default_and_serves_printers_only(tmp_path: Any) -> None:
    plain = tmp_path / "p.toml"
    plain.write_text(PRINTER9.read_text(encoding="utf-8"), encoding="utf-8")
    assert load_settings(plain).klippy.enabled is False
    sweep = tmp_path / "s.toml"
    sweep.write_text(printer9_sweep_text() + "\n[klippy]\nenabled = true\n", encoding="utf-8")
    with pytest.raises(SettingsError, match="Klippy API serves a printer"):
        load_settings(sweep)


# ----- the console's moves -------------------------------------------------------------------------------------


class _Printer:
    """What the console needs of the service: printer9's settings, a machine at rest at home, and the calls it
    makes (the programs it loads)."""

    def __init__(self) -> None:
        self.settings = load_settings(PRINTER9)
        self.source = str(PRINTER9)
        names = list(self.settings.axes)
        home = [float(self.settings.axes[n].limits().home) for n in names]
        self.snapshot = Snapshot(1, 0.0, 0, State.IDLE, None, True, True, home, [0.0] * len(names),
                                 [None] * len(names), [None] * len(names), None, (0.0, 0.0, 0.0), 1.0,
                                 {"trims_mm": {}}, {}, [], 250.0)
        self.programs: list[str] = []

    async def call(self, method: str, params: dict[str, Any]) -> Any:
        if method == "load":
            self.programs.append(params["program"])
        return None


#: printer9's home in the G-code frame (the effector's home less the G-code origin).
HOME = (125.0, 105.0, 700.0)
moves = st.lists(st.one_of(
    st.sampled_from(["G90", "G91"]),
    st.tuples(st.just("G1"), st.dictionaries(st.sampled_from("XYZ"), st.integers(-50, 50), min_size=1)),
    st.tuples(st.just("G92"), st.dictionaries(st.sampled_from("XYZ"), st.integers(-50, 50), min_size=1))),
    min_size=1, max_size=8)


@given(moves)
@settings(max_examples=40, deadline=None)
def test_a_scripts_moves_end_where_absolute_relative_and_g92_say(script: list[Any]) -> None:
    """An independent reckoning of G90/G91/G92 against the one program the console builds for the script."""
    position, origin, absolute = list(HOME), [0.0, 0.0, 0.0], True
    lines = []
    for item in script:
        if isinstance(item, str):
            absolute = item == "G90"
            lines.append(item)
            continue
        name, words = item
        for axis, value in words.items():
            i = "XYZ".index(axis)
            if name == "G92":
                origin[i] = position[i] - value
            else:
                position[i] = value + origin[i] if absolute else position[i] + value
        lines.append(f"{name} " + " ".join(f"{a}{v}" for a, v in words.items()))
    printer = _Printer()
    console = Console(printer, Geometry(printer.settings), lambda: None, lambda line: None)  # type: ignore[arg-type]
    asyncio.run(console.run("\n".join(lines)))
    if max(abs(p - h) for p, h in zip(position, HOME, strict=True)) < 1e-3 and not printer.programs:
        return  # nothing moved (or it all came back): no job
    assert len(printer.programs) == 1  # the whole script is one job
    program = printer.programs[0].splitlines()
    assert program[:2] == ["G90", "M83"]
    last = parse_line([line for line in program if line.startswith("G1")][-1])
    assert last is not None
    assert [last.number(a) for a in "XYZ"] == pytest.approx(position, abs=1e-3)


@given(st.tuples(*[st.floats(-200.0, 200.0)] * 3), st.tuples(*[st.floats(-100.0, 100.0)] * 3))
@settings(max_examples=30, deadline=None)
def test_position_and_speed_from_the_cables(offset: tuple[float, float, float],
                                            velocity: tuple[float, float, float]) -> None:
    """toolhead.position and motion_report.live_velocity from cable lengths and speeds, against the geometry's
    own inverse kinematics (lengths at a point, and their rate of change by a finite difference)."""
    printer = _Printer()
    geometry = Geometry(printer.settings)
    cables = geometry.options.geometry()
    point = np.array(geometry.options.home_mm) + np.array(offset)
    dt_s = 1e-5
    before = cables.lengths(point[None, :])[0]
    after = cables.lengths((point + np.array(velocity) * dt_s)[None, :])[0]
    snap = replace(printer.snapshot, position=[*before, 0.0], velocity=[*((after - before) / dt_s), 0.0])
    effector = geometry.effector_mm(snap)
    assert effector == pytest.approx(point - np.array(geometry.options.origin_mm), abs=1e-6)
    assert geometry.speed_mm_s(snap, effector) == pytest.approx(float(np.linalg.norm(velocity)), rel=1e-3, abs=1e-3)


# ----- the live factors through the endpoint ------------------------------------------------------------------


async def _klippy(sock: str, requests: list[tuple[str, dict[str, Any]]]) -> list[dict[str, Any]]:
    """Each request in turn on the Klippy socket, as Moonraker sends it; the replies (notifications skipped)."""
    reader, writer = await asyncio.open_unix_connection(sock)
    replies: list[dict[str, Any]] = []
    try:
        for number, (method, params) in enumerate(requests, 1):
            writer.write(encode({"id": number, "method": method, "params": params}))
            await writer.drain()
            while True:
                reply = decode((await asyncio.wait_for(reader.readuntil(ETX), 30.0))[:-1])
                if reply.get("id") == number:
                    replies.append(reply)
                    break
    finally:
        writer.close()
    return replies


#: Ten slow laps of a 10 mm square under printer9's home (M83: 1 mm of E a side): tens of seconds of print.
SLOW_LAPS = "G21\nG90\nM83\nG1 Z690 F3000\n" + 10 * (
    "G1 X135 Y105 E1 F600\nG1 X135 Y115 E1\nG1 X125 Y115 E1\nG1 X125 Y105 E1\n")


def test_m221_during_a_print_sets_the_live_extrude_factor_gcode_move_reports(tmp_path: Any) -> None:
    box = Sandbox.create(tmp_path)
    try:
        box.start_tetherd()
        (box.gcodes / "laps.gcode").write_text(SLOW_LAPS, encoding="utf-8")
        query = ("objects/query", {"objects": {"gcode_move": ["extrude_factor"]}})
        replies = asyncio.run(_klippy(box.klippy_socket, [
            ("gcode/script", {"script": "SDCARD_PRINT_FILE FILENAME=laps.gcode"}), query,
            ("gcode/script", {"script": "M221 S120"}), query,
            ("gcode/script", {"script": "M221 S200"}), query]))
        assert all("result" in r for r in replies[:4:2]) and "error" in replies[4], replies
        factors = [r["result"]["status"]["gcode_move"]["extrude_factor"] for r in replies[1::2]]
        assert factors == [1.0, 1.2, 1.2]  # the refused M221 S200 changed nothing
        # printer9's extruder moves 150 mm/s, the path's E up to 120 mm/s: 125 % at most, and the error says why.
        assert "above the largest, 1.25" in replies[4]["error"]["message"]
        status = rpc_sync(box.tether_socket, "status", timeout=5.0)["result"]
        assert status["state"] == "running" and status["planner"]["extrude_factor"] == 1.2
        asyncio.run(_klippy(box.klippy_socket, [("pause_resume/cancel", {})]))
    finally:
        box.close()
