"""Calibration from the motors' own encoders, on a simulated printer whose true machine differs from its settings.

Collecting here is what ``collect`` would do on the machine, run against the true-machine model: drive to each pose
of the pattern in position mode (the effector settles where the true cables put it), hold every cable at the
collect tension, read the encoders (noisy). The printed square is then run by the real planner and limits layer
(in-process), and its setpoints go through the axes' own unit conversion and the true machine, whose forward
kinematics say where the nozzle really was.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.gcode_util import ORIGIN, SQUARE
from tests.machine_util import Driver, printer9
from tether.daemon.settings import LinearAxis, Settings, load_settings, parse_settings
from tether.daemon.sim.cable_truth import TrueMachine, TruthOptions
from tether.daemon.state import Event
from tether.planners.gcode.cables import CableGeometry
from tether.planners.gcode.calibration import (
    Calibration,
    CalibrationError,
    FitOptions,
    Gauge,
    collect_pattern,
    pattern,
    solve,
    solve_settings,
)
from tether.planners.gcode.calibration_settings import changes, edit
from tether.planners.gcode.options import GcodeOptions

STIFFNESS = 150.0  # N/mm for 1 m: a 1.5 mm Dyneema line
SQUARE_CORNERS = [ORIGIN + np.array(c) for c in ((100, 100, 690), (150, 100, 690), (150, 150, 690))]


def options_of(s: Settings) -> GcodeOptions:
    return GcodeOptions.model_validate(s.planner.options)


def nominal() -> Settings:
    data = printer9().model_dump(mode="python")
    data["planner"]["options"]["stiffness_n_per_mm_m"] = STIFFNESS
    return parse_settings(data, "printer9 (calibration test)")


def perturbed_truth(seed: int, noise_mm: float = 0.05) -> TruthOptions:
    """Anchors moved up to 50 mm each (in any direction), zeros off by up to 30 mm."""
    rng = np.random.default_rng(seed)
    cables = options_of(printer9()).cables

    def shift() -> tuple[float, float, float]:
        v = rng.normal(size=3)
        x, y, z = v / np.linalg.norm(v) * rng.uniform(25.0, 50.0)
        return float(x), float(y), float(z)

    return TruthOptions(anchor_error_mm={c: shift() for c in cables},
                        zero_offset_mm={c: float(rng.uniform(-30.0, 30.0)) for c in cables},
                        stiffness_n_per_mm_m=STIFFNESS, encoder_noise_mm=noise_mm, seed=seed)


def collect(options: GcodeOptions, truth: TrueMachine) -> np.ndarray:
    readings = []
    geometry = options.geometry()
    for pose in collect_pattern(options):
        held = truth.pose(truth.free_lengths(geometry.lengths(pose[None, :])[0]), pose)
        readings.append(truth.tight_readings(held, options.calibration.tension_n))
    return np.array(readings)


def calibrated(s: Settings, cal: Calibration, flex: bool = False) -> Settings:
    """The settings after ``apply``: the edit made to printer9's own file text, parsed again."""
    import tomllib

    text = edit(Path("examples/printer9.toml").read_text(), changes(s, cal))
    data = tomllib.loads(text)
    data["planner"]["options"]["stiffness_n_per_mm_m"] = STIFFNESS
    data["planner"]["options"]["flex_compensation"] = flex
    data["transports"]["winches"] = {"kind": "sim"}
    return parse_settings(data, "printer9 (calibrated)")


