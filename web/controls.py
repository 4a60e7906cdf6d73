"""The panel's controls: which commands a machine's page offers, their fields (from tetherd's own schema), and
which are allowed in the state tetherd reports. Pure: no I/O.

The page gets the forms once with the scene and, with every frame, the controls that are disabled and why: it
renders and greys out, and decides nothing itself. tetherd still checks every call; a rule here only spares the
operator a refusal (and says beforehand what the refusal would have said).

A form is one method: its fields come from the method's params schema (a number with its bounds and default, a
choice of an enum's values or of the machine's cables or legs, a checkbox, text), and its buttons are either one
per value of its first required choice (``walk``: forward, ..., stop; ``pose``: stand, sit, rest) or one that
sends the form. A field left blank is not sent, so tetherd's default (or the value in force) applies.
"""

from __future__ import annotations

import json
from typing import Any

#: The state machine's events the panel has buttons for (e-stop is never disabled).
EVENTS = ("load", "start", "pause", "resume", "reverse", "stop", "clear")
#: The planner methods each machine's panel offers, in order (a method tetherd does not have is left out).
PLANNER_METHODS: dict[str, tuple[str, ...]] = {
    "printer": ("trim",),
    "spider": ("pose", "walk", "move", "reach"),
    "drone": ("drone.set", "drone.land"),
    "lidar": ("lidar.set",),
}
#: Which machines have a speed factor (the G-code planner's and the joint sweep's; a robot walks at its command).
SPEED_FACTOR = frozenset({"printer", "none"})
#: Program files each machine's loader lists (anything else can still be typed as a path).
PROGRAM_SUFFIXES: dict[str, tuple[str, ...]] = {"printer": (".gcode", ".gco", ".g", ".nc", ".ngc")}
DEFAULT_SUFFIXES = (".toml", ".json")
#: Values a field starts with where its schema has no default.
PRESETS: dict[str, dict[str, Any]] = {"trim": {"mm": 1.0}}
#: Units from the end of a field's name (the project's naming rule), longest first.
UNITS = (("_mm_s2", "mm/s²"), ("_rad_s2", "rad/s²"), ("_deg_s2", "°/s²"), ("_mm_s", "mm/s"), ("_rad_s", "rad/s"),
         ("_deg_s", "°/s"), ("_mm", "mm"), ("_rad", "rad"), ("_deg", "°"), ("_s", "s"), ("_n", "N"), ("_hz", "Hz"))
#: Another action beside a method's own: the drone idle (hovering where a stop left it) lands by loading a landing.
EXTRA_ACTIONS: dict[str, list[dict[str, Any]]] = {
    "drone.land": [{"id": "drone.land:load", "label": "load a landing", "method": "load",
                    "params": {"program": json.dumps({"action": "land"}), "name": "land"}}],
}


def label_and_unit(name: str) -> tuple[str, str]:
    """``speed_mm_s`` -> ("speed", "mm/s"); a bare unit (``mm``) is its own label."""
    for suffix, unit in UNITS:
        if name.endswith(suffix) and len(name) > len(suffix):
            return name[: -len(suffix)].replace("_", " "), unit
        if name == suffix[1:]:
            return name, unit
    return name.replace("_", " "), ""


def _type_of(spec: dict[str, Any]) -> tuple[dict[str, Any], bool]:
    """The non-null alternative of a property and whether null is allowed (pydantic writes ``X | None`` so)."""
    options = spec.get("anyOf")
    if options is None:
        return spec, False
    real = [o for o in options if o.get("type") != "null"]
    return (real[0] if len(real) == 1 else {}), len(real) < len(options)


def field_of(name: str, spec: dict[str, Any], required: bool, choices: dict[str, list[str]],
             preset: dict[str, Any]) -> dict[str, Any]:
    kind, nullable = _type_of(spec)
    label, unit = label_and_unit(name)
    field: dict[str, Any] = {"name": name, "label": label, "unit": unit, "help": spec.get("description", ""),
                             "optional": nullable or not required}
    default = preset.get(name, spec.get("default"))
    if name in choices or "enum" in kind:
        field.update(type="select", options=choices.get(name) or list(kind["enum"]))
        if field["optional"] and default is None:
            field["options"] = ["", *field["options"]]
    elif kind.get("type") == "boolean":
        field["type"] = "checkbox"
    elif kind.get("type") in ("number", "integer"):
        field["type"] = "number"
        for bound in ("minimum", "maximum", "exclusiveMinimum", "exclusiveMaximum"):
            if bound in kind:
                field[bound.replace("exclusiveM", "m")] = kind[bound]
    else:
        field["type"] = "text"
    field["value"] = default
    return field


