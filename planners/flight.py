"""The thesis's drone flight (section 4.2) as stages over exact kinematics: pure math, no I/O.

The thesis runs three stages one after another, switching on an integer (its "Switch on Int"): climb to a height,
turn to a yaw angle while accelerating uniformly forward, accelerate to a speed and cruise. A real flight also has
to end at rest, so a brake stage follows the cruise, then a descent and the landing (or a hover, if asked).

Every rate is per second, and each quantity moves on a closed-form profile (planners/ramp.py) evaluated at the end
of each tick; a stage ends at the exact moment its condition is met, inside a tick, and the rest of that tick
goes to the next stage. So the flight is the same at 100 Hz and 500 Hz. The forward motion along the turning
heading is integrated with Gauss-Legendre quadrature over each piece.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, replace
from enum import IntEnum

from tether.planners.ramp import Phases, approach_phases, duration, speed_phases, state_at

#: The thesis animates at 25 frames per second; its per-frame values become per-second rates with this.
THESIS_FPS = 25.0
#: Standard gravity in mm/s², for the rotors' thrust.
G_MM_S2 = 9806.65
#: A hold is at rest below these speeds (mm/s, rad/s).
REST = 1e-9

#: Longest stretch one quadrature covers (s).
QUADRATURE_S = 0.02
# Three-point Gauss-Legendre nodes and weights on [0, 1].
_NODES = (0.5 - math.sqrt(15.0) / 10.0, 0.5, 0.5 + math.sqrt(15.0) / 10.0)
_WEIGHTS = (5.0 / 18.0, 8.0 / 18.0, 5.0 / 18.0)


class Stage(IntEnum):
    CLIMB = 0  # spin the rotors up to hover, then rise to the height
    TURN = 1  # turn to the yaw angle while accelerating forward uniformly
    CRUISE = 2  # accelerate to the speed, then fly straight for the cruise time
    BRAKE = 3  # slow to a hover
    DESCEND = 4  # down to the ground
    LANDED = 5  # rotors spin down; the flight is over
    HOVERING = 6  # the flight is over, hovering where the brake ended


@dataclass(frozen=True)
class FlightParams:
    """Everything that shapes a flight, in mm, rad and s. Any of it may change during the flight."""

    height_mm: float = 180.0 * 10.0  # the thesis's 180 cm
    climb_mm_s: float = 0.4 * 10.0 * THESIS_FPS  # 0.4 cm per frame
    climb_accel_mm_s2: float = 200.0
    turn_rad: float = math.radians(20.0)  # relative to the heading at take-off
    yaw_rate_rad_s: float = math.radians(1.0) * THESIS_FPS  # 1 degree per frame
    yaw_accel_rad_s2: float = math.radians(100.0)
    accel_mm_s2: float = 0.1 * 10.0 * THESIS_FPS**2  # 0.1 cm per frame per frame
    speed_mm_s: float = 10.0 * 10.0 * THESIS_FPS  # the thesis's 10 units (cm) per frame
    cruise_s: float = 4.0
    land: bool = True  # end on the ground (else hovering after the brake)
    ground_mm: float = 0.0
    hover_rotor_rad_s: float = 600.0
    rotor_accel_rad_s2: float = 800.0


@dataclass(frozen=True)
class FlightState:
    """Where the drone is: position (mm), heading (rad), their rates, forward speed along the heading, and the
    rotors' collective speed."""

    stage: Stage = Stage.CLIMB
    t_s: float = 0.0
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    vz: float = 0.0
    yaw: float = 0.0
    wz: float = 0.0
    speed: float = 0.0
    rotor: float = 0.0
    yaw0: float = 0.0  # heading at take-off: the turn is relative to it
    z_start: float = 0.0  # height at take-off: the rotors spin up before the drone leaves it
    cruised_s: float = 0.0

    @property
    def finished(self) -> bool:
        return self.stage in (Stage.LANDED, Stage.HOVERING) and self.rotor_done

    @property
    def rotor_done(self) -> bool:
        return self.stage is Stage.HOVERING or self.rotor == 0.0

    @property
    def at_rest(self) -> bool:
        return abs(self.vz) < REST and abs(self.wz) < REST and abs(self.speed) < REST

    @property
    def velocity(self) -> tuple[float, float, float]:
        return self.speed * math.cos(self.yaw), self.speed * math.sin(self.yaw), self.vz


@dataclass(frozen=True)
class Piece:
    """How each quantity moves until the next event: phase lists from the piece's start."""

    z: Phases
    yaw: Phases
    speed: Phases
    rotor: Phases
    until_s: float  # when the stage's condition is met (inf: not within this piece)
    spin_up: bool = False  # the climb's first piece: the rotors reach hover speed on the ground


def take_off(x: float, y: float, z: float, yaw: float, rotor: float = 0.0) -> FlightState:
    """A flight starting at rest from the given pose."""
    return FlightState(x=x, y=y, z=z, yaw=yaw, yaw0=yaw, z_start=z, rotor=rotor)


