"""Builds the numeric tracker of one array from the service configuration.

The one place where configuration (pydantic) meets the pure core: the pipeline asks
for a tracker, this module decides which noise model and options it gets.
"""

from __future__ import annotations

from .config import FilterConfig, ServiceConfig
from .core import PaperNoise, ProcessNoise, WhiteJerkNoise
from .core.tracker import ArrayTracker


def process_noise(config: FilterConfig) -> ProcessNoise:
    """The process-noise model the filter section names."""
    if config.model == "white_jerk":
        return WhiteJerkNoise(config.q_jerk_mm2_s5)
    return PaperNoise(config.q)


def build_tracker(config: ServiceConfig, array: str, fiducial_ids: list[int]) -> ArrayTracker:
    """The tracker for ``array`` whose fiducials, in row order, are ``fiducial_ids``."""
    f = config.filter
    return ArrayTracker(len(fiducial_ids), process_noise(f), f.r_mm2, f.p0_diag)