def form_of(method: str, spec: dict[str, Any], choices: dict[str, list[str]]) -> dict[str, Any]:
    """One method's form: fields from its params schema, buttons per value of its first required choice."""
    params = spec.get("params", {})
    required = params.get("required", [])
    properties = params.get("properties", {})
    fields = [field_of(name, prop, name in required, choices, PRESETS.get(method, {}))
              for name, prop in properties.items()]
    verb = next((f for f in fields if f["type"] == "select" and not f["optional"] and "enum" in
                 _type_of(properties[f["name"]])[0]), None)
    if verb is not None:
        fields.remove(verb)
        actions = [{"id": f"{method}:{value}", "label": value, "method": method, "params": {verb["name"]: value}}
                   for value in verb["options"]]
    else:
        actions = [{"id": method, "label": method.split(".")[-1], "method": method, "params": {}}]
    return {"id": method, "title": method, "summary": spec.get("summary", ""), "fields": fields,
            "actions": actions + EXTRA_ACTIONS.get(method, [])}


def forms(kind: str, methods: dict[str, dict[str, Any]], choices: dict[str, list[str]]) -> list[dict[str, Any]]:
    """The planner forms of a machine's panel, from tetherd's schema (``schema``'s ``methods``)."""
    return [form_of(name, methods[name], choices) for name in PLANNER_METHODS.get(kind, ()) if name in methods
            and methods[name].get("access") == "control"]


def program_suffixes(kind: str) -> tuple[str, ...]:
    return PROGRAM_SUFFIXES.get(kind, DEFAULT_SUFFIXES)


# ----- when each control is allowed ------------------------------------------------------------------------------


def disabled(kind: str, status: dict[str, Any]) -> dict[str, str]:
    """The controls not allowed now, each with the reason (the button's tooltip); every other one is enabled."""
    state, allowed = status["state"], status.get("allowed", [])
    off = {event: f"{event} is not allowed while {state} (allowed now: {', '.join(allowed) or 'nothing'})"
           for event in EVENTS if event not in allowed}
    if kind in SPEED_FACTOR and status.get("job") is None:
        off["speed"] = "no job loaded: the speed factor belongs to a job"
    if kind == "spider":
        off.update(_spider(state, status.get("planner") or {}))
    elif kind == "drone":
        off.update(_drone(state, allowed))
    return off


#: The spider's commands that set a walking velocity (``walk stop`` sets none).
WALKS = ("move", *(f"walk:{d}" for d in ("forward", "backward", "left", "right", "turn-left", "turn-right")))
#: Those that need the robot standing still.
STILL = ("pose:sit", "pose:rest", "reach")


def _spider(state: str, planner: dict[str, Any]) -> dict[str, str]:
    """The gait planner's rules (planners/gait/: planner.py, walking.py, reaching.py, modes.py): every command
    needs the live job running; walking and reaching need the stand pose, walking no foot reaching; sitting and
    resting need the walk stopped, reaching the robot standing still."""
    why = _not_live(state, planner)
    if why is not None:
        return dict.fromkeys((*WALKS, *STILL, "walk:stop", "pose:stand"), why)
    off: dict[str, str] = {}
    if planner.get("reaching"):
        off.update(dict.fromkeys(WALKS, f"{planner['reaching']} is reaching: stand puts the foot back first"))
    elif planner.get("pose") != "stand":
        # A foot reaches out from the stand too: the body shifts over the other three feet, which from a lower
        # pose leaves a foot beyond its leg's reach.
        pose = planner.get("pose")
        off.update(dict.fromkeys(WALKS, f"walking needs the stand pose (the robot is in {pose}): stand first"))
        off["reach"] = f"reaching needs the stand pose (the robot is in {pose}): stand first"
    commanded = _moving(planner.get("command"))
    if commanded or _moving(planner.get("velocity")) or planner.get("swinging"):
        # A foot reaches only from a settled stand; sitting and resting wait only for the command to be stop.
        off.update(dict.fromkeys(STILL if commanded else ("reach",), "the robot is walking: walk stop first"))
    return off


def _moving(velocity: list[float] | None) -> bool:
    return any(abs(v) > 1e-9 for v in velocity or [])


def _not_live(state: str, planner: dict[str, Any]) -> str | None:
    """Why the gait planner would refuse a command now (its ``_require_live``), or None."""
    if "live" not in planner:  # its snapshot is empty without a job
        return "no gait job: load a gait script with live = true (spider-live.toml) and start it"
    if state == "ready":
        return "the job is loaded, not running: start it first"
    if state not in ("running", "reversing"):
        return f"the robot is {state}: resume first" if state == "paused" else f"the robot is {state}"
    if not planner["live"]:
        return "not under live control: the gait script runs its steps (live = true hands over after them)"
    return None


def _drone(state: str, allowed: list[str]) -> dict[str, str]:
    off: dict[str, str] = {}
    if state not in ("ready", "running", "paused"):
        off["drone.land"] = "no flight under way: with the drone idle, load a landing"
    if state != "idle" or "load" not in allowed:
        off["drone.land:load"] = f"a landing is loaded with the drone idle (it is {state})"
    return off
