"""``tetherctl calibrate``: the cable printer's calibration from its own encoders (no daemon needed to solve).

``pattern`` prints the poses to hold the effector at; ``collect`` reads them through a running tetherd (the machine
moves itself through the pattern, or ``--manual``: the operator moves the effector by hand) into a samples file;
``solve SAMPLES`` fits anchors and zero offsets to the
encoder readings taken there and writes the result; ``apply RESULT`` shows what changes in the settings file,
checks the new file as tetherd would, writes it and asks a running tetherd to reload it. The samples file is JSON:
``{"cables": ["cable1", ...], "samples": [{"name": "pose1", "readings_mm": [...]}, ...]}``, one reading per cable
in that order, in the axes' own mm (what ``tetherctl status`` shows as each axis' feedback position).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.table import Table
from rich.text import Text

from tether.protocol.cli import EXIT_ERROR, EXIT_OK, CommandFactory, _print_json, command_group
from tether.protocol.client import Client

#: How often collect polls the daemon's status while a move to a pose runs.
POLL_S = 0.05

EXIT_USAGE = 2


class _Usage(Exception):
    """A file or setting the command cannot use: printed as the error, exit 2."""


def _options(config: str) -> tuple[Any, Any]:
    from tether.daemon.settings import SettingsError, load_settings
    from tether.planners.gcode.options import GcodeOptions

    try:
        settings = load_settings(Path(config))
    except SettingsError as exc:
        raise _Usage(str(exc)) from None
    if settings.planner.kind != "gcode":
        raise _Usage(f"{config} drives the {settings.planner.kind!r} planner: calibration is for the cable printer")
    return settings, GcodeOptions.model_validate(settings.planner.options)


def _read_json(path: str, what: str) -> dict[str, Any]:
    try:
        data = json.loads(Path(path).read_text())
    except OSError as exc:
        raise _Usage(f"{path}: cannot read the {what}: {exc.strerror}") from None
    except json.JSONDecodeError as exc:
        raise _Usage(f"{path}: not JSON ({exc.msg}, line {exc.lineno})") from None
    if not isinstance(data, dict):
        raise _Usage(f"{path}: the {what} must be a JSON object")
    return data


def read_samples(path: str, cables: tuple[str, ...]) -> tuple[tuple[str, ...], np.ndarray]:
    """Sample names and (k, n) readings in the settings' cable order; errors name the sample and field."""
    data = _read_json(path, "samples")
    named = data.get("cables")
    if not isinstance(named, list) or sorted(map(str, named)) != sorted(cables):
        raise _Usage(f"{path}: \"cables\" must list the settings' cables ({', '.join(cables)}), got {named!r}")
    order = [named.index(c) for c in cables]
    samples = data.get("samples")
    if not isinstance(samples, list) or not samples:
        raise _Usage(f"{path}: \"samples\" must be a non-empty list")
    names, rows = [], []
    for j, sample in enumerate(samples):
        readings = sample.get("readings_mm") if isinstance(sample, dict) else None
        name = str(sample.get("name", f"sample{j + 1}")) if isinstance(sample, dict) else f"sample{j + 1}"
        if not isinstance(readings, list) or len(readings) != len(cables) or not all(
                isinstance(v, int | float) and not isinstance(v, bool) for v in readings):
            raise _Usage(f"{path}: samples[{j}] ({name}): readings_mm must be {len(cables)} numbers")
        names.append(name)
        rows.append([float(readings[i]) for i in order])
    if len(set(names)) != len(names):
        raise _Usage(f"{path}: two samples share a name")
    return tuple(names), np.array(rows)


def _pattern(args: argparse.Namespace, out: Console) -> int:
    from tether.planners.gcode.calibration import collect_pattern

    _, options = _options(args.config)
    poses = collect_pattern(options)
    if args.json:
        _print_json(out, {"poses_mm": poses.round(3).tolist(), "tension_n": options.calibration.tension_n})
        return EXIT_OK
    table = Table(title=f"hold the effector still at each pose, cables at {options.calibration.tension_n:g} N")
    for heading in ("pose", "x mm", "y mm", "z mm"):
        table.add_column(heading, justify="right")
    for j, p in enumerate(poses):
        table.add_row(f"pose{j + 1}", *(f"{v:.1f}" for v in p))
    out.print(table)
    return EXIT_OK


