"""What the recorder writes, built from snapshots: plain JSON messages on named topics.

Where a standard schema exists it is used by name (Foxglove's ``foxglove.FrameTransforms``, ``foxglove.SceneUpdate``,
``foxglove.PoseInFrame``, ``foxglove.LaserScan``, ``foxglove.Log``; ROS 2's ``sensor_msgs/JointState`` shape for
the axes), so Foxglove's 3D, plot and log panels read the files as they are. Geometry is in metres (Foxglove's
unit), raw planner samples keep the planner's own millimetres. Pure functions: no I/O, no clocks.
"""

from __future__ import annotations

import math
from typing import Any

from tether.daemon.settings import Settings
from tether.daemon.snapshot import Snapshot

Message = tuple[str, dict[str, Any]]

#: topic -> schema name. Topics not listed are plain JSON objects (schema name ``tether.<topic>``).
SCHEMAS = {
    "/joint_states": "sensor_msgs/JointState", "/joint_states/feedback": "sensor_msgs/JointState",
    "/tf": "foxglove.FrameTransforms", "/scene": "foxglove.SceneUpdate", "/log": "foxglove.Log",
    "/spider/pose": "foxglove.PoseInFrame", "/drone/pose": "foxglove.PoseInFrame", "/lidar/scan": "foxglove.LaserScan",
}
#: Sent live at most at ``foxglove.rate_hz`` (the file has them every tick).
PER_TICK = frozenset({"/joint_states", "/joint_states/feedback", "/limiter"})
#: foxglove.Log levels
INFO, WARNING, ERROR = 2, 3, 4
MM = 1e-3


def schema_name(topic: str) -> str:
    return SCHEMAS.get(topic, "tether." + topic.strip("/").replace("/", "."))


def stamp(ns: int) -> dict[str, int]:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def joint_state(ns: int, tick: int, names: list[str], position: list[Any], velocity: list[Any]) -> dict[str, Any]:
    return {"header": {"stamp": stamp(ns), "frame_id": ""}, "tick": tick, "name": names, "position": position,
            "velocity": velocity, "effort": []}


def per_tick(snap: Snapshot, ns: int, names: list[str]) -> list[Message]:
    """Every tick: the setpoints, the feedback and what the limits layer did."""
    clamp = None if snap.requested is None else [r - p for r, p in zip(snap.requested, snap.position, strict=True)]
    return [("/joint_states", joint_state(ns, snap.tick, names, snap.position, snap.velocity)),
            ("/joint_states/feedback", joint_state(ns, snap.tick, names, snap.feedback_position,
                                                   snap.feedback_velocity)),
            ("/limiter", {"tick": snap.tick, "mode": "follow" if snap.requested is not None else "hold",
                          "requested": snap.requested, "clamp": clamp})]


def log(ns: int, level: int, text: str) -> Message:
    return "/log", {"timestamp": stamp(ns), "level": level, "message": text, "name": "tetherd", "file": "", "line": 0}


def transition(snap: Snapshot, ns: int, previous: str | None) -> list[Message]:
    state = snap.state.value
    body = {"tick": snap.tick, "state": state, "previous": previous, "reason": snap.reason,
            "job": snap.job.name if snap.job else None}
    level = ERROR if state in ("fault", "estop") else INFO
    text = f"{previous or 'start'} -> {state}" + (f": {snap.reason}" if snap.reason else "")
    return [("/state", body), log(ns, level, text)]


def command(ns: int, tick: int, method: str, params: dict[str, Any], uid: int, pid: int,
            error: str | None) -> list[Message]:
    if isinstance(params.get("program"), str):  # an inline program is in the job's own file, not here
        params = {**params, "program": f"<{len(params['program'])} characters>"}
    body = {"tick": tick, "method": method, "params": params, "uid": uid, "pid": pid, "ok": error is None,
            "error": error}
    text = f"{method} from uid {uid} (pid {pid})" + (f" refused: {error}" if error else "")
    return [("/commands", body), log(ns, WARNING if error else INFO, text)]