def landing(state: FlightState) -> FlightState:
    """Switch a flight to landing now: brake, descend, land (a stage that is already landing is kept)."""
    if state.stage in (Stage.CLIMB, Stage.TURN, Stage.CRUISE, Stage.HOVERING):
        return replace(state, stage=Stage.BRAKE)
    return state


def next_piece(s: FlightState, p: FlightParams, forward: bool) -> Piece:
    climb = (p.climb_mm_s, p.climb_accel_mm_s2)
    # A quantity the stage does not move is brought to rest (it is at rest already unless a hold or a live change
    # caught it moving).
    still_z = speed_phases(s.vz, 0.0, p.climb_accel_mm_s2)
    still_yaw = speed_phases(s.wz, 0.0, p.yaw_accel_rad_s2)
    if not forward:  # pause or stop: everything slows to rest where it is; rotors keep their speed
        stop = speed_phases(s.speed, 0.0, p.accel_mm_s2)
        return Piece(still_z, still_yaw, stop, [], max(duration(still_z), duration(still_yaw), duration(stop)))
    hold_z = approach_phases(s.z, s.vz, p.height_mm, *climb)
    turn = approach_phases(s.yaw, s.wz, s.yaw0 + p.turn_rad, p.yaw_rate_rad_s, p.yaw_accel_rad_s2)
    to_speed = speed_phases(s.speed, p.speed_mm_s, p.accel_mm_s2)
    to_hover = speed_phases(s.rotor, p.hover_rotor_rad_s, p.rotor_accel_rad_s2)
    match s.stage:
        case Stage.CLIMB:
            if to_hover and s.z == s.z_start:  # the rotors reach hover speed before the drone leaves the ground
                return Piece(still_z, still_yaw, [], to_hover, duration(to_hover), spin_up=True)
            # Ends with both at their goal (the rotors are there already, unless a live change moved hover speed).
            return Piece(hold_z, still_yaw, [], to_hover, max(duration(hold_z), duration(to_hover)))
        case Stage.TURN:
            return Piece(hold_z, turn, to_speed, to_hover, duration(turn))
        case Stage.CRUISE:
            until = duration(to_speed) if to_speed else max(p.cruise_s - s.cruised_s, 0.0)
            return Piece(hold_z, turn, to_speed, to_hover, until)
        case Stage.BRAKE:
            stop = speed_phases(s.speed, 0.0, p.accel_mm_s2)
            until = max(duration(stop), duration(still_z), duration(still_yaw))
            return Piece(still_z, still_yaw, stop, to_hover, until)
        case Stage.DESCEND:
            down = approach_phases(s.z, s.vz, p.ground_mm, *climb)
            return Piece(down, still_yaw, [], to_hover, duration(down))
        case Stage.LANDED:
            spin = speed_phases(s.rotor, 0.0, p.rotor_accel_rad_s2)
            return Piece([], [], [], spin, duration(spin))
        case _:  # HOVERING: the flight is over
            return Piece(still_z, still_yaw, [], to_hover, math.inf)


def _next_stage(s: FlightState, p: FlightParams) -> Stage:
    match s.stage:
        case Stage.CLIMB:
            return Stage.TURN if s.rotor == p.hover_rotor_rad_s and s.z == p.height_mm else Stage.CLIMB
        case Stage.TURN:
            return Stage.CRUISE
        case Stage.CRUISE:
            return Stage.BRAKE if s.speed == p.speed_mm_s and s.cruised_s >= p.cruise_s else Stage.CRUISE
        case Stage.BRAKE:
            return Stage.DESCEND if p.land else Stage.HOVERING
        case Stage.DESCEND:
            return Stage.LANDED
    return s.stage


def _breaks(phases: Phases, h: float) -> list[float]:
    """The times within (0, h) at which ``phases`` change acceleration."""
    ends = list(itertools.accumulate(d for d, _ in phases))
    return [t for t in ends if 0.0 < t < h]


def forward_xy(s: FlightState, piece: Piece, a: float, b: float) -> tuple[float, float]:
    """How far (x, y) the drone flies between ``a`` and ``b`` seconds into ``piece``: the integral of
    speed(t) * (cos, sin) yaw(t)."""
    if not piece.yaw and s.wz == 0.0:  # a constant heading: the distance along it, exactly
        distance = state_at(0.0, s.speed, piece.speed, b)[0] - state_at(0.0, s.speed, piece.speed, a)[0]
        return distance * math.cos(s.yaw), distance * math.sin(s.yaw)
    # Quadrature on each stretch where heading and speed are smooth (split at their phase changes), in short
    # stretches so that a long step is as exact as many short ones.
    edges = sorted({a, b, *(t for t in _breaks(piece.yaw, b) + _breaks(piece.speed, b) if t > a)})
    dx = dy = 0.0
    for lo, hi in itertools.pairwise(edges):
        n = max(1, math.ceil((hi - lo) / QUADRATURE_S))
        for k in range(n):
            t0, width = lo + (hi - lo) * k / n, (hi - lo) / n
            for node, weight in zip(_NODES, _WEIGHTS, strict=True):
                heading, _ = state_at(s.yaw, s.wz, piece.yaw, t0 + node * width)
                _, v = state_at(0.0, s.speed, piece.speed, t0 + node * width)
                dx += weight * width * v * math.cos(heading)
                dy += weight * width * v * math.sin(heading)
    return dx, dy