def _write_samples(path: str, cables: list[str], samples: list[dict[str, Any]]) -> None:
    """The samples file, written whole after every sample (an interrupted collect keeps what it read)."""
    target = Path(path)
    tmp = target.with_name(f".{target.name}.tmp")
    tmp.write_text(json.dumps({"cables": cables, "samples": samples}, indent=1) + "\n")
    os.replace(tmp, target)


async def move_to(client: Client, gcode_mm: np.ndarray, feed_mm_min: float, name: str) -> None:
    """One small job through the planner and the limits layer: a straight move to ``gcode_mm`` (G-code frame)."""
    x, y, z = (f"{v:.3f}" for v in gcode_mm)
    await client.call("load", {"program": f"G21\nG90\nG1 X{x} Y{y} Z{z} F{feed_mm_min:.0f}\n", "name": name})
    await client.call("start")
    while True:
        status = await client.call("status")
        if status["state"] in ("fault", "estop"):
            raise _Stopped(f"the move to {name} ended in {status['state']}: {status['reason']}")
        if status["state"] == "idle" and status["job"] is None:
            return
        await asyncio.sleep(POLL_S)


class _Stopped(Exception):
    """The machine stopped collect (a fault, an e-stop): the message says why."""


async def _sample(client: Client, name: str, out: Console) -> dict[str, Any]:
    reading = await client.call("calibrate.sample", {"name": name}, timeout=None)
    spread = max(reading["spread_mm"])
    out.print(f"{name}: read {reading['count']} times over the still window (spread up to {spread:.3f} mm)")
    return {"name": name, "readings_mm": [round(float(v), 4) for v in reading["readings_mm"]]}


async def _collect_pattern(client: Client, options: Any, out: Console, path: str) -> list[dict[str, Any]]:
    from tether.planners.gcode.calibration import collect_pattern, tour

    poses = collect_pattern(options)
    status = await client.call("status")
    if status["state"] != "idle":
        raise _Usage(f"the machine is {status['state']}"
                     + (f" with job {status['job']['name']} loaded" if status["job"] else "")
                     + ": collect --pattern moves it, so it starts from idle (stop the job, or clear)")
    feed = 60.0 * (options.calibration.collect_speed_mm_s or options.max_speed_mm_s)
    origin = np.array(options.origin_mm)
    samples: list[dict[str, Any]] = []
    order = tour(poses, np.array(options.home_mm))
    for step, k in enumerate(order):
        name = f"pose{k + 1}"
        out.print(f"[{step + 1}/{len(order)}] {name} at {', '.join(f'{v:.0f}' for v in poses[k])} mm")
        await move_to(client, poses[k] - origin, feed, f"calibrate {name}")
        await client.call("calibrate.tension")
        try:
            samples.append(await _sample(client, name, out))
        finally:
            await client.call("calibrate.release")
        _write_samples(path, list(options.cables), samples)
    return samples


async def _collect_manual(client: Client, options: Any, out: Console, path: str) -> list[dict[str, Any]]:
    from tether.planners.gcode.calibration import minimum_samples

    await client.call("calibrate.tension")
    out.print(f"every cable is held at {options.calibration.tension_n:g} N: move the effector by hand through the "
              "volume; at each pose hold it still and press Enter to read it, q then Enter to finish")
    samples: list[dict[str, Any]] = []
    while True:
        line = await asyncio.to_thread(sys.stdin.readline)
        if not line or line.strip().lower() == "q":
            break
        samples.append(await _sample(client, f"pose{len(samples) + 1}", out))
        _write_samples(path, list(options.cables), samples)
    await client.call("calibrate.release")
    fewest = minimum_samples(len(options.cables), options.calibration.fit_scale)
    if len(samples) < fewest:
        out.print(f"only {len(samples)} poses: solve needs at least {fewest} (20 spread through the volume are "
                  "plenty)")
    return samples