def true_corners(s: Settings, truth: TrueMachine, original: Settings) -> list[float]:
    """Run SQUARE on ``s``; how far the nozzle truly was from the program's point as it passed each corner."""
    driver = Driver(s)
    planner = driver.machine.planner
    cables = options_of(s).cables
    index = [planner.axes.index(c) for c in cables]
    driver.load(SQUARE)
    driver.machine.fire(Event.START)
    best = [(np.inf, np.full(3, np.nan)) for _ in SQUARE_CORNERS]
    for _ in range(3000):
        driver.tick()
        if planner.job is None:  # the job ended
            break
        point = planner._runner.point()[:3]  # what the program asks for at this tick
        # Setpoint -> motor turns by these settings -> what the original settings read for them -> true length.
        commanded = np.array(driver.written())[index]
        turns = np.array([s.axes[c].turns_at_zero + s.axes[c].turns_per_mm * v
                          for c, v in zip(cables, commanded, strict=True)])
        read = np.array([(t - original.axes[c].turns_at_zero) / original.axes[c].turns_per_mm
                         for c, t in zip(cables, turns, strict=True)])
        for k, corner in enumerate(SQUARE_CORNERS):
            gap = float(np.linalg.norm(point - corner))
            if gap < best[k][0] and gap < 1.0:  # the true pose is solved for near the corners only
                best[k] = (gap, truth.pose(truth.free_lengths(read), point) - point)
    assert all(gap < 0.05 for gap, _ in best), [gap for gap, _ in best]  # corners are passed at junction speed
    return [float(np.linalg.norm(miss)) for _, miss in best]


def test_collect_solve_apply_recovers_anchors_zeros_and_the_printed_square() -> None:
    s = nominal()
    options = options_of(s)
    truth = TrueMachine(options, perturbed_truth(seed=7))
    assert np.max(np.linalg.norm(truth.geometry.anchors - options.geometry().anchors, axis=1)) > 25.0
    readings = collect(options, truth)
    assert readings.shape == (20, 9)
    cal = solve_settings(options, readings, tuple(f"pose{j + 1}" for j in range(len(readings))))
    assert cal.flags == []
    anchor_error = np.linalg.norm(cal.anchors_mm - truth.geometry.anchors, axis=1)
    assert np.max(anchor_error) < 1.0, anchor_error
    assert np.max(np.abs(cal.zero_offset_mm - truth.zero_offset_mm)) < 0.5
    assert np.max(cal.rms_mm(0, cal.used)) < 0.1  # per cable: about the encoders' noise
    before = true_corners(s, truth, s)
    after = true_corners(calibrated(s, cal), truth, s)
    both = true_corners(calibrated(s, cal, flex=True), truth, s)
    print(f"anchors within {np.max(anchor_error):.3f} mm, zeros within "
          f"{np.max(np.abs(cal.zero_offset_mm - truth.zero_offset_mm)):.3f} mm; square corners off by "
          f"{min(before):.1f}-{max(before):.1f} mm before, {min(after):.3f}-{max(after):.3f} mm after, "
          f"{max(both):.3f} mm with flex compensation too")
    assert min(before) > 10.0, before
    assert max(after) < 0.5, after  # what is left is the cables' sag under the effector
    assert max(both) < 0.1, both


def test_a_slipped_line_in_one_sample_is_flagged_by_name_and_left_out() -> None:
    s = nominal()
    options = options_of(s)
    truth = TrueMachine(options, perturbed_truth(seed=3))
    readings = collect(options, truth)
    readings[11, 4] += 3.0  # cable5 slipped on its drum while pose12 was read
    cal = solve_settings(options, readings, tuple(f"pose{j + 1}" for j in range(len(readings))))
    assert [(f.sample, f.cable) for f in cal.flags] == [("pose12", "cable5")]
    assert cal.flags[0].residual_mm == pytest.approx(3.0, abs=0.3)
    assert np.max(np.linalg.norm(cal.anchors_mm - truth.geometry.anchors, axis=1)) < 1.0
    changes(s, cal)  # a flagged reading does not stop apply; a flagged cable does (below)