def state_in(s: FlightState, piece: Piece, t: float, x: float, y: float) -> FlightState:
    """The state ``t`` seconds into ``piece`` (which starts at ``s``), at (x, y)."""
    z, vz = state_at(s.z, s.vz, piece.z, t)
    yaw, wz = state_at(s.yaw, s.wz, piece.yaw, t)
    _, speed = state_at(0.0, s.speed, piece.speed, t)
    _, rotor = state_at(0.0, s.rotor, piece.rotor, t)
    cruised = s.cruised_s + (t if s.stage is Stage.CRUISE and not piece.speed else 0.0)
    return replace(s, t_s=s.t_s + t, x=x, y=y, z=z, vz=vz, yaw=yaw, wz=wz, speed=speed, rotor=rotor,
                   cruised_s=cruised)


def advance(s: FlightState, piece: Piece, h: float) -> FlightState:
    """Move every quantity ``h`` seconds along its piece."""
    dx, dy = forward_xy(s, piece, 0.0, h)
    return state_in(s, piece, h, s.x + dx, s.y + dy)


def _snap(s: FlightState, p: FlightParams, piece: Piece) -> FlightState:
    """At an event the quantity that arrived is exactly at its goal (float rounding aside)."""
    match s.stage:
        case Stage.CLIMB if piece.spin_up:
            return replace(s, rotor=p.hover_rotor_rad_s)
        case Stage.CLIMB:
            return replace(s, z=p.height_mm, vz=0.0, rotor=p.hover_rotor_rad_s)
        case Stage.TURN:
            return replace(s, yaw=s.yaw0 + p.turn_rad, wz=0.0)
        case Stage.CRUISE if piece.speed:
            return replace(s, speed=p.speed_mm_s)
        case Stage.CRUISE:
            return replace(s, cruised_s=p.cruise_s)
        case Stage.BRAKE:
            return replace(s, speed=0.0, vz=0.0, wz=0.0)
        case Stage.DESCEND:
            return replace(s, z=p.ground_mm, vz=0.0)
        case Stage.LANDED:
            return replace(s, rotor=0.0)
    return s


def fly(s: FlightState, p: FlightParams, dt_s: float, forward: bool = True) -> FlightState:
    """The state ``dt_s`` later. ``forward`` runs the flight; otherwise it holds: everything slows to rest in place
    and hovers (the stage is kept, so the flight goes on from there)."""
    left = dt_s
    for _ in range(16):  # a tick crosses a few stage boundaries at most
        if left <= 0.0 or (forward and s.finished):
            break
        piece = next_piece(s, p, forward)
        if piece.until_s > left:
            return advance(s, piece, left)
        s = advance(s, piece, piece.until_s)
        left -= piece.until_s
        if not forward:  # at rest: hover for the rest of the tick
            return replace(s, vz=0.0, wz=0.0, speed=0.0, t_s=s.t_s + left)
        s = cross(s, p, piece)
    return s


def cross(s: FlightState, p: FlightParams, piece: Piece) -> FlightState:
    """At the end of ``piece``: what arrived is exactly at its goal, and the next stage begins when its condition
    is met."""
    s = _snap(s, p, piece)
    return replace(s, stage=_next_stage(s, p))


def ended(s: FlightState, p: FlightParams) -> FlightState:
    """The flight as a stop leaves it, at rest: landed if it had landed or never lifted off (still where it took
    off, its rotors short of hover speed), else hovering."""
    if s.stage in (Stage.LANDED, Stage.HOVERING):
        return s
    grounded = s.z == s.z_start and s.rotor < p.hover_rotor_rad_s
    return replace(s, stage=Stage.LANDED if grounded else Stage.HOVERING)


def rotor_speeds(rotor: float, accel: tuple[float, float, float], yaw_share: float, count: int) -> list[float]:
    """Each rotor's speed: the collective ``rotor``, scaled for the thrust the acceleration (mm/s²) needs (thrust
    grows with the square of rotor speed), plus ``yaw_share`` of it for yaw, alternating with the rotors' spin
    direction."""
    ax, ay, az = accel
    thrust = math.sqrt(ax * ax + ay * ay + (az + G_MM_S2) ** 2) / G_MM_S2
    base = rotor * math.sqrt(thrust)
    return [base * (1.0 + yaw_share * (1 if i % 2 == 0 else -1)) for i in range(count)]