async def _collect(client: Client, args: argparse.Namespace, out: Console) -> int:
    try:
        _, options = _options(args.config)
        collect = _collect_manual if args.manual else _collect_pattern
        try:
            samples = await collect(client, options, out, args.out)
        except BaseException:
            with contextlib.suppress(Exception):  # never leave the cables pulling: release, whatever went wrong
                await client.call("calibrate.release")
            raise
    except (_Usage, _Stopped) as exc:
        Console(stderr=True, markup=False).print(Text.assemble(("error: ", "bold red"), str(exc)), soft_wrap=True)
        return EXIT_USAGE if isinstance(exc, _Usage) else EXIT_ERROR
    out.print(f"wrote {len(samples)} samples to {args.out}: `tetherctl calibrate solve {args.out} --config "
              f"{args.config}` fits them", soft_wrap=True)
    return EXIT_OK


def result_dict(cal: Any) -> dict[str, Any]:
    used = cal.used
    return {"cables": list(cal.cables), "samples": list(cal.samples),
            "anchors_mm": {c: [round(float(v), 4) for v in a] for c, a in zip(cal.cables, cal.anchors_mm, strict=True)},
            "zero_offset_mm": {c: round(float(z), 4) for c, z in zip(cal.cables, cal.zero_offset_mm, strict=True)},
            "scale": {c: float(s) for c, s in zip(cal.cables, cal.scale, strict=True)},
            "anchor_sigma_mm": {c: round(float(s), 4) for c, s in zip(cal.cables, cal.anchor_sigma_mm, strict=True)},
            "rms_per_cable_mm": dict(zip(cal.cables, cal.rms_mm(0, used).round(4).tolist(), strict=True)),
            "rms_per_sample_mm": dict(zip(cal.samples, cal.rms_mm(1, used).round(4).tolist(), strict=True)),
            "residuals_mm": cal.residuals_mm.round(4).tolist(), "poses_mm": cal.poses_mm.round(3).tolist(),
            "flags": [{"sample": f.sample, "cable": f.cable, "residual_mm": round(f.residual_mm, 4),
                       "reason": f.reason} for f in cal.flags]}


def calibration_of(data: dict[str, Any], path: str) -> Any:
    """A result file back as a Calibration (what apply needs of it)."""
    from tether.planners.gcode.calibration import Calibration, Flag

    try:
        cables = tuple(data["cables"])
        return Calibration(cables, tuple(data["samples"]), np.array([data["anchors_mm"][c] for c in cables]),
                           np.array([data["zero_offset_mm"][c] for c in cables]),
                           np.array([data["scale"][c] for c in cables]), np.array(data["poses_mm"]),
                           np.array(data["residuals_mm"]), np.array([data["anchor_sigma_mm"][c] for c in cables]),
                           [Flag(f["sample"], f["cable"], f["residual_mm"], f["reason"]) for f in data["flags"]])
    except (KeyError, TypeError, ValueError) as exc:
        raise _Usage(f"{path}: not a calibration result of `tetherctl calibrate solve` ({exc!s})") from None


def _solve(args: argparse.Namespace, out: Console) -> int:
    from tether.planners.gcode.calibration import solve_settings

    _, options = _options(args.config)
    names, readings = read_samples(args.samples, options.cables)
    cal = solve_settings(options, readings, names)
    result = result_dict(cal)
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    if args.json:
        _print_json(out, result)
    else:
        old = options.geometry().anchors
        table = Table(title=f"{len(names)} samples: fitted anchors and zeros (gauge: the floor anchors' plane)")
        for heading in ("cable", "anchor mm", "moved mm", "± mm", "zero mm", "rms mm"):
            table.add_column(heading, justify="right")
        for i, c in enumerate(cal.cables):
            table.add_row(c, ", ".join(f"{v:.2f}" for v in cal.anchors_mm[i]),
                          f"{np.linalg.norm(cal.anchors_mm[i] - old[i]):.2f}", f"{cal.anchor_sigma_mm[i]:.2f}",
                          f"{cal.zero_offset_mm[i]:+.2f}", f"{result['rms_per_cable_mm'][c]:.3f}")
        out.print(table)
        for f in cal.flags:
            where = f"{f.sample}, {f.cable}" if f.sample else f.cable
            out.print(Text.assemble(("flagged: ", "bold red"), f"{where}: {f.reason}"), soft_wrap=True)
    return EXIT_ERROR if cal.cable_flags else EXIT_OK


