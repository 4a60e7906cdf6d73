"""What the page draws, as plain primitives, from the settings in force and telemetry samples. Pure math, no I/O.

The browser is a thin renderer: it gets ``spheres``, ``cones``, ``segments``, ``strokes`` and ``points`` in the
world frame (mm, z up) with colours, keyed by an id it keeps its three.js objects under; lines may ask for a width
in pixels. Everything that needs the machine's geometry (anchors, kinematic chains, the spider's odometry, rotor
layout, beam directions) is worked out here, where it is tested.

A scene is built by ``scene_for(settings)`` from ``settings.get``'s ``settings``; it names the topics it follows,
takes their samples with ``update(topic, sample)``, gives the primitives with ``primitives()`` and, with
``view()``, what the camera should keep in sight, a close-up for the page's inset and lines for the panel.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from itertools import pairwise
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from tether.planners.base import FloatArray
from tether.planners.drone import DroneOptions
from tether.planners.gait.config import GaitOptions, build_chains
from tether.planners.gait.fabrik import forward_kinematics
from tether.planners.gait.geometry import tilt_matrix
from tether.planners.gcode.options import GcodeOptions
from tether.planners.lidar import LidarOptions
from tether.planners.scene import directions_in_plane

Primitive = dict[str, Any]

#: Decimals kept of every coordinate sent to the browser (0.1 mm is far below a pixel).
DECIMALS = 1
GREY = "#8a8f98"
DIM = "#4a5060"
ANCHOR = "#f0c040"
EFFECTOR = "#ff5050"
NOZZLE = "#ff7040"
PATH = "#40e8ff"
TRACK = "#6070a0"
BODY = "#d0d0d0"
FOOT_STANCE = "#50d070"
FOOT_SWING = "#ff9040"
HIT = "#ff4080"
BEAM = "#ffe080"
#: The colour scale of a value between its limits (a cable's tension, a rotor's speed), picked to read on the
#: page's dark background: blue at the lower limit, green in the middle, amber, red at the upper limit.
SCALE = ((0.0, (0x40, 0x80, 0xff)), (0.5, (0x40, 0xd0, 0x60)), (0.8, (0xff, 0xc0, 0x20)), (1.0, (0xff, 0x20, 0x20)))
#: The drone's settings give no airframe: it is drawn as an X quad of this arm length (a drawing, not a model).
DRONE_ARM_MM = 250.0
ROTOR_RADIUS_MM = 110.0
#: The nozzle is drawn as a cone this tall and wide, its tip at the nozzle point.
NOZZLE_HEIGHT_MM = 60.0
NOZZLE_RADIUS_MM = 18.0
#: The page's close-up of the printed part shows at least this radius around it.
INSET_MIN_RADIUS_MM = 60.0
#: The spider's floor: a grid this many times its reach across, in cells of this size.
FLOOR_REACHES = 12.0
FLOOR_STEP_MM = 50.0


def _mm(points: ArrayLike) -> list[Any]:
    rounded: list[Any] = np.round(np.asarray(points, dtype=float), DECIMALS).tolist()
    return rounded


def scale_color(value: float, low: float, high: float) -> str:
    """The colour of ``value`` on the scale from ``low`` to ``high`` (``SCALE``); outside them the end colours
    (a cable that would go slack reads blue, one over its limit red)."""
    share = 0.0 if high <= low else min(max((value - low) / (high - low), 0.0), 1.0)
    for (s0, c0), (s1, c1) in pairwise(SCALE):
        if share <= s1:
            f = (share - s0) / (s1 - s0)
            return "#" + "".join(f"{round(a + (b - a) * f):02x}" for a, b in zip(c0, c1, strict=True))
    raise AssertionError("the scale ends at 1")


class Trail:
    """A bounded, decimated record of a moving point, as strokes (the pen lifts between them).

    A point closer than ``step_mm`` to the last one kept is skipped. When more than ``max_points`` are kept,
    every stroke is thinned to every second point (its ends kept), the oldest strokes go if that is not enough,
    and ``step_mm`` doubles, so an old part of the path gets coarser and memory stays bounded however long the
    job runs.
    """

    def __init__(self, max_points: int = 3000, step_mm: float = 0.5) -> None:
        if max_points < 4:
            raise ValueError("a trail needs room for at least 4 points")
        self.max_points = max_points
        self.step_mm = step_mm
        self.strokes: list[list[tuple[float, float, float]]] = []
        self.count = 0
        self.down = False

    def lift(self) -> None:
        self.down = False

    def add(self, point: FloatArray | Sequence[float]) -> None:
        # Kept as sent (rounded), so a frame serialises the strokes as they are, with no conversion.
        p = (round(float(point[0]), DECIMALS), round(float(point[1]), DECIMALS), round(float(point[2]), DECIMALS))
        if not self.down:
            self.strokes.append([p])
            self.down = True
            self.count += 1
        else:
            last = self.strokes[-1][-1]
            if math.dist(last, p) < self.step_mm:
                return
            self.strokes[-1].append(p)
            self.count += 1
        if self.count > self.max_points:
            self._thin()

    def _thin(self) -> None:
        thinned = []
        for stroke in self.strokes:
            kept = stroke[::2]
            if len(stroke) > 1 and kept[-1] != stroke[-1]:
                kept.append(stroke[-1])
            thinned.append(kept)
        # Strokes of one point are dots nobody sees at this scale; the newest is kept (the pen may be on it).
        self.strokes = [s for s in thinned[:-1] if len(s) > 1] + thinned[-1:]
        self.count = sum(map(len, self.strokes))
        # Many short strokes thin no further: the oldest go.
        while self.count > self.max_points and len(self.strokes) > 1:
            self.count -= len(self.strokes.pop(0))
        self.step_mm *= 2.0

    def drawn(self) -> list[list[tuple[float, float, float]]]:
        """The strokes that have a length (a JSON encoder writes the point tuples as arrays)."""
        return [s for s in self.strokes if len(s) > 1]


class Scene:
    """A machine's drawing. Subclasses name their topics and turn samples into primitives."""

    kind = "none"
    topics: tuple[str, ...] = ()
    #: Primitives that change slowly or are large (a path of thousands of points): a frame may leave them out.
    slow: frozenset[str] = frozenset()

    def update(self, topic: str, sample: dict[str, Any]) -> None:
        """Take one sample of a topic this scene follows (others are ignored)."""

    def primitives(self) -> list[Primitive]:
        return []

    def extent_mm(self) -> tuple[list[float], list[float]]:
        """A box around the machine, for framing the camera; the floor grid lies at its bottom."""
        return [-500.0, -500.0, 0.0], [500.0, 500.0, 500.0]

    def floor_mm(self) -> tuple[float, float]:
        """The floor grid's size and cell (mm), centred under the extent."""
        lo, hi = self.extent_mm()
        size = 1.5 * max(hi[0] - lo[0], hi[1] - lo[1])
        return size, size / 20.0

    def choices(self) -> dict[str, list[str]]:
        """The values a command's field may take on this machine (its cables, its legs), by field name."""
        return {}

    def legend(self) -> dict[str, Any] | None:
        """What the colour scale means on this machine: a title, its ends and its colours, or None."""
        return None

    def view(self) -> dict[str, Any]:
        """What goes with each frame besides the primitives: ``focus_mm``, a point the camera keeps in sight (a
        robot walking off); ``inset``, the centre and radius of a close-up; ``readout``, lines for the panel;
        ``legend``, what the colours mean (sent with each frame: a `set` may change the limits)."""
        return {"focus_mm": None, "inset": None, "readout": {}, "legend": self.legend()}


