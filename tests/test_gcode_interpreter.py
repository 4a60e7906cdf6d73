"""The G-code interpreter: modal state, units, arcs, events, policies; the real slicer files against an
independent count."""

from __future__ import annotations

import io
import math
import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.shared import GCODE
from tether.planners.gcode.interpreter import Batch, Interpreter, InterpreterOptions, Limits
from tether.planners.gcode.lexer import GcodeError, read_lines

LIMITS = Limits((300.0, 300.0, 50.0, 100.0), (3000.0, 3000.0, 500.0, 10000.0), 1500.0, 3000.0, 3000.0)


def options(**changes: object) -> InterpreterOptions:
    base: dict[str, object] = dict(origin_mm=(0.0, 0.0, 0.0), home_mm=(0.0, 0.0, 100.0), limits=LIMITS,
                                   default_feed_mm_s=25.0, home_feed_mm_s=50.0, arc_tolerance_mm=0.01)
    return InterpreterOptions(**{**base, **changes})  # type: ignore[arg-type]


def run(text: str, **changes: object) -> tuple[Interpreter, list[Batch]]:
    interpreter = Interpreter(options(**changes), np.zeros(4))
    stream = io.BytesIO(text.encode())
    batches = list(interpreter.run(read_lines(stream), lambda offset, number: read_lines(stream, offset=offset,
                                                                                          number=number)))
    return interpreter, batches


def ends(batches: list[Batch]) -> np.ndarray:
    return np.vstack([b.end for b in batches if len(b)])


def test_absolute_relative_inches_and_g92() -> None:
    _, batches = run("G1 X10 Y5 F600\nG91\nG1 X1 Y1\nG90\nG20\nG1 X1\nG21\nG92 X0\nG1 X2\nM83\nG1 E1\nG1 E1\n"
                     "M82\nG92 E10\nG1 E12\n")
    e = ends(batches)
    np.testing.assert_allclose(e[:, :3], [[10, 5, 0], [11, 6, 0], [25.4, 6, 0], [27.4, 6, 0], [27.4, 6, 0],
                                          [27.4, 6, 0], [27.4, 6, 0]])
    np.testing.assert_allclose(e[:, 3], [0, 0, 0, 0, 1, 2, 4])  # G92 E10 at physical 2: E12 is 2 mm more
    feeds = np.concatenate([b.feed_mm_s for b in batches])
    assert feeds[0] == pytest.approx(10.0)  # F600 mm/min


def test_feed_and_flow_percent_scale_at_plan_time() -> None:
    _, batches = run("G1 X10 F1200\nM220 S50\nM221 S200\nM83\nG1 X20 E1\n")
    last = batches[-1]
    assert last.feed_mm_s[-1] == pytest.approx(10.0)  # 20 mm/s at 50 %
    assert last.end[-1, 3] == pytest.approx(2.0)  # 1 mm of E at 200 % flow


def test_flow_scales_the_e_steps_in_absolute_e_mode_too() -> None:
    _, batches = run("M82\nG1 X10 E10 F600\nM221 S50\nG1 X20 E11\n")
    e = ends(batches)[:, 3]
    assert e[-1] - e[-2] == pytest.approx(0.5)  # half of the 1 mm step, not half of the coordinate 11


flow_programs = st.lists(st.one_of(
    st.tuples(st.just("M82"), st.just(0.0)), st.tuples(st.just("M83"), st.just(0.0)),
    st.tuples(st.just("M221"), st.floats(10, 300)), st.tuples(st.just("G92"), st.floats(-50, 50)),
    st.tuples(st.just("G1"), st.floats(-20, 20))), min_size=1, max_size=25)


@given(flow_programs)
def test_every_e_step_is_the_logical_step_times_the_flow(program: list[tuple[str, float]]) -> None:
    """Against a plain model of a firmware's E: a logical coordinate that M82 moves to, M83 moves by and G92
    sets, and a physical extruder that moves by the flow times each logical step."""
    lines, logical, physical, flow, relative = ["M82"], 0.0, [0.0], 1.0, False
    for k, (code, value) in enumerate(program):
        if code in ("M82", "M83"):
            relative = code == "M83"
            lines.append(code)
        elif code == "M221":
            flow = round(value, 3) / 100.0
            lines.append(f"M221 S{value:.3f}")
        elif code == "G92":
            logical = round(value, 3)
            lines.append(f"G92 E{value:.3f}")
        else:
            target = logical + round(value, 3) if relative else round(value, 3)
            physical.append(physical[-1] + flow * (target - logical))
            logical = target
            lines.append(f"G1 X{k + 1} E{value:.3f}")  # X moves too, so that every G1 makes a segment
    _, batches = run("\n".join(lines) + "\n")
    got = [0.0, *(ends(batches)[:, 3] if any(len(b) for b in batches) else [])]
    np.testing.assert_allclose(got, physical, atol=1e-6)


