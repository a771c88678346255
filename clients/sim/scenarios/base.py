"""What every scenario generator returns: raw measurements and truth as arrays."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: The paper's measurement noise, read as standard deviations (mm): see docs/method.md.
PAPER_NOISE_STD_MM = (0.15, 0.15, 0.21)


@dataclass(frozen=True)
class Scenario:
    """A simulated recording of one array.

    Attributes:
        name: scenario name (``paper``, ``static``, ...).
        rate_hz: frames per second; frame ``k`` is captured at ``k / rate_hz`` s.
        fiducial_ids: wire ids of the fiducials, shape (N,).
        geometry_mm: the fiducials in the array's own frame, shape (N, 3), mm.
        truth_mm: true positions in the tracker frame, shape (T, N, 3), mm.
        raw_mm: measured positions, shape (T, N, 3), mm; NaN where a fiducial is not seen.
        frame_sent: False for frames the tracker never sends (whole-frame gaps), (T,).
        events: named spans ``(label, first_frame, end_frame)`` for the report and the
            benchmarks (an occlusion, a dropout); end is exclusive.
    """

    name: str
    rate_hz: float
    fiducial_ids: NDArray[np.int64]
    geometry_mm: FloatArray
    truth_mm: FloatArray
    raw_mm: FloatArray
    frame_sent: BoolArray
    events: list[tuple[str, int, int]] = field(default_factory=list)

    @property
    def n_frames(self) -> int:
        """Frames in the scenario, sent or not."""
        return int(self.truth_mm.shape[0])


def measured(
    truth_mm: FloatArray, rng: np.random.Generator, noise_std_mm: tuple[float, float, float]
) -> FloatArray:
    """``truth_mm`` plus Gaussian noise of ``noise_std_mm`` per axis (mm), from ``rng``.

    One draw of ``truth_mm.shape`` normals, so a scenario that draws its trajectory
    first and then calls this gives the same bits for the same seed.
    """
    noise: FloatArray = rng.normal(size=truth_mm.shape) * np.asarray(noise_std_mm, dtype=float)
    return truth_mm + noise