class PrinterScene(Scene):
    """The cable printer: anchors, the bed (the bottom of the build volume), cables from each anchor to its
    attach point on the effector (coloured by the tension the tension check finds holding the effector there,
    against the cables' limits), the nozzle, and the path printed so far (where the filament axis advanced), which
    the page also shows close up."""

    kind = "printer"
    topics = ("print",)
    slow = frozenset({"anchors", "bed", "path"})

    def __init__(self, options: GcodeOptions, trail: Trail | None = None) -> None:
        self.cables = options.cables
        self.anchors = np.array([options.anchors_mm[c] for c in self.cables], dtype=float)
        self.attach = np.array([options.attach_mm.get(c, (0.0, 0.0, 0.0)) for c in self.cables], dtype=float)
        self.bed = options.build_volume
        self.effector = np.array(options.home_mm, dtype=float)
        self.tensions_n: list[float] | None = None
        self.feasible = True
        self.limits_n = (options.tension_min_n, options.tension_max_n)
        self.trail = trail or Trail()
        self._e_mm: float | None = None
        self._part: tuple[FloatArray, FloatArray] | None = None  # the box round all printed so far

    def update(self, topic: str, sample: dict[str, Any]) -> None:
        if topic != "print":
            return
        before, self.effector = self.effector, np.array(sample["effector_mm"], dtype=float)
        tensions = sample.get("tensions_n")
        self.tensions_n = list(tensions) if tensions is not None else None
        self.feasible = bool(sample.get("tension_feasible", True))
        if "tension_max_n" in sample:  # the limits in force (a `set` may have changed them)
            self.limits_n = (float(sample["tension_min_n"]), float(sample["tension_max_n"]))
        e = float(sample.get("e_mm", 0.0))
        if self._e_mm is not None and e > self._e_mm + 1e-9:
            # Filament went out between the two samples: the bead runs from where the effector was.
            if not self.trail.down:
                self.trail.add(before)
                self._grow_part(before)
            self.trail.add(self.effector)
            self._grow_part(self.effector)
        else:
            self.trail.lift()
        self._e_mm = e

    def choices(self) -> dict[str, list[str]]:
        return {"cable": list(self.cables)}

    def legend(self) -> dict[str, Any] | None:
        lo, hi = self.limits_n
        return scale_legend("cable tension", f"{lo:g} N", f"{hi:g} N")

    def cable_colors(self) -> list[str]:
        if self.tensions_n is None:
            return [GREY] * len(self.cables)
        lo, hi = self.limits_n
        return [scale_color(t, lo, hi) for t in self.tensions_n]

    def primitives(self) -> list[Primitive]:
        ends = self.effector[None, :] + self.attach
        (x0, y0, z0), (x1, y1, _) = self.bed.min_mm, self.bed.max_mm
        corners = [[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0]]
        return [
            {"kind": "spheres", "id": "anchors", "centers_mm": _mm(self.anchors), "radius_mm": 40.0,
             "color": ANCHOR},
            {"kind": "strokes", "id": "bed", "strokes_mm": [_mm([*corners, corners[0]])], "color": DIM},
            {"kind": "segments", "id": "cables", "segments_mm": _mm(np.stack([self.anchors, ends], axis=1)),
             "colors": self.cable_colors(), "width_px": 2.5},
            {"kind": "cones", "id": "nozzle", "tips_mm": _mm([self.effector]), "height_mm": NOZZLE_HEIGHT_MM,
             "radius_mm": NOZZLE_RADIUS_MM, "color": NOZZLE},
            {"kind": "strokes", "id": "path", "strokes_mm": self.trail.drawn(), "color": PATH, "width_px": 3.0},
        ]

    def extent_mm(self) -> tuple[list[float], list[float]]:
        return self.anchors.min(axis=0).tolist(), self.anchors.max(axis=0).tolist()

    def _grow_part(self, point: FloatArray) -> None:
        lo, hi = self._part if self._part is not None else (point, point)
        self._part = np.minimum(lo, point), np.maximum(hi, point)

    def part_mm(self) -> tuple[list[float], float] | None:
        """The printed part's centre and radius (of the box round everything printed: thinning the drawn path
        loses none of the part), or None before anything is printed."""
        if self._part is None:
            return None
        lo, hi = self._part
        return _mm((lo + hi) / 2.0), max(float(np.linalg.norm(hi - lo)) / 2.0, INSET_MIN_RADIUS_MM)

    def readout(self) -> dict[str, str]:
        lo, hi = self.limits_n
        if self.tensions_n is None:
            return {"tensions": f"not computed (tension_check off); limits {lo:g}-{hi:g} N"}
        line = f"{min(self.tensions_n):.0f}-{max(self.tensions_n):.0f} N, limits {lo:g}-{hi:g} N"
        at_max = [c for c, t in zip(self.cables, self.tensions_n, strict=True) if t >= hi - 1e-3 * (hi - lo)]
        if at_max:
            line += f"; at the upper limit: {', '.join(at_max)}"
        if not self.feasible:
            line += "; no set within the limits holds the effector here"
        return {"tensions": line}

    def view(self) -> dict[str, Any]:
        part = self.part_mm()
        inset = None if part is None else {"center_mm": part[0], "radius_mm": round(part[1], DECIMALS)}
        return {"focus_mm": None, "inset": inset, "readout": self.readout(), "legend": self.legend()}


