"""``[planner.options]`` of the G-code cable planner: the machine's geometry, limits and policies."""

from __future__ import annotations

import math
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from tether.planners.base import AxisSpec, FloatArray
from tether.planners.gcode.cables import CableGeometry
from tether.planners.gcode.interpreter import InterpreterOptions, Limits
from tether.planners.gcode.motion import MachineLimits
from tether.planners.gcode.tension import TensionLimits

Vec3 = tuple[float, float, float]
LIVE: dict[str, Any] = {"live": True}


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class AxisMaxima(_Model):
    """Per-axis maxima of the G-code frame; M201/M203 may lower them, never raise them."""

    x: float = Field(gt=0.0)
    y: float = Field(gt=0.0)
    z: float = Field(gt=0.0)
    e: float = Field(gt=0.0)

    def values(self) -> tuple[float, float, float, float]:
        return self.x, self.y, self.z, self.e


class BuildVolume(_Model):
    """The box the nozzle may reach, machine frame, mm."""

    min_mm: Vec3
    max_mm: Vec3

    @model_validator(mode="after")
    def _ordered(self) -> BuildVolume:
        if not all(lo < hi for lo, hi in zip(self.min_mm, self.max_mm, strict=True)):
            raise ValueError("build_volume.min_mm must be below max_mm on every axis")
        return self


class CalibrationOptions(_Model):
    """``[planner.options.calibration]``: how ``tetherctl calibrate`` collects and fits."""

    tension_n: float = Field(10.0, gt=0.0, description="tension each winch holds its cable at (torque mode) "
                                                        "while a pose is read")
    poses: int = Field(20, ge=5, le=1000, description="poses of the collect pattern")
    pattern_share: float = Field(0.95, gt=0.0, le=1.0, description="share of the build volume the pattern spans, "
                                                                  "about its centre")
    settle_s: float = Field(1.0, gt=0.0, le=60.0, description="how long a pose must stay still to be read: its "
                            "readings are averaged over this long")
    still_mm: float = Field(0.05, gt=0.0, le=10.0, description="a pose is still when each cable's average over the "
                            "first half of settle_s and over the second differ by at most this")
    max_speed_mm_s: float = Field(100.0, gt=0.0, description="while the cables are tensioned, a cable moving faster "
                                  "than this is a fault (the machine holds position where it is)")
    collect_speed_mm_s: float | None = Field(None, gt=0.0, description="collect --pattern moves between poses at "
                                             "this effector speed (default: max_speed_mm_s of the planner)")
    gauge_plane: list[str] | None = Field(None, min_length=3, description="anchors that fix the floor plane and "
                                          "origin (default: the lowest anchors)")
    gauge_x: str | None = Field(None, description="the gauge anchor whose azimuth fixes the x axis (default: the "
                                                   "first gauge anchor)")
    outlier_mm: float = Field(0.5, gt=0.0, description="a reading further than this from the fit is flagged")
    max_anchor_shift_mm: float = Field(200.0, gt=0.0, description="an anchor fitted further than this from its "
                                                                  "setting flags its cable")
    fit_scale: bool = Field(False, description="fit each drum's mm per turn too (relative to their mean)")


