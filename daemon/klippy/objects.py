"""The printer objects Moonraker and its clients read (Klipper's Status Reference), filled from tether's state.

tether controls no heaters: there is no ``heater_bed`` object, ``heaters`` lists none, and ``extruder`` (the
filament drive tether does run) carries no temperature at all rather than an invented one; clients show no
temperature panel for a printer whose ``heaters.available_heaters`` is empty.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from tether.daemon.klippy.machine import Geometry, Modal, PrintJob
from tether.daemon.settings import Settings
from tether.daemon.snapshot import Snapshot
from tether.protocol import messages as m
from tether.protocol.states import LATCHED, MOVING, State

OBJECTS = ("webhooks", "configfile", "print_stats", "virtual_sdcard", "toolhead", "gcode_move", "pause_resume",
           "idle_timeout", "display_status", "motion_report", "heaters", "extruder", "tether")


def klippy_state(snap: Snapshot | None) -> tuple[str, str]:
    """webhooks' (state, state_message): Klipper's startup / ready / shutdown, from tether's state."""
    if snap is None:
        return "startup", "tether's real-time core is starting"
    if snap.state is State.ESTOP:
        return "shutdown", f"Emergency stop: {snap.reason or 'estop'} (tether latched in e-stop; FIRMWARE_RESTART " \
            "clears it)"
    if snap.state is State.FAULT:
        return "shutdown", f"tether fault: {snap.reason or 'fault'} (FIRMWARE_RESTART clears it)"
    return "ready", "Printer is ready"


def _r(values: Any, digits: int = 4) -> list[float]:
    return [round(float(v), digits) for v in values]


@dataclass
class Context:
    """Everything one status is built from."""

    settings: Settings
    gcodes_dir: str | None
    geometry: Geometry
    snap: Snapshot | None
    status: m.StatusResult | None
    modal: Modal
    job: PrintJob | None
    configfile: dict[str, Any]  # configfile(ctx), built once per settings


def build_all(ctx: Context) -> dict[str, dict[str, Any]]:
    """Every object's fields now."""
    state, message = klippy_state(ctx.snap)
    out: dict[str, dict[str, Any]] = {"webhooks": {"state": state, "state_message": message},
                                      "configfile": ctx.configfile}
    opts = ctx.geometry.options
    snap = ctx.snap
    if snap is None:
        xyz, e_mm, speed_mm_s = [0.0, 0.0, 0.0], 0.0, 0.0
        lengths: list[float] = []
    else:
        effector = ctx.geometry.effector_mm(snap)
        xyz = [float(v) for v in effector]
        e_mm = ctx.geometry.e_mm(snap)
        speed_mm_s = ctx.geometry.speed_mm_s(snap, effector)
        lengths = ctx.geometry.lengths_mm(snap)
    job, modal = ctx.job, ctx.modal
    printing = job is not None and job.active
    running = snap is not None and snap.state in MOVING
    progress = job.progress if job is not None else 0.0
    out["print_stats"] = {
        "filename": job.filename if job is not None else "",
        "total_duration": round(job.total_duration_s, 3) if job is not None else 0.0,
        "print_duration": round(job.print_duration_s, 3) if job is not None else 0.0,
        "filament_used": round(job.filament_used_mm, 3) if job is not None else 0.0,
        "state": job.state if job is not None else "standby",
        "message": job.message if job is not None else "",
        "info": {"total_layer": None, "current_layer": None}}
    out["virtual_sdcard"] = {
        "file_path": job.path if printing and job is not None else None, "progress": round(progress, 5),
        "is_active": bool(printing and running and snap is not None and snap.state is not State.PAUSED),
        "file_position": job.file_position if job is not None else 0,
        "file_size": job.size_bytes if job is not None else 0}
    low = [lo - o for lo, o in zip(opts.build_volume.min_mm, opts.origin_mm, strict=True)]
    high = [hi - o for hi, o in zip(opts.build_volume.max_mm, opts.origin_mm, strict=True)]
    speed_factor = snap.speed_factor if snap is not None and snap.job is not None else modal.speed_factor
    # A print's factor is the planner's (set live); console moves scale their own E by the modal one.
    live = snap.planner.get("extrude_factor") if snap is not None and snap.job is not None and printing else None
    extrude_factor = float(live) if live is not None else modal.extrude_factor
    position = [*xyz, e_mm]
    out["toolhead"] = {
        "homed_axes": "xyz" if snap is not None and snap.state not in LATCHED else "",
        "axis_minimum": _r([*low, 0.0]), "axis_maximum": _r([*high, 0.0]), "position": _r(position),
        "print_time": round(job.print_duration_s, 3) if job is not None else 0.0,
        "estimated_print_time": round(time.monotonic(), 3), "stalls": 0, "extruder": "extruder",
        "max_velocity": opts.max_speed_mm_s, "max_accel": opts.max_accel_mm_s2,
        "minimum_cruise_ratio": 0.5, "square_corner_velocity": opts.square_corner_velocity_mm_s}
    origin = modal.homing_origin_mm
    out["gcode_move"] = {
        "speed_factor": round(speed_factor, 4), "speed": round(modal.feed_mm_s * 60.0, 3),
        "extrude_factor": round(extrude_factor, 4), "absolute_coordinates": modal.absolute_coordinates,
        "absolute_extrude": modal.absolute_extrude, "homing_origin": _r(origin), "position": _r(position),
        "gcode_position": _r([p - o for p, o in zip(position, origin, strict=True)])}
    out["pause_resume"] = {"is_paused": job is not None and job.state == "paused"}
    out["idle_timeout"] = {"state": "Printing" if running else "Ready" if snap is not None else "Idle",
                           "printing_time": round(job.print_duration_s, 3) if job is not None else 0.0}
    out["display_status"] = {"progress": round(progress, 5), "message": modal.message}
    out["motion_report"] = {"live_position": _r(position), "live_velocity": round(speed_mm_s, 3),
                            "live_extruder_velocity": round(
                                snap.velocity[ctx.geometry.extruder_index], 3)
                            if snap is not None and ctx.geometry.extruder_index is not None else 0.0,
                            "steppers": [], "trapq": []}
    out["heaters"] = {"available_heaters": [], "available_sensors": [], "available_monitors": []}
    out["extruder"] = {"can_extrude": True, "pressure_advance": 0.0, "smooth_time": 0.0,
                       "motion_queue": None, "position_mm": round(e_mm, 4),
                       "heater": "none: tether controls no heaters and reports no temperature"}
    out["tether"] = _tether(ctx, lengths, xyz)
    return out