def rz(yaw_rad: float) -> FloatArray:
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class SpiderScene(Scene):
    """The spider in the world: the body outline through the leg mounts, each leg joint by joint from the joint
    setpoints, the feet (stance or swing) and the support polygon, placed by the gait's ``feet`` topic (its
    odometry, the body's shift, height and tilt), and its track on the floor (where the odometry went)."""

    kind = "spider"
    topics = ("setpoints", "feet")
    slow = frozenset({"track"})

    def __init__(self, options: GaitOptions, track: Trail | None = None) -> None:
        self.options = options
        self.legs = list(options.legs)
        self.axes = options.axis_names()
        self.chains = build_chains(options)
        self.angles = {leg: [j.seed_rad for j in options.joints_of(leg)] for leg in self.legs}
        self.swinging = [False] * len(self.legs)
        # The body frame in the world: until the gait says otherwise, over the origin at its standing height.
        self.origin = np.array([0.0, 0.0, options.poses["stand"].height_mm])
        self.rotation = np.eye(3)
        self.heading_rad = 0.0
        self.track = track or Trail(step_mm=5.0)

    def update(self, topic: str, sample: dict[str, Any]) -> None:
        if topic == "setpoints":
            position = dict(zip(sample["axes"], sample["position"], strict=True))
            for leg in self.legs:
                names = [f"{leg}.{j.name}" for j in self.options.joints_of(leg)]
                if all(n in position for n in names):
                    self.angles[leg] = [float(position[n]) for n in names]
        elif topic == "feet":
            self.swinging = [bool(s) for s in sample["swinging"]]
            odometry, body = sample.get("odometry"), sample.get("body_pose")
            if odometry is not None and body is not None:
                self.place(odometry, body, sample["sway_mm"])

    def choices(self) -> dict[str, list[str]]:
        return {"leg": list(self.legs)}

    def place(self, odometry: dict[str, float], body: dict[str, float], sway_mm: Sequence[float]) -> None:
        """The body frame in the world: the ground frame where the odometry puts it, the body shifted, raised and
        tilted in it as the gait holds it."""
        ground = rz(float(odometry["yaw_rad"]))
        in_ground = np.array([float(sway_mm[0]), float(sway_mm[1]), float(body["height_mm"])])
        self.origin = np.array([float(odometry["x_mm"]), float(odometry["y_mm"]), 0.0]) + ground @ in_ground
        self.rotation = ground @ tilt_matrix(float(body["roll_rad"]), float(body["pitch_rad"]))
        self.heading_rad = float(odometry["yaw_rad"])
        self.track.add((float(odometry["x_mm"]), float(odometry["y_mm"]), 0.0))

    def joints(self) -> list[FloatArray]:
        """Each leg's points, body frame, mm: the mount, then the end of every bone (the last is the foot)."""
        return list(forward_kinematics(self.chains, np.array([self.angles[leg] for leg in self.legs])))

    def world_joints(self) -> list[FloatArray]:
        """The same points in the world."""
        return [np.asarray(points @ self.rotation.T + self.origin) for points in self.joints()]

    def primitives(self) -> list[Primitive]:
        chains = self.world_joints()
        mounts = [c[0] for c in chains]
        feet = np.array([c[-1] for c in chains])
        bones = [[c[i], c[i + 1]] for c in chains for i in range(len(c) - 1)]
        stance = [f for f, s in zip(feet, self.swinging, strict=True) if not s]
        return [
            {"kind": "strokes", "id": "body", "strokes_mm": [_mm([*mounts, mounts[0]])], "color": BODY,
             "width_px": 3.0},
            {"kind": "segments", "id": "legs", "segments_mm": _mm(bones), "colors": [BODY] * len(bones),
             "width_px": 2.5},
            {"kind": "spheres", "id": "joints", "centers_mm": _mm([p for c in chains for p in c[1:-1]]),
             "radius_mm": 6.0, "color": GREY},
            {"kind": "spheres", "id": "feet", "centers_mm": _mm(feet), "radius_mm": 8.0,
             "colors": [FOOT_SWING if s else FOOT_STANCE for s in self.swinging]},
            {"kind": "strokes", "id": "support",
             "strokes_mm": [_mm([*stance, stance[0]])] if len(stance) >= 3 else [], "color": FOOT_STANCE},
            {"kind": "strokes", "id": "track", "strokes_mm": self.track.drawn(), "color": TRACK, "width_px": 2.0},
        ]

    def reach_mm(self) -> float:
        return max(float(np.linalg.norm(self.options.legs[leg].mount_mm))
                   + sum(float(np.linalg.norm(j.bone_mm)) for j in self.options.joints_of(leg)) for leg in self.legs)

    def extent_mm(self) -> tuple[list[float], list[float]]:
        """Around the legs' reach where the robot starts, the floor at the ground."""
        reach = self.reach_mm()
        return [-reach, -reach, 0.0], [reach, reach, reach]

    def floor_mm(self) -> tuple[float, float]:
        return FLOOR_REACHES * self.reach_mm(), FLOOR_STEP_MM

    def view(self) -> dict[str, Any]:
        x, y, _ = self.origin
        position = f"x {x:.0f} mm, y {y:.0f} mm, heading {math.degrees(self.heading_rad):.1f}°"
        return {"focus_mm": _mm(self.origin), "inset": None, "readout": {"position": position}, "legend": None}


