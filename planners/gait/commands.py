"""The gait planner's messages: the RPC methods it adds (walk, move, reach, pose) and its job file, a gait script.

A gait script (TOML or JSON) is a list of the same commands, each held for ``for_s`` seconds; ``live = true`` keeps
the robot under live control after the last one (an empty script with ``live = true`` is pure teleoperation):

    name = "square"
    live = false
    [[steps]]
    pose = { name = "stand" }
    for_s = 2.0
    [[steps]]
    walk = { direction = "forward", speed_mm_s = 30 }
    for_s = 4.0
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

Direction = Literal["forward", "backward", "left", "right", "turn-left", "turn-right", "stop"]
GaitKind = Literal["creep", "trot"]
PoseName = Literal["stand", "sit", "rest"]

DEFAULT_SPEED_MM_S = 15.0
#: Foot targets must lie within this (mm) of the body frame's origin on every axis: beyond any leg, and the squares
#: of coordinates past it would lose the millimetre.
MAX_TARGET_MM = 1e6
DEFAULT_YAW_RATE_RAD_S = 0.08

#: Unit (vx, vy, yaw) of each direction: linear ones scale by the speed, turns by the yaw rate.
DIRECTIONS: dict[str, tuple[float, float, float]] = {
    "forward": (1.0, 0.0, 0.0), "backward": (-1.0, 0.0, 0.0), "left": (0.0, 1.0, 0.0), "right": (0.0, -1.0, 0.0),
    "turn-left": (0.0, 0.0, 1.0), "turn-right": (0.0, 0.0, -1.0), "stop": (0.0, 0.0, 0.0)}


class Params(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Reply(BaseModel):
    model_config = ConfigDict(extra="ignore")


class WalkParams(Params):
    direction: Direction
    speed_mm_s: float = Field(DEFAULT_SPEED_MM_S, gt=0.0, le=10_000.0, description="for forward, backward, left, right")
    yaw_rate_rad_s: float = Field(DEFAULT_YAW_RATE_RAD_S, gt=0.0, le=10.0, description="for the turns")
    gait: GaitKind | None = Field(None, description="default: the settings' gait")

    def velocity(self) -> tuple[float, float, float]:
        x, y, w = DIRECTIONS[self.direction]
        return x * self.speed_mm_s, y * self.speed_mm_s, w * self.yaw_rate_rad_s


class MoveParams(Params):
    vx_mm_s: float = Field(0.0, ge=-10_000.0, le=10_000.0, description="forward")
    vy_mm_s: float = Field(0.0, ge=-10_000.0, le=10_000.0, description="to the left")
    yaw_rad_s: float = Field(0.0, ge=-10.0, le=10.0, description="anticlockwise seen from above")
    gait: GaitKind | None = None

    def velocity(self) -> tuple[float, float, float]:
        return self.vx_mm_s, self.vy_mm_s, self.yaw_rad_s


class VelocityReply(Reply):
    vx_mm_s: float
    vy_mm_s: float
    yaw_rad_s: float
    gait: GaitKind
    cycle_s: float
    stride_mm: float = Field(description="the longest stance travel of any foot at this velocity")


class ReachParams(Params):
    leg: str
    x_mm: float = Field(ge=-MAX_TARGET_MM, le=MAX_TARGET_MM, allow_inf_nan=False)
    y_mm: float = Field(ge=-MAX_TARGET_MM, le=MAX_TARGET_MM, allow_inf_nan=False)
    z_mm: float = Field(ge=-MAX_TARGET_MM, le=MAX_TARGET_MM, allow_inf_nan=False)


class ReachReply(Reply):
    leg: str
    angles_rad: list[float]
    error_mm: float


class PoseParams(Params):
    name: PoseName
    height_mm: float | None = Field(None, gt=0.0, description="default: the pose's height from the settings")
    roll_rad: float = Field(0.0, ge=-1.0, le=1.0, description="body tilt about x (left side up)")
    pitch_rad: float = Field(0.0, ge=-1.0, le=1.0, description="body tilt about y (nose down)")


class PoseReply(Reply):
    name: PoseName
    height_mm: float
    roll_rad: float
    pitch_rad: float


class ScriptStep(Params):
    walk: WalkParams | None = None
    move: MoveParams | None = None
    pose: PoseParams | None = None
    for_s: float = Field(gt=0.0, le=86_400.0, description="how long this command holds")

    @model_validator(mode="after")
    def _one(self) -> ScriptStep:
        if sum(x is not None for x in (self.walk, self.move, self.pose)) != 1:
            raise ValueError("each step gives exactly one of walk, move and pose")
        return self


class Script(Params):
    name: str | None = None
    live: bool = Field(False, description="stay under live control after the last step, until stop")
    steps: list[ScriptStep] = Field(default_factory=list, max_length=100_000)

    @model_validator(mode="after")
    def _something(self) -> Script:
        if not self.steps and not self.live:
            raise ValueError("a script needs steps, or live = true")
        return self
