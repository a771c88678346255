"""One array's numeric tracking step: filter bank, gating and fiducial status.

``ArrayTracker.step`` takes one frame of measured positions and returns, per fiducial,
what the service publishes: position, velocity, 1-σ, NIS and a status. It holds no
notion of seq, keys, clocks or alerts; the pipeline (``service/pipeline.py``) owns
those and calls ``reset`` when it declares a fiducial lost.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np
from numpy.typing import NDArray

from .kalman import FilterBank
from .noise import ProcessNoise

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


class FiducialStatus(IntEnum):
    """Per-fiducial status codes; the wire names are the lower-case member names."""

    INIT = 0
    TRACKING = 1
    COASTING = 2
    REJECTED = 3
    RECONSTRUCTED = 4
    LOST = 5


@dataclass(frozen=True)
class TrackResult:
    """One frame's output for an array of ``N`` fiducials.

    Attributes:
        position_mm: published position, (N, 3); NaN where no estimate exists.
        velocity_mm_s: velocity, (N, 3).
        std_mm: 1-σ of the position per axis, (N, 3).
        nis: normalised innovation squared where a measurement was used, else NaN, (N,).
        status: ``FiducialStatus`` codes, (N,).
        occluded: the fiducial is judged covered (shifted), with hysteresis, (N,).
        occlusion_shift_mm: estimated size of that shift, mm, NaN where not occluded, (N,).
        pose: the array's rigid pose, or None without geometry or < 3 trusted fiducials.
        geometry_alarm: the fit residual has stayed above the array's ``fre_max_mm``.
    """

    position_mm: FloatArray
    velocity_mm_s: FloatArray
    std_mm: FloatArray
    nis: FloatArray
    status: NDArray[np.int8]
    occluded: BoolArray | None = None
    occlusion_shift_mm: FloatArray | None = None
    pose: PoseEstimate | None = None
    geometry_alarm: bool = False


@dataclass(frozen=True)
class PoseEstimate:
    """``p_tracker = rotation · p_array + translation_mm`` fitted to trusted fiducials.

    Attributes:
        rotation: proper rotation matrix, (3, 3).
        translation_mm: (3,), mm.
        fre_mm: RMS residual of the fiducials used, mm.
        used: which fiducials entered the fit, (N,).
    """

    rotation: FloatArray
    translation_mm: FloatArray
    fre_mm: float
    used: BoolArray = field(repr=False)


class ArrayTracker:
    """Per-fiducial filters of one array.

    Args:
        n: number of fiducials.
        noise: process-noise model.
        r_mm2: measurement variance per axis (3,), mm².
        p0_diag: initial covariance diagonal for ``[p, v, a]`` (3,).
    """

    def __init__(
        self,
        n: int,
        noise: ProcessNoise,
        r_mm2: tuple[float, float, float],
        p0_diag: tuple[float, float, float],
    ) -> None:
        self.n = n
        self.bank = FilterBank(n, noise, r_mm2, p0_diag)

    def reset(self, rows: BoolArray) -> None:
        """Drop the filters of ``rows``; they restart at their next measurement."""
        self.bank.reset(rows)

    def step(self, z_mm: FloatArray, dt_s: float) -> TrackResult:
        """Filter one frame: ``z_mm`` (N, 3) mm with NaN rows for unseen fiducials."""
        result = self.bank.step(z_mm, dt_s)
        status = np.full(self.n, FiducialStatus.COASTING, dtype=np.int8)
        status[result.updated] = FiducialStatus.TRACKING
        status[result.initialised] = FiducialStatus.INIT
        status[~self.bank.initialised] = FiducialStatus.LOST
        return TrackResult(
            position_mm=result.position_mm,
            velocity_mm_s=result.velocity_mm_s,
            std_mm=result.std_mm,
            nis=result.nis,
            status=status,
        )