class GcodeOptions(_Model):
    anchors_mm: dict[str, Vec3] = Field(
        min_length=3, description="cable axis name -> its anchor on the frame (machine frame, mm)")
    attach_mm: dict[str, Vec3] = Field(
        default_factory=dict, description="cable axis name -> attach point on the effector relative to the nozzle")
    extruder_axis: str | None = Field(None, description="the axis that drives the filament, if any")
    origin_mm: Vec3 = Field((0.0, 0.0, 0.0), description="machine position of the G-code origin")
    home_mm: Vec3 = Field(description="effector position at home and for G28 (machine frame); the cable axes' "
                                      "home_mm must be the cable lengths there")
    build_volume: BuildVolume
    max_speed_mm_s: float = Field(300.0, gt=0.0, description="effector speed limit")
    max_accel_mm_s2: float = Field(3000.0, gt=0.0, description="effector acceleration limit")
    axis_max_speed_mm_s: AxisMaxima = AxisMaxima(x=300.0, y=300.0, z=50.0, e=120.0)
    axis_max_accel_mm_s2: AxisMaxima = AxisMaxima(x=3000.0, y=3000.0, z=500.0, e=10000.0)
    print_accel_mm_s2: float = Field(1500.0, gt=0.0)
    travel_accel_mm_s2: float = Field(3000.0, gt=0.0)
    retract_accel_mm_s2: float = Field(3000.0, gt=0.0)
    square_corner_velocity_mm_s: float = Field(5.0, ge=0.0, description="junction deviation, as Klipper's")
    extruder_corner_velocity_mm_s: float = Field(1.0, ge=0.0, description="largest step of E speed at a corner")
    default_feed_mm_s: float = Field(25.0, gt=0.0)
    home_feed_mm_s: float = Field(50.0, gt=0.0)
    arc_tolerance_mm: float = Field(0.01, gt=0.0, le=1.0, description="largest chord error of G2/G3 segments")
    on_error: Literal["stop", "skip"] = Field("stop", description="a malformed line stops the job, or is skipped")
    unsupported: Literal["warn", "ignore", "error"] = "warn"
    max_line_bytes: int = Field(1 << 16, ge=256, le=64 << 20,
                                description="the longest line a program may have; a longer one is refused at load")
    effector_mass_kg: float = Field(5.0, gt=0.0)
    com_offset_mm: Vec3 = Field((0.0, 0.0, 0.0), description="centre of mass relative to the nozzle")
    tension_min_n: float = Field(20.0, ge=0.0, description="least tension that keeps a cable taut")
    tension_max_n: float = Field(2000.0, gt=0.0)
    tension_check: Literal["refuse", "warn", "off"] = Field(
        "refuse", description="a program with points the cables cannot hold is refused, or only reported")
    max_trim_mm: float = Field(20.0, gt=0.0, description="largest live cable trim", json_schema_extra=LIVE)
    trim_speed_mm_s: float = Field(2.0, gt=0.0, description="how fast a trim is applied", json_schema_extra=LIVE)
    trim_accel_mm_s2: float = Field(20.0, gt=0.0, json_schema_extra=LIVE)
    max_speed_factor: float = Field(3.0, ge=1.0, le=10.0, json_schema_extra=LIVE)
    min_extrude_factor: float = Field(0.5, gt=0.0, le=1.0, description="least live extrude factor (M221, "
                                      "`set extrude_factor`)", json_schema_extra=LIVE)
    max_extrude_factor: float = Field(2.0, ge=1.0, le=10.0, description="largest live extrude factor; the extruder "
                                      "axis' limits over the path's E limits (axis_max_*.e) may bound it lower",
                                      json_schema_extra=LIVE)
    extrude_factor_rate_per_s: float = Field(0.5, gt=0.0, le=100.0, description="how fast a new extrude factor is "
                                             "ramped to while the filament moves", json_schema_extra=LIVE)
    reverse_retract_mm: float = Field(1.0, ge=0.0, le=20.0, description="filament retracted once while "
                                      "reversing, and primed again before extruding")
    resume_clearance_mm: float = Field(10.0, ge=0.0, description="height above the highest point printed at which "
                                       "a resume from the journal travels over the part")
    stiffness_n_per_mm_m: float | dict[str, float] | None = Field(
        None, description="stiffness of 1 m of each cable (N/mm; a cable L m long is that / L), one number for all "
                          "or per cable; needed by flex_compensation, and by calibration to take off the stretch")
    flex_compensation: bool = Field(False, description="pay each cable out shorter by the stretch of its static "
                                                       "tension (needs stiffness_n_per_mm_m)")
    flex_pretension_n: float | None = Field(None, gt=0.0, description="the tension the compensation's equilibrium "
                                            "set stays nearest (default: twice tension_min_n)")
    calibration: CalibrationOptions = CalibrationOptions()
    lookahead_segments: int = Field(1024, ge=16, le=1 << 20, description="planning window (bounds memory)")
    journal_interval_s: float = Field(0.2, gt=0.0, le=60.0, description="how often progress is made durable",
                                      json_schema_extra=LIVE)

    @model_validator(mode="after")
    def _consistent(self) -> GcodeOptions:
        unknown = sorted(set(self.attach_mm) - set(self.anchors_mm))
        if unknown:
            raise ValueError(f"attach_mm names cables without an anchor: {', '.join(unknown)}")
        if self.extruder_axis in self.anchors_mm:
            raise ValueError(f"extruder_axis {self.extruder_axis!r} is also a cable")
        if not self.tension_min_n < self.tension_max_n:
            raise ValueError("tension_min_n must be below tension_max_n")
        if isinstance(self.stiffness_n_per_mm_m, dict):
            named = set(self.stiffness_n_per_mm_m)
            if named != set(self.anchors_mm):
                odd = sorted(named ^ set(self.anchors_mm))
                raise ValueError(f"stiffness_n_per_mm_m must name every cable and only cables: {', '.join(odd)}")
        if self.stiffness is not None and not np.all(self.stiffness > 0.0):
            raise ValueError("stiffness_n_per_mm_m must be above 0")
        if self.flex_compensation and self.stiffness_n_per_mm_m is None:
            raise ValueError("flex_compensation needs stiffness_n_per_mm_m")
        lo, hi = self.build_volume.min_mm, self.build_volume.max_mm
        if not all(a <= h <= b for a, h, b in zip(lo, self.home_mm, hi, strict=True)):
            raise ValueError("home_mm must lie inside the build volume")
        return self

    # ----- views for the parts ---------------------------------------------------------------------------------

    @property
    def cables(self) -> tuple[str, ...]:
        return tuple(self.anchors_mm)

    def geometry(self) -> CableGeometry:
        anchors = np.array([self.anchors_mm[c] for c in self.cables], dtype=float)
        offsets = np.array([self.attach_mm.get(c, (0.0, 0.0, 0.0)) for c in self.cables], dtype=float)
        return CableGeometry(anchors, offsets)

    @property
    def stiffness(self) -> FloatArray | None:
        """(n,) N/mm of 1 m of each cable, in the cables' order; None without a stiffness."""
        k = self.stiffness_n_per_mm_m
        if k is None:
            return None
        return np.array([k[c] for c in self.cables] if isinstance(k, dict) else [k] * len(self.cables), dtype=float)

    @property
    def pretension_n(self) -> float:
        return self.flex_pretension_n if self.flex_pretension_n is not None else 2.0 * self.tension_min_n

    def machine_limits(self) -> MachineLimits:
        return MachineLimits(self.max_speed_mm_s, self.max_accel_mm_s2, self.square_corner_velocity_mm_s,
                             self.extruder_corner_velocity_mm_s)

    def gcode_limits(self) -> Limits:
        return Limits(self.axis_max_speed_mm_s.values(), self.axis_max_accel_mm_s2.values(),
                      self.print_accel_mm_s2, self.travel_accel_mm_s2, self.retract_accel_mm_s2)

    def interpreter(self) -> InterpreterOptions:
        return InterpreterOptions(self.origin_mm, self.home_mm, self.gcode_limits(), self.default_feed_mm_s,
                                  self.home_feed_mm_s, self.arc_tolerance_mm, self.on_error, self.unsupported)

    def tension(self) -> TensionLimits:
        return TensionLimits(self.effector_mass_kg, self.tension_min_n, self.tension_max_n, self.com_offset_mm)