# ----- geometry ------------------------------------------------------------------------------------------------


def _vec(mm: list[float] | tuple[float, ...]) -> dict[str, float]:
    return {"x": mm[0] * MM, "y": mm[1] * MM, "z": mm[2] * MM}


def quaternion(roll: float, pitch: float, yaw: float) -> dict[str, float]:
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return {"x": sr * cp * cy - cr * sp * sy, "y": cr * sp * cy + sr * cp * sy, "z": cr * cp * sy - sr * sp * cy,
            "w": cr * cp * cy + sr * sp * sy}


IDENTITY = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}


def _tf(ns: int, child: str, translation: dict[str, float], rotation: dict[str, float]) -> Message:
    return "/tf", {"transforms": [{"timestamp": stamp(ns), "parent_frame_id": "world", "child_frame_id": child,
                                   "translation": translation, "rotation": rotation}]}


def _color(r: float, g: float, b: float, a: float = 1.0) -> dict[str, float]:
    return {"r": r, "g": g, "b": b, "a": a}


def _entity(ns: int, entity_id: str, frame: str, **shapes: list[dict[str, Any]]) -> dict[str, Any]:
    entity: dict[str, Any] = {"timestamp": stamp(ns), "frame_id": frame, "id": entity_id, "lifetime": stamp(0),
                              "frame_locked": True, "metadata": []}
    for kind in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models"):
        entity[kind] = shapes.get(kind, [])
    return entity


def _line(points_mm: list[list[float]], color: dict[str, float], *, loop: bool = False,
          width_m: float = 0.01) -> dict[str, Any]:
    return {"type": 1 if loop else 0, "pose": {"position": _vec((0, 0, 0)), "orientation": IDENTITY},
            "thickness": width_m, "scale_invariant": False, "points": [_vec(p) for p in points_mm], "color": color,
            "colors": [], "indices": []}


def _sphere(mm: list[float], size_m: float, color: dict[str, float]) -> dict[str, Any]:
    return {"pose": {"position": _vec(mm), "orientation": IDENTITY}, "size": {"x": size_m, "y": size_m, "z": size_m},
            "color": color}


def frame_scene(settings: Settings, ns: int) -> list[Message]:
    """The machine's fixed geometry from the settings: a cable printer's anchors and frame."""
    options = settings.planner.options
    anchors = options.get("anchors_mm") if settings.planner.kind == "gcode" else None
    if not anchors:
        return []
    points = list(anchors.values())
    low = [p for p in points if p[2] <= min(q[2] for q in points) + 1.0]
    high = [p for p in points if p not in low]
    lines = [_line(low, _color(0.6, 0.6, 0.6), loop=True), *([_line(high, _color(0.6, 0.6, 0.6), loop=True)]
                                                              if len(high) > 2 else [])]
    lines += [_line([[p[0], p[1], 0.0], p], _color(0.6, 0.6, 0.6)) for p in high]  # the posts of the top anchors
    spheres = [_sphere(p, 0.06, _color(0.9, 0.5, 0.1)) for p in points]
    return [("/scene", {"deletions": [], "entities": [_entity(ns, "frame", "world", lines=lines, spheres=spheres)]})]


def planner_sample(settings: Settings, ns: int, name: str, sample: dict[str, Any]) -> list[Message]:
    """A planner topic's sample: as it came (``/planner/<name>``), and in standard schemas where one fits."""
    kind = settings.planner.kind
    raw: Message = (f"/{_RAW.get((kind, name), 'planner/' + name)}", sample)
    if kind == "gcode" and name == "print":
        return [raw, *_printer(settings, ns, sample)]
    if kind == "gait" and name == "feet":
        return [raw, *_spider(ns, sample)]
    if kind == "lidar" and name == "scan":
        return [raw, _scan(settings, ns, sample)]
    if kind == "drone" and name == "pose" and sample.get("position_mm") is not None:
        pose = {"position": _vec(sample["position_mm"]), "orientation": quaternion(0.0, 0.0, sample["yaw_rad"])}
        return [raw, _tf(ns, "drone", pose["position"], pose["orientation"]),
                ("/drone/pose", {"timestamp": stamp(ns), "frame_id": "world", "pose": pose})]
    return [raw]