def scale_legend(title: str, low: str, high: str) -> dict[str, Any]:
    return {"title": title, "low": low, "high": high, "colors": [scale_color(share, 0.0, 1.0) for share in
                                                                 np.linspace(0.0, 1.0, 9)]}


def rotor_centers(position_mm: FloatArray | Sequence[float], yaw_rad: float, count: int,
                  arm_mm: float = DRONE_ARM_MM) -> FloatArray:
    """Rotor hubs of an X frame: ``count`` arms evenly round the body, the first 45° left of the nose."""
    angles = yaw_rad + math.pi / count + 2.0 * math.pi * np.arange(count) / count
    hubs = np.zeros((count, 3))
    hubs[:, 0] = position_mm[0] + arm_mm * np.cos(angles)
    hubs[:, 1] = position_mm[1] + arm_mm * np.sin(angles)
    hubs[:, 2] = position_mm[2]
    return hubs


class DroneScene(Scene):
    """The drone's pose from the ``pose`` topic: body, heading, arms and rotor discs (each coloured by its
    speed against the hover speed), and the flight path so far."""

    kind = "drone"
    topics = ("pose",)
    slow = frozenset({"flight"})

    def __init__(self, options: DroneOptions, trail: Trail | None = None) -> None:
        self.rotors = len(options.rotor_axes)
        self.hover_rad_s = options.hover_rotor_rad_s
        self.position = np.zeros(3)
        self.yaw_rad = 0.0
        self.rotor_rad_s = [0.0] * self.rotors
        self.trail = trail or Trail(step_mm=20.0)

    def legend(self) -> dict[str, Any] | None:
        return scale_legend("rotor speed (hover mid-scale)", "0", f"{2.0 * self.hover_rad_s:g} rad/s")

    def update(self, topic: str, sample: dict[str, Any]) -> None:
        if topic != "pose" or sample.get("position_mm") is None:
            return
        self.position = np.array(sample["position_mm"], dtype=float)
        self.yaw_rad = float(sample["yaw_rad"])
        self.rotor_rad_s = [float(r) for r in sample["rotors_rad_s"]]
        self.trail.add(self.position)

    def primitives(self) -> list[Primitive]:
        hubs = rotor_centers(self.position, self.yaw_rad, self.rotors)
        nose = self.position + DRONE_ARM_MM * np.array([math.cos(self.yaw_rad), math.sin(self.yaw_rad), 0.0])
        ring = np.linspace(0.0, 2.0 * math.pi, 17)
        circle = np.stack([np.cos(ring), np.sin(ring), np.zeros_like(ring)], axis=1) * ROTOR_RADIUS_MM
        speed = [scale_color(r, 0.0, 2.0 * self.hover_rad_s) for r in self.rotor_rad_s]
        return [
            {"kind": "spheres", "id": "body", "centers_mm": _mm([self.position]), "radius_mm": 60.0, "color": BODY},
            {"kind": "segments", "id": "arms", "segments_mm": _mm([[self.position, h] for h in hubs]
                                                                  + [[self.position, nose]]),
             "colors": [GREY] * self.rotors + [EFFECTOR]},
            {"kind": "strokes", "id": "rotors", "strokes_mm": [_mm(h + circle) for h in hubs], "colors": speed},
            {"kind": "strokes", "id": "flight", "strokes_mm": self.trail.drawn(), "color": PATH},
        ]

    def extent_mm(self) -> tuple[list[float], list[float]]:
        return [-3000.0, -3000.0, 0.0], [3000.0, 3000.0, 2500.0]


