"""Builds the numeric tracker of one array from the service configuration.

The one place where configuration (pydantic) meets the pure core: the pipeline asks
for a tracker, this module decides which noise model and options it gets. The paper's
model gets no gate and no occlusion tests unless the file turns them on, so
``deploy/paper.yaml`` stays exactly the paper.
"""

from __future__ import annotations

import numpy as np

from .config import ArrayConfig, FilterConfig, ServiceConfig
from .core import FilterCache, PaperNoise, ProcessNoise, WhiteJerkNoise
from .core.rigid_fusion import PoseModels
from .core.settings import (
    FusionSettings,
    GateSettings,
    GeometrySettings,
    LatchSettings,
    SwitchSettings,
)
from .core.tracker import ArrayTracker


def process_noise(config: FilterConfig) -> ProcessNoise:
    """The process-noise model the filter section names (the still one for ``adaptive``)."""
    if config.model == "white_jerk":
        return WhiteJerkNoise(config.q_jerk_mm2_s5)
    return PaperNoise(config.q)


def _geometry(
    config: FilterConfig, array: ArrayConfig, fiducial_ids: list[int]
) -> GeometrySettings | None:
    """The array's geometry in the pipeline's row order, or None if a row has none."""
    if not all(fid in array.fiducials for fid in fiducial_ids) or len(fiducial_ids) < 3:
        return None
    o = config.occlusion
    return GeometrySettings(
        geometry_mm=np.array([array.fiducials[fid] for fid in fiducial_ids], dtype=float),
        fre_max_mm=array.fre_max_mm,
        fre_frames=o.fre_frames,
        detect_window=o.detect_window,
        clear_window=o.clear_window,
        latch=LatchSettings(
            o.on_level, o.off_level, o.confirm_frames, o.clear_frames, o.step_confirm_frames
        ),
        tie_ratio=o.tie_ratio,
    )


def _fusion(config: FilterConfig, n: int) -> PoseModels:
    """The rigid fusion's two pose models (``core/rigid_fusion.py``) for ``n`` fiducials:
    the still one the still bank's model made rigid."""
    f = config.fusion
    settings = FusionSettings(
        moving_q_jerk_mm2_s5=f.moving_q_jerk_mm2_s5,
        rotation_share=f.rotation_share,
        to_moving=f.to_moving,
        to_still=f.to_still,
        consistency_level=f.consistency_level,
    )
    return PoseModels.of(
        process_noise(config), n, settings, config.p0_diag, config.adaptive.moving_p0_diag
    )


def build_tracker(
    config: ServiceConfig,
    array: str,
    fiducial_ids: list[int],
    cache: FilterCache | None = None,
) -> ArrayTracker:
    """The tracker for ``array`` whose fiducials, in row order, are ``fiducial_ids``.

    Geometry comes from the ``arrays`` entry named ``array``; an array without one, or
    whose stream carries a fiducial id the entry does not list, is tracked fiducial by
    fiducial (no pose, no occlusion tests). ``cache``: the start paths the trackers of
    one service instance share (hand the same one to every call); None gives the
    tracker its own, which computes what a shared one would replay.
    """
    f = config.filter
    moving = switch = fast = None
    moving_p0 = f.adaptive.moving_p0_diag
    if f.model == "adaptive":
        a = f.adaptive
        moving = WhiteJerkNoise(a.moving_q_jerk_mm2_s5)
        if a.fast_q_jerk_mm2_s5 is not None:
            fast = WhiteJerkNoise(a.fast_q_jerk_mm2_s5)
        switch = SwitchSettings(
            enter_nis=a.enter_nis,
            smoothing=a.smoothing,
            still_speed_mm_s=a.still_speed_mm_s,
            still_frames=a.still_frames,
            settle_frames=a.settle_frames,
            lag_level=a.lag_level,
            lag_smoothing=a.lag_smoothing,
            fast_enter_nis=a.fast_enter_nis,
            fast_exit_nis=a.fast_exit_nis,
            fast_warmup_frames=a.fast_warmup_frames,
            coast_velocity_s=a.coast_velocity_s,
            coast_accel_s=a.coast_accel_s,
        )
    gate = (
        GateSettings(f.gate.nis_gate, f.gate.max_consecutive, reacquire=f.gate.reacquire)
        if f.gate_on
        else None
    )
    geometry = None
    if f.occlusion_on:
        entry = next((entry for entry in config.arrays if entry.name == array), None)
        if entry is not None:
            geometry = _geometry(f, entry, fiducial_ids)
    return ArrayTracker(
        len(fiducial_ids),
        process_noise(f),
        f.r_mm2,
        f.p0_diag,
        moving_noise=moving,
        moving_p0_diag=moving_p0,
        switch=switch,
        fast_noise=fast,
        gate=gate,
        geometry=geometry,
        cache=cache,
        fusion=_fusion(f, len(fiducial_ids)) if geometry is not None and f.fusion_on else None,
    )
