"""What ``tracker.ArrayTracker.step`` returns for one frame of one array."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from .reconstruct import PoseEstimate

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


class TrackResult(NamedTuple):
    """One frame's output for an array of ``N`` fiducials.

    A NamedTuple rather than a frozen dataclass: built on every frame, it costs a third
    of the dataclass's construction.

    Attributes:
        position_mm: published position, (N, 3); NaN where no estimate exists. With the
            rigid fusion (``fused``), where the fused pose places the fiducial.
        velocity_mm_s: velocity, (N, 3).
        std_mm: 1-σ of the position per axis, (N, 3).
        nis: normalised innovation squared where a measurement was used, else NaN, (N,).
        status: ``FiducialStatus`` codes, (N,).
        occluded: the fiducial is judged covered (shifted), with hysteresis, (N,).
        occlusion_shift_mm: estimated size of that shift, mm, NaN where not occluded, (N,).
        pose: the array's rigid pose, or None without geometry or < 3 trusted fiducials.
        geometry_alarm: the fit residual has stayed above the array's ``fre_max_mm``.
        moving: the motion-adaptive filter is on its moving model this frame.
        own_position_mm: with the rigid fusion, each fiducial's own estimate (its
            filter, or the array judge's reconstruction), what ``position_mm`` is
            without the fusion, (N, 3) mm; None without the fusion.
        own_std_mm: the same for ``std_mm``, (N, 3) mm; None without the fusion.
        fused: ``position_mm`` is the fused pose's placement on this frame (except for
            a covered fiducial, which keeps its own estimate).
        moving_probability: the fused pose's weight of its moving model (NaN without).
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
    moving: bool = False
    own_position_mm: FloatArray | None = None
    own_std_mm: FloatArray | None = None
    fused: bool = False
    moving_probability: float = math.nan