def test_swapped_wires_flag_both_cables_and_apply_refuses() -> None:
    s = nominal()
    options = options_of(s)
    truth = TrueMachine(options, perturbed_truth(seed=5))
    readings = collect(options, truth)[:, [0, 2, 1, 3, 4, 5, 6, 7, 8]]  # cable2 and cable3 read each other's
    cal = solve_settings(options, readings, tuple(f"pose{j + 1}" for j in range(len(readings))))
    assert sorted(f.cable for f in cal.cable_flags) == ["cable2", "cable3"]
    assert "wired to another winch" in cal.cable_flags[0].reason
    with pytest.raises(CalibrationError, match="not applied: cable2"):
        changes(s, cal)


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(3, 6), st.integers(3, 4), st.integers(0, 2 ** 31 - 1))
def test_solver_finds_random_machines_exactly_without_noise(floor: int, top: int, seed: int) -> None:
    """Random frames (floor anchors on a ring, the others high, attach points off-centre), a random truth up to
    50 mm away, noiseless readings at the pattern's poses: the fit is the truth, in the gauge's frame."""
    rng = np.random.default_rng(seed)
    cables = floor + top
    angles = np.concatenate([np.arange(floor) * 2 * np.pi / floor, np.arange(top) * 2 * np.pi / top + 0.5])
    angles += rng.uniform(-0.2, 0.2, cables)
    radius = rng.uniform(1200.0, 2000.0, cables)
    z = np.where(np.arange(cables) < floor, 0.0, rng.uniform(3000.0, 4500.0, cables))
    anchors = np.column_stack([radius * np.cos(angles), radius * np.sin(angles), z])
    offsets = rng.uniform(-30.0, 30.0, (cables, 3))
    names = tuple(f"c{i}" for i in range(cables))
    geometry = CableGeometry(anchors, offsets)
    gauge = Gauge.choose(names, anchors)
    inside = np.array([0.0, 0.0, 1000.0])
    moved = anchors + rng.uniform(-50.0, 50.0, anchors.shape) / np.sqrt(3.0)
    true_anchors, _ = gauge.place(moved - offsets, offsets, np.zeros((0, 3)), anchors, inside)
    zeros = rng.uniform(-30.0, 30.0, cables)
    poses = pattern(geometry, np.array([-600.0, -600.0, 300.0]), np.array([600.0, 600.0, 2500.0]), 20, 0.95,
                    lambda p: np.empty(0, dtype=int))
    readings = CableGeometry(true_anchors, offsets).lengths(poses) + zeros
    cal = solve(names, geometry, readings, tuple(f"p{j}" for j in range(20)), gauge, inside)
    assert cal.flags == []
    np.testing.assert_allclose(cal.anchors_mm, true_anchors, atol=1e-6)
    np.testing.assert_allclose(cal.zero_offset_mm, zeros, atol=1e-6)
    np.testing.assert_allclose(cal.poses_mm, poses, atol=1e-6)


def test_drum_scales_are_fitted_relative_to_their_mean() -> None:
    rng = np.random.default_rng(2)
    options = options_of(nominal())
    geometry = options.geometry()
    names = options.cables
    gauge = Gauge.of(options)
    home = np.array(options.home_mm)
    scales = rng.uniform(-0.002, 0.002, 9)
    scales -= scales.mean()
    poses = collect_pattern(options)
    readings = (1.0 + scales) * geometry.lengths(poses) + 5.0
    cal = solve(names, geometry, readings, tuple(f"p{j}" for j in range(len(poses))), gauge, home,
                FitOptions(fit_scale=True))
    np.testing.assert_allclose(cal.scale, scales, atol=1e-6)
    np.testing.assert_allclose(cal.zero_offset_mm, 5.0, atol=1e-3)


@pytest.mark.parametrize(("mutate", "message"), [
    (lambda r: r[:4], "9 cables need at least 6 samples for a fit \\(got 4\\)"),
    (lambda r: r[:, :8], "one reading per cable \\(9\\)"),
    (lambda r: np.where(np.arange(9) == 6, np.nan, r), "sample 'pose1': cable7 reading is not a finite number"),
])
def test_bad_calibration_data_gets_a_specific_error(mutate: object, message: str) -> None:
    options = options_of(nominal())
    readings = options.geometry().lengths(collect_pattern(options))
    with pytest.raises(CalibrationError, match=message):
        solve_settings(options, mutate(readings), tuple(f"pose{j + 1}" for j in range(20)))


def test_poses_on_one_line_do_not_determine_the_machine() -> None:
    """Each anchor could then turn about the line: the fit says so instead of returning one of them."""
    options = options_of(nominal())
    poses = collect_pattern(options)
    poses[:, :2] = 0.0
    readings = options.geometry().lengths(poses)
    with pytest.raises(CalibrationError, match="the poses must spread through the volume"):
        solve_settings(options, readings, tuple(f"pose{j + 1}" for j in range(20)))


