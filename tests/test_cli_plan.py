"""`tetherctl plan`: the offline preflight a user runs before a long print."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.machine_util import EXAMPLES
from tests.shared import GCODE
from tether.protocol.cli import main

CONFIG = str(EXAMPLES / "printer9.toml")


def plan_json(capsys: pytest.CaptureFixture[str], path: Path, *extra: str) -> tuple[int, dict[str, object]]:
    code = main(["plan", str(path), "--config", CONFIG, "--json", *extra])
    return code, json.loads(capsys.readouterr().out)


def test_plan_reports_the_real_benchy(capsys: pytest.CaptureFixture[str]) -> None:
    code, report = plan_json(capsys, GCODE / "benchy_prusaslicer.gcode")
    assert code == 0
    for key in ("moves", "path_length_mm", "extrude_length_mm", "duration_s", "cables", "violations", "unsupported"):
        assert key in report
    assert report["moves"] == 60360  # the independent count of tests/test_gcode_interpreter.py, from home
    assert report["violations"] == []
    cables = report["cables"]
    assert isinstance(cables, dict) and set(cables) == {f"cable{i}" for i in range(1, 10)}
    for c in cables.values():
        assert 300.0 <= c["min_mm"] < c["max_mm"] <= 4800.0 and 0 < c["peak_speed_mm_s"] <= 400.0
    # PrusaSlicer's own estimate for this file is 38 min 43 s; ours plans the same feeds and accelerations.
    assert 0.9 * 2323 < float(report["duration_s"]) < 1.2 * 2323  # type: ignore[arg-type]
    assert report["unsupported"] == {"M104": 3, "M106": 345, "M107": 3, "M109": 2, "M140": 3, "M190": 1,
                                     "M205": 2, "M84": 1, "M900": 1, "G29": 1}


def test_a_program_with_errors_still_prints_the_report_and_exits_1(tmp_path: Path,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    program = tmp_path / "bad.gcode"
    program.write_text("G1 Z10 F3000\nG1 X2000\nG1 X10 Y10\nG1 X1 Q5\nG1 X20\n")
    code, report = plan_json(capsys, program)
    assert code == 1
    kinds = {(v["line"], v["kind"]) for v in report["violations"]}  # type: ignore[union-attr]
    assert (2, "workspace") in kinds and (4, "gcode") in kinds
    assert any(v["kind"] == "cable_range" for v in report["violations"])  # type: ignore[union-attr]
    assert report["moves"] == 3  # up to the bad line: nothing after line 4 is planned


def test_plan_text_output_and_usage_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    program = tmp_path / "ok.gcode"
    program.write_text("G1 Z10 F3000\nG1 X120 Y100\n")
    assert main(["plan", str(program), "--config", CONFIG]) == 0
    out = capsys.readouterr().out
    assert "estimated time" in out and "cable9" in out and "no violations" in out
    assert main(["plan", str(tmp_path / "missing.gcode"), "--config", CONFIG]) == 2
    assert "no such file" in capsys.readouterr().err
    assert main(["plan", str(program), "--config", str(EXAMPLES / "spider.toml")]) == 2
    assert "not gcode" in capsys.readouterr().err


def test_bad_numbers_and_extended_commands_are_reported_not_tracebacks(tmp_path: Path,
                                                                      capsys: pytest.CaptureFixture[str]) -> None:
    program = tmp_path / "odd.gcode"
    program.write_text("G1 Z10 F3000\nGET_POSITION\nG1 X" + "9" * 400 + "\n")
    code, report = plan_json(capsys, program)
    assert code == 1
    assert report["unsupported"] == {"GET_POSITION": 1}
    (violation,) = report["violations"]  # type: ignore[misc]
    assert violation["line"] == 3 and violation["kind"] == "gcode"
    assert violation["message"].startswith("column 4: X 99999999999999999999999… is too large a number: G1 X999")
    assert len(violation["message"]) < 200


def test_messages_print_plain_numbers(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    program = tmp_path / "far.gcode"
    program.write_text("G1 Z10 F3000\nG1 X2000\n")
    code, report = plan_json(capsys, program)
    assert code == 1
    text = json.dumps(report)
    assert "np." not in text and "float64" not in text
    workspace = next(v for v in report["violations"] if v["kind"] == "workspace")  # type: ignore[union-attr]
    assert workspace["message"] == ("(1875, 0, 310) mm is outside the build volume (-700, -700, 300)..(700, 700, "
                                    "3200) mm")


def test_plan_runs_m808_loops(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    body = "G1 X130 Y100 E1 F3000\nG1 X120 Y100 E1\n"
    program = tmp_path / "loop.gcode"
    program.write_text(f"M83\nG1 Z10 F3000\nG1 X120 Y100\nM808 L7\n{body}M808\n")
    once = tmp_path / "once.gcode"
    once.write_text(f"M83\nG1 Z10 F3000\nG1 X120 Y100\n{body}")
    code, looped = plan_json(capsys, program)
    assert code == 0 and looped["unsupported"] == {} and looped["violations"] == []
    _, single = plan_json(capsys, once)
    assert looped["moves"] == 2 + 7 * 2 and single["moves"] == 2 + 2
    assert looped["extrude_length_mm"] == pytest.approx(7 * single["extrude_length_mm"])  # type: ignore[operator]