def _tether(ctx: Context, lengths: list[float], xyz: list[float]) -> dict[str, Any]:
    snap = ctx.snap
    opts = ctx.geometry.options
    out: dict[str, Any] = {"machine": ctx.settings.machine.name, "cables": list(opts.cables),
                           "lengths_mm": _r(lengths, 3), "state": snap.state.value if snap is not None else None,
                           "reason": snap.reason if snap is not None else None,
                           "trims_mm": dict(snap.planner.get("trims_mm", {})) if snap is not None else {},
                           "tension_min_n": opts.tension_min_n, "tension_max_n": opts.tension_max_n}
    if snap is not None:
        tensions, feasible = ctx.geometry.tensions_n(np.array(xyz))
        out["tensions_n"], out["tension_feasible"] = tensions, feasible
    if ctx.status is not None:
        loop = ctx.status.loop
        out["loop"] = {"rate_hz": loop.rate_hz, "ticks": loop.ticks, "late_ticks": loop.late_ticks,
                       "lateness_p99_us": loop.lateness_p99_us}
    return out


def configfile(ctx: Context) -> dict[str, Any]:
    """The settings in the shape clients read them: [printer], [virtual_sdcard], per-axis sections."""
    opts = ctx.geometry.options
    low = [lo - o for lo, o in zip(opts.build_volume.min_mm, opts.origin_mm, strict=True)]
    high = [hi - o for hi, o in zip(opts.build_volume.max_mm, opts.origin_mm, strict=True)]
    settings: dict[str, Any] = {
        "printer": {"kinematics": "winch", "max_velocity": opts.max_speed_mm_s, "max_accel": opts.max_accel_mm_s2,
                    "square_corner_velocity": opts.square_corner_velocity_mm_s},
        "virtual_sdcard": {"path": ctx.gcodes_dir or "", "on_error_gcode": ""},
        "pause_resume": {}, "display_status": {},
        # Built into tether's console, not macros; clients look for these sections to offer the buttons.
        **{f"gcode_macro {name}": {"description": f"{name.upper()}: built into tether", "gcode": ""}
           for name in ("pause", "resume", "cancel_print")},
        "extruder": {},  # tether knows no nozzle or filament diameter: no number is made up
    }
    for axis, lo, hi in zip("xyz", low, high, strict=True):
        settings[f"stepper_{axis}"] = {"position_min": round(lo, 3), "position_max": round(hi, 3),
                                       "position_endstop": round(float(opts.home_mm["xyz".index(axis)]
                                                                       - opts.origin_mm["xyz".index(axis)]), 3)}
    for axis_name, axis_settings in ctx.settings.axes.items():
        settings[f"tether_axis {axis_name}"] = axis_settings.model_dump(mode="json")
    config = {section: {k: str(v) for k, v in values.items()} for section, values in settings.items()}
    return {"config": config, "settings": settings, "save_config_pending": False,
            "save_config_pending_items": {}, "warnings": []}
