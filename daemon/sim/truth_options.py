"""``[transports.NAME.options.truth]``: how a simulated cable machine differs from its settings (read only by the
simulator, under ``tetherd --sim``; ``cable_truth.TrueMachine`` is the machine)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

Vec3 = tuple[float, float, float]


class TruthOptions(BaseModel):
    """How the simulated machine differs from its settings."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    anchor_error_mm: dict[str, Vec3] = Field(
        default_factory=dict, description="cable -> true anchor minus the settings' anchor, before the gauge")
    zero_offset_mm: dict[str, float] = Field(
        default_factory=dict, description="cable -> what its encoder reads minus the cable's true free length")
    stiffness_n_per_mm_m: float | dict[str, float] | None = Field(
        None, description="stiffness of 1 m of each cable (N/mm); none: rigid cables")
    encoder_noise_mm: float = Field(0.0, ge=0.0, le=10.0, description="standard deviation of each reading")
    effector_mass_kg: float | None = Field(None, gt=0.0, description="default: the planner's effector_mass_kg")
    seed: int = 0