class LidarScene(Scene):
    """The lidar's newest beam per bin from the ``scan`` topic: the beams from the origin to what they hit (or
    to their range), the hit cloud, and the head's present direction."""

    kind = "lidar"
    topics = ("scan",)

    def __init__(self, origin_mm: Sequence[float], range_mm: float) -> None:
        self.origin = np.array(origin_mm, dtype=float)
        self.range_mm = range_mm
        self.hits = np.empty((0, 3))
        self.head = self.origin + np.array([self.range_mm, 0.0, 0.0])

    def update(self, topic: str, sample: dict[str, Any]) -> None:
        if topic != "scan":
            return
        ranges = sample["ranges"]
        angles = sample["angle_min"] + sample["angle_increment"] * np.arange(len(ranges))
        directions = directions_in_plane(angles)
        # A bin not cast yet this session has no range; a beam that hit nothing names object -1.
        objects = sample.get("objects") or [-1] * len(ranges)
        hit = np.array([r is not None and o >= 0 for r, o in zip(ranges, objects, strict=True)], dtype=bool)
        seen = np.array([r if r is not None else 0.0 for r in ranges], dtype=float)
        self.hits = self.origin + directions[hit] * seen[hit, None]
        self.range_mm = float(sample["range_max"])
        self.head = self.origin + directions_in_plane(np.array([sample["head_angle"]]))[0] * self.range_mm

    def primitives(self) -> list[Primitive]:
        beams = [[self.origin, p] for p in self.hits]
        return [
            {"kind": "spheres", "id": "lidar", "centers_mm": _mm([self.origin]), "radius_mm": 50.0, "color": BODY},
            {"kind": "segments", "id": "beams", "segments_mm": _mm(beams), "colors": [BEAM] * len(beams)},
            {"kind": "points", "id": "hits", "points_mm": _mm(self.hits), "size_mm": 40.0, "color": HIT},
            {"kind": "segments", "id": "head", "segments_mm": _mm([[self.origin, self.head]]),
             "colors": [EFFECTOR]},
        ]

    def extent_mm(self) -> tuple[list[float], list[float]]:
        reach = min(self.range_mm, 6000.0)
        return (self.origin - reach).tolist(), (self.origin + reach).tolist()


def scene_for(settings: dict[str, Any]) -> Scene:
    """The drawing of the machine the settings describe; a planner without geometry draws nothing."""
    planner = settings.get("planner", {})
    options = planner.get("options", {})
    match planner.get("kind"):
        case "gcode":
            return PrinterScene(GcodeOptions.model_validate(options))
        case "gait":
            return SpiderScene(GaitOptions.model_validate(options))
        case "drone":
            return DroneScene(DroneOptions.model_validate(options))
        case "lidar":
            # Only the origin and the range: validating the whole options would read the scene's mesh files,
            # whose relative paths are tetherd's, not this process's.
            fields = LidarOptions.model_fields
            return LidarScene(options.get("origin_mm", fields["origin_mm"].default),
                              float(options.get("range_mm", fields["range_mm"].default)))
    return Scene()