def test_m808_repeats_its_block_the_given_number_of_times() -> None:
    interpreter, batches = run("G91\nM808 L3\nG1 X1 E1\nM808 L2\nG1 Y1\nM808\nM808\nG1 Z1\n")
    np.testing.assert_allclose(ends(batches)[-1], [3, 6, 1, 3])  # X and E 3 times, Y 3 x 2, Z once after
    assert interpreter.stats.moves == 3 + 6 + 1 and not interpreter.stats.unsupported
    lines = np.concatenate([b.line for b in batches if len(b)])
    assert lines.tolist() == [3, 5, 5, 3, 5, 5, 3, 5, 5, 8]  # each repeat keeps its file line


def test_m808_with_crlf_line_endings_and_at_the_end_of_a_file_without_a_newline() -> None:
    _, batches = run("G91\r\nM808 L4\r\nG1 X1\r\nM808")
    assert ends(batches)[-1, 0] == pytest.approx(4.0)


@pytest.mark.parametrize(("text", "line", "message"), [
    ("G1 X1\nM808 L0\nG1 X2\nM808\n", 2, "repeats forever"),
    ("G1 X1\nM808 L\nG1 X2\nM808\n", 2, "repeats forever"),
    ("G1 X1\nM808 L2.5\nM808\n", 2, "whole number"),
    ("G1 X1\nM808\n", 2, "no M808 L<count> started one"),
    ("M808 L2\n" * 11, 11, "nest at most 10"),
])
def test_m808_loops_that_cannot_run_are_refused_naming_the_line(text: str, line: int, message: str) -> None:
    with pytest.raises(GcodeError) as caught:
        run(text)
    assert caught.value.line == line and message in caught.value.message


def test_origin_places_the_program_in_the_machine_frame() -> None:
    _, batches = run("G1 X1 Y2 Z3\n", origin_mm=(-100.0, 50.0, 300.0))
    np.testing.assert_allclose(ends(batches)[0, :3], [-99.0, 52.0, 303.0])


def test_g28_goes_to_the_configured_home_and_clears_offsets() -> None:
    _, batches = run("G1 X5 Y5 Z5\nG92 X0\nG28 Z\nG28\nG1 X1\n")
    e = ends(batches)
    np.testing.assert_allclose(e, [[5, 5, 5, 0], [5, 5, 100, 0], [0, 0, 100, 0], [1, 0, 100, 0]])


@pytest.mark.parametrize("words", ["X20 Y0 I10 J0", "X20 Y0 R10"])
def test_a_half_circle_arc_is_split_within_the_tolerance_and_measured_as_an_arc(words: str) -> None:
    interpreter, batches = run(f"G1 X0 Y0\nG1 X0.0001\nG1 X0\nG2 {words} F600\n")
    points = ends(batches)[2:]
    radius = np.hypot(points[:, 0] - 10, points[:, 1])
    np.testing.assert_allclose(radius, 10.0, atol=1e-9)  # chord ends lie on the circle
    assert np.all(points[:-1, 1] >= -1e-9)  # G2 from (0,0) to (20,0) about (10,0) passes through y > 0
    chords = np.diff(np.vstack(([0, 0, 0, 0], points))[:, :2], axis=0)
    half_angles = np.arcsin(np.hypot(*chords.T) / 20.0)
    sagitta = 10.0 * (1 - np.cos(half_angles))
    assert sagitta.max() <= 0.01 + 1e-12
    assert interpreter.stats.path_length_mm == pytest.approx(math.pi * 10 + 0.0002)


def test_full_circle_and_helix() -> None:
    interpreter, batches = run("G1 X10 Y0\nG3 X10 Y0 I-10 J0 Z2\n")
    points = ends(batches)
    np.testing.assert_allclose(points[-1, :3], [10, 0, 2])
    assert interpreter.stats.path_length_mm == pytest.approx(10 + math.hypot(2 * math.pi * 10, 2))


def test_events_end_batches() -> None:
    _, batches = run("G1 X1\nG4 P250\nG1 X2\nM400\nM73 P40\nM112\n")
    events = [(b.event.kind, b.event.line, b.event.value) for b in batches if b.event]
    assert events == [("dwell", 2, 0.25), ("sync", 4, 0.0), ("progress", 5, 40.0), ("estop", 6, 0.0)]


def test_m201_m203_m204_are_clamped_to_the_machine_maxima() -> None:
    interpreter, batches = run("M203 X500 Y100\nM204 P800 T9000\nM201 Z100\nG1 X1\n")
    last = batches[-1]
    limits = last.modals[int(last.modal_id[-1])].limits
    assert limits is not None
    assert limits.max_speed_mm_s[:2] == (300.0, 100.0)
    assert limits.print_accel_mm_s2 == 800.0 and limits.travel_accel_mm_s2 == 3000.0
    assert limits.max_accel_mm_s2[2] == 100.0
    assert [line for line, _ in interpreter.stats.notes] == [1, 2]


