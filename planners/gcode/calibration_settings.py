"""What a calibration changes in a settings file, and the edit itself (the file's text, comments kept).

The fit's anchors go to ``[planner.options.anchors_mm]``. A zero offset z (reading minus true length) moves the
axis' ``turns_at_zero`` by z · turns_per_mm, so the axis then reads the true length; a drum scale s multiplies
``turns_per_mm`` by 1 + s. Each cable axis' ``home_mm`` becomes its length at the effector's home with the new
anchors (the settings check holds them equal). Spool-mapped axes are refused: their zero would need the spool's
own parameters moved, which this does not do yet.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from tether.daemon.settings import LinearAxis, Settings
from tether.planners.gcode.cables import CableGeometry
from tether.planners.gcode.calibration import Calibration, CalibrationError
from tether.planners.gcode.options import GcodeOptions


@dataclass(frozen=True)
class Change:
    table: str  # dotted TOML table, e.g. "axes.cable1"
    key: str
    old: str | None  # as TOML writes it; None: not in the file before
    new: str


def _number(value: float) -> str:
    return f"{value:.6f}".rstrip("0").rstrip(".") if abs(value) < 1e6 else repr(value)


def _vector(values: np.ndarray) -> str:
    return "[" + ", ".join(f"{round(float(v), 3) + 0.0:.3f}" for v in values) + "]"  # + 0.0: no "-0.000"


def changes(settings: Settings, calibration: Calibration) -> list[Change]:
    """The edits ``calibration`` makes to ``settings``; refused (CalibrationError) when a cable was flagged."""
    bad = calibration.cable_flags
    if bad:
        raise CalibrationError("not applied: " + "; ".join(f"{f.cable}: {f.reason}" for f in bad)
                               + " (fix it and collect again)")
    options = GcodeOptions.model_validate(settings.planner.options)
    if tuple(options.cables) != calibration.cables:
        raise CalibrationError(f"the calibration is of cables {', '.join(calibration.cables)}; the settings have "
                               f"{', '.join(options.cables)}")
    out: list[Change] = []
    old = options.geometry()
    new_geometry = CableGeometry(calibration.anchors_mm, old.offsets)
    home = new_geometry.lengths(np.array([options.home_mm]))[0]
    for i, cable in enumerate(options.cables):
        out.append(Change("planner.options.anchors_mm", cable, _vector(old.anchors[i]),
                          _vector(calibration.anchors_mm[i])))
        axis = settings.axes[cable]
        if not isinstance(axis, LinearAxis) or axis.spool is not None:
            raise CalibrationError(f"axes.{cable}: only a linear axis without a spool table can take a zero "
                                   "offset here")
        table = f"axes.{cable}"
        zero_turns = axis.turns_at_zero + float(calibration.zero_offset_mm[i]) * axis.turns_per_mm
        out.append(Change(table, "turns_at_zero", _number(axis.turns_at_zero), _number(zero_turns)))
        if calibration.scale[i] != 0.0:
            out.append(Change(table, "turns_per_mm", _number(axis.turns_per_mm),
                              _number(axis.turns_per_mm * (1.0 + float(calibration.scale[i])))))
        out.append(Change(table, "home_mm", _number(axis.home_mm), _number(float(home[i]))))
    return [c for c in out if c.old != c.new]


_HEADER = re.compile(r"^\s*\[([^\[\]]+)\]\s*(#.*)?$")


def edit(text: str, edits: list[Change]) -> str:
    """``text`` with each change made in its table: the key's line replaced (its comment kept), or a new line
    after the table's last key. A table the file writes inline, or does not have, is an error naming it."""
    lines = text.splitlines(keepends=True)
    for change in edits:
        start = next((n for n, line in enumerate(lines) if (m := _HEADER.match(line))
                      and m.group(1).strip().replace('"', "") == change.table), None)
        if start is None:
            raise CalibrationError(f"the settings file has no [{change.table}] table to write {change.key} in "
                                   "(write that table out, not inline)")
        end = next((n for n in range(start + 1, len(lines)) if _HEADER.match(lines[n])), len(lines))
        key = re.compile(rf"^(\s*{re.escape(change.key)}\s*=\s*)([^#\n]*?)(\s*(#.*)?)$")
        for n in range(start + 1, end):
            m = key.match(lines[n].rstrip("\n"))
            if m:
                lines[n] = f"{m.group(1)}{change.new}{m.group(3)}\n"
                break
        else:
            last = max((n for n in range(start + 1, end) if lines[n].strip() and not lines[n].lstrip()
                        .startswith("#")), default=start)
            lines.insert(last + 1, f"{change.key} = {change.new}\n")
    return "".join(lines)