def _apply(args: argparse.Namespace, out: Console) -> int:
    from tether.daemon.machine import Machine
    from tether.daemon.settings import SettingsError, load_settings
    from tether.planners.gcode.calibration_settings import changes, edit

    settings, _ = _options(args.config)
    cal = calibration_of(_read_json(args.result, "calibration result"), args.result)
    todo = changes(settings, cal)
    for c in todo:
        out.print(Text.assemble((f"[{c.table}] {c.key}: ", "bold"), (f"{c.old}", "red"), " -> ", (c.new, "green")),
                  soft_wrap=True)
    for f in cal.flags:
        out.print(Text.assemble(("left out of the fit: ", "yellow"), f"{f.sample}, {f.cable}: {f.reason}"),
                  soft_wrap=True)
    path = Path(args.config)
    text = edit(path.read_text(), todo)
    # Checked as tetherd checks a reload (the whole file, then the machine built on it) before it is written.
    with tempfile.NamedTemporaryFile("w", dir=path.parent, suffix=".toml", delete=False) as tmp:
        tmp.write(text)
    try:
        try:
            Machine(load_settings(Path(tmp.name)))
        except SettingsError as exc:
            raise _Usage(f"the calibrated settings would not load: {exc}") from None
        if args.dry_run:
            return EXIT_OK
        os.replace(tmp.name, path)
    finally:
        if os.path.exists(tmp.name):
            os.unlink(tmp.name)
    out.print(f"wrote {path}", soft_wrap=True)
    if args.no_reload:
        return EXIT_OK
    from tether.protocol import connect

    try:
        connect.call(args.socket or connect.client_socket_path(), "reload", {}, timeout=args.timeout)
    except connect.ConnectError:
        out.print("no tetherd to reload: it reads the new settings when it starts")
        return EXIT_OK
    out.print("tetherd reloaded the settings")
    return EXIT_OK


def _guarded(run: Any) -> Any:
    def inner(args: argparse.Namespace, out: Console) -> int:
        from tether.planners.gcode.calibration import CalibrationError

        try:
            code: int = run(args, out)
            return code
        except (_Usage, CalibrationError) as exc:
            Console(stderr=True, markup=False).print(Text.assemble(("error: ", "bold red"), str(exc)),
                                                     soft_wrap=True)
            return EXIT_USAGE if isinstance(exc, _Usage) else EXIT_ERROR

    return inner


def register(command: CommandFactory) -> None:
    group = command_group(command("calibrate"), "calibrate_command")
    pattern = group("pattern", "the poses to read the encoders at, within the build volume", offline=_guarded(_pattern))
    collect = group("collect", "read the encoders at still poses through a running tetherd, the cables held at "
                    "the calibration tension: the machine moves through the pattern, or --manual", run=_collect)
    collect.add_argument("--out", metavar="SAMPLES", required=True, help="the samples file to write (JSON), for solve")
    mode = collect.add_mutually_exclusive_group()
    mode.add_argument("--pattern", action="store_true", help="move through the pattern's poses (the default)")
    mode.add_argument("--manual", action="store_true", help="hold the cables tight while the effector is moved by "
                      "hand: Enter reads each still pose, q finishes")
    solve = group("solve", "fit anchors and zero offsets to the readings in SAMPLES (JSON); exit 1 when a cable "
                  "does not fit", offline=_guarded(_solve))
    solve.add_argument("samples", metavar="SAMPLES")
    solve.add_argument("--out", metavar="RESULT", help="write the result here (JSON), for apply")
    apply = group("apply", "show and write a solve's result into the settings file, then reload tetherd",
                  offline=_guarded(_apply))
    apply.add_argument("result", metavar="RESULT")
    apply.add_argument("--dry-run", action="store_true", help="show and check the change, write nothing")
    apply.add_argument("--no-reload", action="store_true", help="do not ask a running tetherd to reload")
    for sub in (pattern, collect, solve, apply):
        sub.add_argument("--config", metavar="SETTINGS", required=True, help="the machine's settings file")