@pytest.mark.parametrize(("text", "line", "message"), [
    ("G1 X1\nG1 A5\n", 2, "unknown axis word 'A'"),
    ("G1 X1\nG1 X\n", 2, "X needs a number"),
    ("G2 X1 Y1\n", 1, "either I/J or R"),
    ("G2 X50 Y0 R1\n", 1, "too small"),
    ("G1 X1 F0\n", 1, "F must be a positive number"),
    ("M220 S0\n", 1, "within 1 to 1000"),
    ("G1 X" + "9" * 400 + "\n", 1, "too large a number"),
    ("G1 X1" + "0" * 300 + "\n", 1, "beyond the ±1e+09 mm"),
    ("G91\nG1 X900000000\nG1 X900000000\n", 3, "X would put the nozzle at 1.8e+09 mm"),
    ("G92 X-1" + "0" * 300 + "\n", 1, "beyond the ±1e+09 mm"),
    ("G2 X0 Y0 I1" + "0" * 12 + " J0\n", 1, "I 1e+12 mm is beyond"),
    ("G2 X0 Y0 I100000000 J0\n", 1, "would take 222,"),
    ("G1 X10 F0.0000001\n", 1, "too slow"),
])
def test_bad_lines_stop_the_program_there(text: str, line: int, message: str) -> None:
    interpreter = Interpreter(options(), np.zeros(4))
    got: list[Batch] = []
    with pytest.raises(GcodeError) as caught:
        for batch in interpreter.run(read_lines(io.BytesIO((text + "G1 X99\n").encode()))):
            got.append(batch)
    assert caught.value.line == line and message in caught.value.message
    executed = np.vstack([b.end for b in got if len(b)]) if any(len(b) for b in got) else np.empty((0, 4))
    assert not np.any(executed[:, 0] == 99.0)  # nothing after the bad line ran


def test_skip_policy_runs_past_bad_lines_and_keeps_them() -> None:
    interpreter, batches = run("G1 X1\nG1 Q2\nG1 X3\n", on_error="skip")
    assert ends(batches)[-1, 0] == 3.0
    assert [e.line for e in interpreter.stats.errors] == [2]


def test_unsupported_policies() -> None:
    interpreter, _ = run("M104 S200\nM104 S210\nM106\nGET_POSITION\n")
    assert dict(interpreter.stats.unsupported) == {"M104": 2, "M106": 1, "GET_POSITION": 1}
    interpreter, _ = run("M104 S200\nSET_VELOCITY_LIMIT ACCEL=500\n", unsupported="ignore")
    assert not interpreter.stats.unsupported
    with pytest.raises(GcodeError, match="unsupported command M104"):
        run("M104 S200\n", unsupported="error")
    with pytest.raises(GcodeError, match=r"GET_POSITION is an extended \(Klipper\) command, which tether does not run"):
        run("G1 X1\nGET_POSITION\n", unsupported="error")


numbers = st.one_of(st.floats(-1e6, 1e6), st.sampled_from([1e9, -1e9, 1e12, 1e300, 1.7e308]),
                    st.integers(300, 420).map(lambda n: "9" * n))


@settings(deadline=None)  # a large arc takes thousands of chords
@given(st.lists(st.tuples(st.sampled_from(["G1", "G0", "G2", "G3", "G92", "G4", "M204", "M221", "G91", "G20"]),
                          st.lists(st.tuples(st.sampled_from("XYZEFIJRSP"), numbers), max_size=4)), max_size=8))
def test_any_numbers_give_finite_segments_or_an_error(program: list[tuple[str, list[tuple[str, object]]]]) -> None:
    lines = []
    for code, words in program:
        unique = dict(words)
        lines.append(" ".join([code, *(f"{k}{v if isinstance(v, str) else f'{v:.6f}'}" for k, v in unique.items())]))
    try:
        _, batches = run("\n".join(lines) + "\n")
    except GcodeError as exc:
        assert exc.line >= 1 and exc.column >= 1 and len(str(exc)) < 400
    else:
        for batch in batches:
            assert np.all(np.isfinite(batch.end)) and np.all(np.abs(batch.end) <= 1e9)
            assert np.all(np.isfinite(batch.feed_mm_s))


@given(st.lists(st.tuples(st.floats(-500, 500), st.floats(-500, 500), st.floats(0, 100)), min_size=1, max_size=30),
       st.booleans())