def test_a_gauge_needs_three_floor_anchors() -> None:
    data = printer9().model_dump(mode="python")
    data["planner"]["options"]["anchors_mm"]["cable2"] = [750.0, 1299.038, 10.0]
    data["planner"]["options"]["anchors_mm"]["cable3"] = [-750.0, 1299.038, 10.0]
    data["planner"]["options"]["anchors_mm"]["cable4"] = [-1500.0, 0.0, 10.0]
    data["planner"]["options"]["anchors_mm"]["cable5"] = [-750.0, -1299.038, 10.0]
    options = GcodeOptions.model_validate(data["planner"]["options"])
    with pytest.raises(CalibrationError, match=r"found 2 at the lowest height: name them in calibration\.gauge_plane"):
        Gauge.of(options)
    named = options.model_copy(update={"calibration": options.calibration.model_copy(
        update={"gauge_plane": ["cable1", "cable2", "cable3"], "gauge_x": "cable9"})})
    with pytest.raises(CalibrationError, match="gauge_x 'cable9' must be one of the gauge plane's cables"):
        Gauge.of(named)


def test_apply_edits_the_file_and_keeps_its_comments() -> None:
    s = nominal()
    options = options_of(s)
    truth = TrueMachine(options, perturbed_truth(seed=7, noise_mm=0.0))
    cal = solve_settings(options, collect(options, truth), tuple(f"pose{j + 1}" for j in range(20)))
    text = Path("examples/printer9.toml").read_text()
    new = edit(text, changes(s, cal))
    assert "turns_per_mm = 0.0079577   # 40 mm drum: 125.66 mm of cable a turn" in new
    assert new.count("turns_at_zero = ") == 9
    after = calibrated(s, cal)
    assert isinstance(after.axes["cable1"], LinearAxis)
    np.testing.assert_allclose(options_of(after).geometry().anchors, cal.anchors_mm, atol=1e-3)
    with pytest.raises(CalibrationError, match=r"no \[planner.options.anchors_mm\] table"):
        edit("[axes.cable2]\nmin_mm = 1\n", changes(s, cal))


def test_tetherctl_calibrate_solve_then_apply_writes_the_settings(tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    from tether.protocol.cli import main

    config = tmp_path / "printer9.toml"
    config.write_text(Path("examples/printer9.toml").read_text().replace(
        "tension_max_n = 2500.0", f"tension_max_n = 2500.0\nstiffness_n_per_mm_m = {STIFFNESS}"))
    s = nominal()
    options = options_of(s)
    truth = TrueMachine(options, perturbed_truth(seed=7))
    readings = collect(options, truth)
    samples = {"cables": list(reversed(options.cables)),  # any order: they are named
               "samples": [{"name": f"pose{j + 1}", "readings_mm": row[::-1].tolist()}
                           for j, row in enumerate(readings)]}
    (tmp_path / "samples.json").write_text(json.dumps(samples))
    result = tmp_path / "result.json"
    assert main(["calibrate", "solve", str(tmp_path / "samples.json"), "--config", str(config),
                 "--out", str(result)]) == 0
    assert "cable9" in capsys.readouterr().out
    assert main(["calibrate", "apply", str(result), "--config", str(config), "--no-reload"]) == 0
    shown = capsys.readouterr().out
    assert "[axes.cable1] turns_at_zero: 0 -> " in shown and f"wrote {config}" in shown
    after = options_of(load_settings(config))
    assert np.max(np.linalg.norm(after.geometry().anchors - truth.geometry.anchors, axis=1)) < 1.0
    samples["samples"][3]["readings_mm"] = [1.0, 2.0]
    (tmp_path / "samples.json").write_text(json.dumps(samples))
    assert main(["calibrate", "solve", str(tmp_path / "samples.json"), "--config", str(config)]) == 2
    assert "samples[3] (pose4): readings_mm must be 9 numbers" in capsys.readouterr().err
