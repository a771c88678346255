"""The ``filter:`` section of the service's YAML, as frozen pydantic models.

Its defaults are the core's own (``service/core/settings.py``); ``service/config.py``
holds the rest of the file and re-exports these. ``deploy/or.yaml`` documents every key
with its unit and default.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

from .core import settings as core  # the filter sections' defaults: the core's own

PositiveFloat = Annotated[float, Field(gt=0, allow_inf_nan=False)]
PositiveVector3 = tuple[PositiveFloat, PositiveFloat, PositiveFloat]


class Section(BaseModel):
    """A section of the file: unknown keys rejected, frozen."""

    model_config = ConfigDict(extra="forbid", frozen=True)


class AdaptiveConfig(Section):
    """The motion-adaptive model (``model: adaptive``): still, moving and fast banks.

    The still model is the paper's ``Q = q·I`` (``filter.q``); the moving one is white
    jerk with ``moving_q_jerk_mm2_s5``, the fast one with ``fast_q_jerk_mm2_s5`` (null:
    none). See ``docs/robustness.md`` for how they were tuned.
    """

    moving_q_jerk_mm2_s5: PositiveFloat = core.ModelSettings.moving_q_jerk_mm2_s5
    moving_p0_diag: PositiveVector3 = core.ModelSettings.moving_p0_diag
    enter_nis: PositiveFloat = core.SwitchSettings.enter_nis
    smoothing: float = Field(core.SwitchSettings.smoothing, gt=0, le=1)
    still_speed_mm_s: PositiveFloat = core.SwitchSettings.still_speed_mm_s
    still_frames: int = Field(core.SwitchSettings.still_frames, ge=1)
    settle_frames: int = Field(core.SwitchSettings.settle_frames, ge=1)
    lag_level: float = Field(core.SwitchSettings.lag_level, gt=0, lt=1)
    lag_smoothing: float = Field(core.SwitchSettings.lag_smoothing, gt=0, le=1)
    fast_q_jerk_mm2_s5: PositiveFloat | None = core.ModelSettings.fast_q_jerk_mm2_s5
    fast_enter_nis: PositiveFloat = core.SwitchSettings.fast_enter_nis
    fast_exit_nis: PositiveFloat = core.SwitchSettings.fast_exit_nis
    fast_warmup_frames: int = Field(core.SwitchSettings.fast_warmup_frames, ge=1)
    coast_velocity_s: PositiveFloat = core.SwitchSettings.coast_velocity_s
    coast_accel_s: PositiveFloat = core.SwitchSettings.coast_accel_s


class GateConfig(Section):
    """The spike gate: a measurement with predicted NIS above ``nis_gate`` is rejected;
    ``enabled: null`` (the default) means on for every model except ``paper``."""

    enabled: bool | None = None
    nis_gate: PositiveFloat = core.GateSettings.nis_gate
    max_consecutive: int = Field(core.GateSettings.max_consecutive, ge=1)
    reacquire: bool = core.GateSettings.reacquire


class OcclusionConfig(Section):
    """Occlusion tests, pose and reconstruction for arrays with geometry (``arrays``);
    ``enabled: null`` (the default) means on for every model except ``paper``. Levels are
    χ²-like statistics (dimensionless), windows and counts are frames."""

    enabled: bool | None = None
    detect_window: int = Field(core.GeometrySettings.detect_window, ge=2)
    clear_window: int = Field(core.GeometrySettings.clear_window, ge=2)
    on_level: PositiveFloat = core.LatchSettings.on_level
    off_level: PositiveFloat = core.LatchSettings.off_level
    confirm_frames: int = Field(core.LatchSettings.confirm_frames, ge=1)
    clear_frames: int = Field(core.LatchSettings.clear_frames, ge=1)
    step_confirm_frames: int = Field(core.LatchSettings.step_confirm_frames, ge=1)
    tie_ratio: float = Field(core.GeometrySettings.tie_ratio, gt=0, le=1)
    fre_frames: int = Field(core.GeometrySettings.fre_frames, ge=1)


class FusionConfig(Section):
    """The rigid fusion, for arrays with geometry where the occlusion tests run: the
    array's pose filtered from its trusted fiducials' measurements and published as
    their positions, each fiducial's own estimate beside it (``service/core/
    rigid_fusion.py``, ``docs/method.md``).

    The still pose model is the still model's (``filter.q``) made rigid; the moving one
    is white jerk with ``moving_q_jerk_mm2_s5`` on the array's centroid and
    ``rotation_share`` of it on its rotation. ``to_moving``/``to_still`` are the
    probabilities per frame that a still array starts moving and a moving one stops.
    A frame whose fused placements stray from the own estimates past
    ``consistency_level`` (χ²-like, in the own estimates' variance) and from the
    measurements more than they do publishes the own estimates.
    """

    enabled: bool = core.FusionSettings.enabled
    moving_q_jerk_mm2_s5: PositiveFloat = core.FusionSettings.moving_q_jerk_mm2_s5
    rotation_share: PositiveFloat = core.FusionSettings.rotation_share
    to_moving: float = Field(core.FusionSettings.to_moving, gt=0, lt=1)
    to_still: float = Field(core.FusionSettings.to_still, gt=0, lt=1)
    consistency_level: PositiveFloat = core.FusionSettings.consistency_level


class FilterConfig(Section):
    """The per-fiducial Kalman filter (``service/core``).

    ``model``: ``paper`` (``Q = q·I``, exactly the paper), ``white_jerk`` (spectral density
    ``q_jerk_mm2_s5``) or ``adaptive`` (the operating-room default: the paper's model
    while the array is still, white jerk while it moves).
    """

    model: Literal["paper", "white_jerk", "adaptive"] = "adaptive"
    q: PositiveFloat = core.ModelSettings.q
    q_jerk_mm2_s5: PositiveFloat = core.ModelSettings.q_jerk_mm2_s5
    r_mm2: PositiveVector3 = core.ModelSettings.r_mm2
    p0_diag: PositiveVector3 = core.ModelSettings.p0_diag
    adaptive: AdaptiveConfig = AdaptiveConfig()
    gate: GateConfig = GateConfig()
    occlusion: OcclusionConfig = OcclusionConfig()
    fusion: FusionConfig = FusionConfig()

    @property
    def gate_on(self) -> bool:
        """Whether the spike gate runs (``enabled: null`` → all models but ``paper``)."""
        return self.model != "paper" if self.gate.enabled is None else self.gate.enabled

    @property
    def occlusion_on(self) -> bool:
        """Whether occlusion tests and pose run for arrays with geometry."""
        return self.model != "paper" if self.occlusion.enabled is None else self.occlusion.enabled

    @property
    def fusion_on(self) -> bool:
        """Whether arrays with geometry publish their fused pose (it needs the occlusion
        tests' trust, so those too)."""
        return self.occlusion_on and self.fusion.enabled