def test_relative_moves_sum_to_absolute_ones(steps: list[tuple[float, float, float]], relative: bool) -> None:
    # Property: a program of relative steps ends where the absolute program of their running sums ends.
    position = np.cumsum(np.array(steps), axis=0)
    rel = "G91\n" + "".join(f"G1 X{x:.4f} Y{y:.4f} Z{z:.4f}\n" for x, y, z in steps)
    absolute = "G90\n" + "".join(f"G1 X{x:.4f} Y{y:.4f} Z{z:.4f}\n" for x, y, z in
                                 np.cumsum(np.round(np.array(steps), 4), axis=0))
    a = run(rel)[0].position
    b = run(absolute)[0].position
    np.testing.assert_allclose(a[:3], b[:3], atol=1e-6)
    np.testing.assert_allclose(a[:3], position[-1], atol=1e-3 * len(steps))


# ----- the real files, against an independent count --------------------------------------------------------------

_WORD = re.compile(r"([A-Z])(-?\d*\.?\d+)")


def independent_stats(path: str) -> tuple[int, float, float]:
    """Motion commands that move, XYZ path length with arcs as arcs, and the extruding part: plain Python, no
    code shared with the planner."""
    x, y, z, e = 0.0, 0.0, 100.0, 0.0  # the interpreter under test starts at home too
    absolute, e_rel = True, False
    offsets = {"X": 0.0, "Y": 0.0, "Z": 0.0, "E": 0.0}
    moves, length, extruding = 0, 0.0, 0.0
    with open(path, encoding="utf-8", errors="replace") as f:
        for raw in f:
            line = raw.split(";")[0].strip().upper()
            if not line:
                continue
            words = dict(_WORD.findall(line))
            cmd = line.split()[0]
            if cmd in ("G90", "G91"):
                absolute = cmd == "G90"
            elif cmd in ("M82", "M83"):
                e_rel = cmd == "M83"
            elif cmd == "G92":
                for axis, val in (("X", x), ("Y", y), ("Z", z), ("E", e)):
                    if axis in words:
                        offsets[axis] = val - float(words[axis])
            elif cmd == "G28":  # home (0, 0, 100): the named axes, or all; values after the letters mean nothing
                named = [a for a in "XYZ" if a in line[3:]] or ["X", "Y", "Z"]
                home = {"X": 0.0, "Y": 0.0, "Z": 100.0}
                nx, ny, nz = (home[a] if a in named else v for a, v in zip("XYZ", (x, y, z), strict=True))
                if (x, y, z) != (nx, ny, nz):
                    moves += 1
                    length += math.dist((x, y, z), (nx, ny, nz))
                x, y, z = nx, ny, nz
                offsets.update({a: 0.0 for a in named})
            elif cmd in ("G0", "G1", "G2", "G3"):
                nx = float(words["X"]) + offsets["X"] if "X" in words else x
                ny = float(words["Y"]) + offsets["Y"] if "Y" in words else y
                nz = float(words["Z"]) + offsets["Z"] if "Z" in words else z
                if not absolute:
                    raise AssertionError("the fixtures are absolute")
                ne = e + float(words["E"]) if e_rel and "E" in words else (
                    float(words["E"]) + offsets["E"] if "E" in words else e)
                if (nx, ny, nz, ne) == (x, y, z, e):
                    continue
                if cmd in ("G2", "G3"):
                    cx, cy = x + float(words.get("I", 0)), y + float(words.get("J", 0))
                    a0, a1 = math.atan2(y - cy, x - cx), math.atan2(ny - cy, nx - cx)
                    sweep = a1 - a0
                    if cmd == "G2" and sweep >= 0:
                        sweep -= 2 * math.pi
                    if cmd == "G3" and sweep <= 0:
                        sweep += 2 * math.pi
                    d = math.hypot(math.hypot(x - cx, y - cy) * sweep, nz - z)
                else:
                    d = math.dist((x, y, z), (nx, ny, nz))
                moves += 1
                length += d
                if ne > e and d > 0:
                    extruding += d
                x, y, z, e = nx, ny, nz, ne
    return moves, length, extruding


@pytest.mark.parametrize("name", ["benchy_prusaslicer.gcode", "benchy_arcs.gcode"])
def test_real_slicer_files_parse_to_the_end_and_match_an_independent_count(name: str) -> None:
    path = GCODE / name
    interpreter = Interpreter(options(unsupported="ignore"), np.array([0.0, 0.0, 100.0, 0.0]))
    with path.open("rb") as f:
        segments = sum(len(b) for b in interpreter.run(read_lines(f)))
    moves, length, extruding = independent_stats(str(path))
    stats = interpreter.stats
    assert interpreter.last_line == sum(1 for _ in path.open("rb"))
    assert stats.moves == moves
    assert stats.path_length_mm == pytest.approx(length, rel=1e-9)
    assert stats.extrude_length_mm == pytest.approx(extruding, rel=1e-9)
    assert segments >= moves and not stats.errors