def check_axes(options: GcodeOptions, axes: AxisSpec) -> list[tuple[str, str]]:
    """The cable axes exist, are linear, agree with the geometry at home, and can follow the effector's limits
    plus a trim: a cable's speed is at most the effector's, its acceleration at most a + v²/L."""
    errors: list[tuple[str, str]] = []
    named = [*options.cables, *([options.extruder_axis] if options.extruder_axis else [])]
    for name in named:
        field = "anchors_mm" if name in options.cables else "extruder_axis"
        if name not in axes.names:
            errors.append((field, f"no axis named {name!r}"))
        elif axes.units[axes.index(name)] != "mm":
            errors.append((field, f"axis {name!r} must be linear (mm)"))
    if errors:
        return errors
    home = options.geometry().lengths(np.array([options.home_mm]))[0]
    for name, length in zip(options.cables, home, strict=True):
        i = axes.index(name)
        low, home_mm = float(axes.min_pos[i]), float(axes.home[i])
        max_speed, max_accel = float(axes.max_speed[i]), float(axes.max_accel[i])
        if abs(home_mm - length) > 0.5:
            errors.append(("home_mm", f"{name}: axis home_mm {home_mm:g} but the cable is {length:.3f} mm long "
                                      "at the effector's home"))
        need_speed = options.max_speed_mm_s + options.trim_speed_mm_s
        if need_speed > max_speed * (1 + 1e-9):
            errors.append(("max_speed_mm_s", f"{name} can move {max_speed:g} mm/s; the effector limit plus the "
                                             f"trim speed needs {need_speed:g}"))
        need_accel = options.max_accel_mm_s2 + options.max_speed_mm_s ** 2 / max(low, 1.0) + options.trim_accel_mm_s2
        if need_accel > max_accel * (1 + 1e-9):
            errors.append(("max_accel_mm_s2", f"{name} can accelerate {max_accel:g} mm/s²; the effector limits "
                                              f"need up to {need_accel:.0f} (a + v²/L_min + trim)"))
        if math.isclose(low, 0.0):
            errors.append(("anchors_mm", f"{name}: min_mm must be above 0 (a cable of zero length)"))
    return errors