_RAW = {("gcode", "print"): "printer/print", ("gait", "feet"): "spider/feet", ("lidar", "scan"): "lidar/raw",
        ("drone", "pose"): "drone/state"}


def _printer(settings: Settings, ns: int, sample: dict[str, Any]) -> list[Message]:
    effector = sample["effector_mm"]
    anchors = settings.planner.options.get("anchors_mm", {})
    tensions = dict(zip(sample["cables"], sample.get("tensions_n") or [], strict=False))
    high = float(sample.get("tension_max_n") or 1.0)
    lines = []
    for cable in sample["cables"]:
        share = min(max(tensions.get(cable, 0.0) / high, 0.0), 1.0)
        lines.append(_line([anchors[cable], effector], _color(0.2 + 0.8 * share, 0.8 * (1 - share), 0.2),
                           width_m=0.004))
    cables = _entity(ns, "cables", "world", lines=lines, spheres=[_sphere(effector, 0.05, _color(0.2, 0.5, 1.0))])
    return [_tf(ns, "effector", _vec(effector), IDENTITY), ("/scene", {"deletions": [], "entities": [cables]})]


def _spider(ns: int, sample: dict[str, Any]) -> list[Message]:
    pose = sample["body_pose"]
    odometry = sample["odometry"]
    position = {"x": odometry["x_mm"] * MM, "y": odometry["y_mm"] * MM, "z": pose["height_mm"] * MM}
    rotation = quaternion(pose["roll_rad"], pose["pitch_rad"], odometry["yaw_rad"])
    ground = sample["ground_mm"]
    standing = [foot for foot, swinging in zip(ground, sample["swinging"], strict=True) if not swinging]
    feet = [_sphere(foot, 0.03, _color(1.0, 0.3, 0.3) if swinging else _color(0.3, 1.0, 0.3))
            for foot, swinging in zip(ground, sample["swinging"], strict=True)]
    legs = [_line([[0.0, 0.0, 0.0], foot], _color(0.8, 0.8, 0.8), width_m=0.008) for foot in sample["body_mm"]]
    body = {"pose": {"position": _vec((0, 0, 0)), "orientation": IDENTITY},
            "size": {"x": 0.12, "y": 0.12, "z": 0.04}, "color": _color(0.3, 0.3, 0.9)}
    entities = [_entity(ns, "feet", "world", spheres=feet,
                        lines=[_line(standing, _color(1.0, 1.0, 0.0), loop=True)] if len(standing) > 2 else []),
                _entity(ns, "body", "body", cubes=[body], lines=legs)]
    return [_tf(ns, "body", position, rotation),
            ("/spider/pose", {"timestamp": stamp(ns), "frame_id": "world",
                              "pose": {"position": position, "orientation": rotation}}),
            ("/scene", {"deletions": [], "entities": entities})]


def _scan(settings: Settings, ns: int, sample: dict[str, Any]) -> Message:
    origin = settings.planner.options.get("origin_mm", (0.0, 0.0, 0.0))
    # A miss has no range: null here too (JSON has no infinity); Foxglove draws no point for it.
    ranges = [None if r is None else r * MM for r in sample["ranges"]]
    return "/lidar/scan", {"timestamp": stamp(ns), "frame_id": "world",
                           "pose": {"position": _vec(origin), "orientation": IDENTITY},
                           "start_angle": sample["angle_min"], "end_angle": sample["angle_max"], "ranges": ranges,
                           "intensities": []}
