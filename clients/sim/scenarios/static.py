"""A still array: the paper's four fiducials at rest, with the paper's noise.

For noise calibration (``kf-report --estimate-noise`` must recover ``noise_std_mm``) and
for false-alarm checks: nothing moves and nothing is hidden, so every alert raised on
this stream is a false one.
"""

from __future__ import annotations

import numpy as np

from .base import PAPER_NOISE_STD_MM, Scenario, measured
from .paper import PAPER_FIDUCIALS_MM, PAPER_GEOMETRY_MM


def generate(
    seed: int = 0,
    duration_s: float = 60.0,
    rate_hz: float = 200.0,
    noise_std_mm: tuple[float, float, float] = PAPER_NOISE_STD_MM,
) -> Scenario:
    """``round(duration_s · rate_hz)`` frames of the paper's start pose plus Gaussian noise.

    Args:
        seed: seed of ``numpy.random.default_rng``; the same seed gives the same bits.
        duration_s: length of the stream, s.
        rate_hz: frames per second.
        noise_std_mm: standard deviation of the measurement noise per axis (x, y, z), mm.
    """
    n_frames = max(1, round(duration_s * rate_hz))
    truth = np.broadcast_to(PAPER_FIDUCIALS_MM, (n_frames, *PAPER_FIDUCIALS_MM.shape)).copy()
    rng = np.random.default_rng(seed)
    raw = measured(truth, rng, noise_std_mm)
    return Scenario(
        name="static",
        rate_hz=rate_hz,
        fiducial_ids=np.arange(1, 5),
        geometry_mm=PAPER_GEOMETRY_MM,
        truth_mm=truth,
        raw_mm=raw,
        frame_sent=np.ones(n_frames, dtype=bool),
    )
