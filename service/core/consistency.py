"""Is a filter bank consistent with the measurements? Two array-wide statistics.

Both are asked once per array (its fiducials move rigidly together), over every
fiducial's innovations ``y = z − H·x⁻``, and both leave one fiducial out of the answer
so that a covered or spiking fiducial cannot answer alone:

* ``trimmed_mean_nis``: the mean NIS without the largest. Large when the bank's
  predictions miss by much more than the configured noise: a lag of millimetres, the
  onset of a reach. It is measured against the *configured* ``R``.
* ``Whiteness``: the lag-one autocorrelation of each fiducial's innovations,
  ``ρ = E[yₖ·yₖ₋₁] / E[yₖ²]`` (exponentially weighted, axes weighted by ``1/R``), and
  its median over fiducials. A consistent filter's innovations are white (``ρ ≈ 0``); a
  filter that lags keeps missing on the same side (``ρ → 1``). The ratio does not depend
  on the noise's scale, so it sees a lag that is small against the configured ``R``
  but large against the tracker's real noise: ``ρ ≈ b² / (b² + σ²)`` for a lag ``b``
  under noise ``σ``, so 0.03 mm per axis under 0.02 mm of noise gives ``ρ ≈ 0.7``
  while its NIS, with ``R`` configured as 0.15² mm², is about 0.2. That is a slow
  drift, which the NIS cannot tell from stillness.

Units: NIS and ``ρ`` are dimensionless; innovations mm.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


def trimmed_mean_nis(nis: FloatArray) -> float:
    """Mean NIS of the updated fiducials without the largest one (NaN entries ignored).

    Dropping the largest keeps one shifted or spiking fiducial from looking like motion.
    Returns NaN when no fiducial was updated.
    """
    # Plain floats: at N = 4 one ``tolist`` beats the four numpy reductions it replaces.
    # The sum runs left to right from 0.0, as numpy's does for fewer than 8 values, so
    # the result is the same to the bit.
    finite: list[float] = [value for value in nis.tolist() if math.isfinite(value)]
    count = len(finite)
    if count == 0:
        return float("nan")
    total = 0.0
    for value in finite:
        total += value
    if count >= 3:
        return (total - max(finite)) / (count - 1)
    return total / count


class Whiteness:
    """Per-fiducial lag-one autocorrelation of innovations, EWMA-smoothed; median over rows.

    Args:
        n: fiducials.
        smoothing: EWMA weight of the newest pair of frames, (0, 1]; 0.1 averages over
            about 20 frames.
        r_mm2: measurement variance per axis, (3,) mm²: each axis is weighted by its
            inverse, so the noisy axis does not dominate.
        min_pairs: consecutive updated pairs a fiducial needs before it counts.
    """

    def __init__(self, n: int, smoothing: float, r_mm2: FloatArray, min_pairs: int = 10) -> None:
        self.n = n
        self.smoothing = smoothing
        self.min_pairs = min_pairs
        self._w: list[float] = (1.0 / np.asarray(r_mm2, dtype=np.float64)).tolist()
        self.reset()

    def reset(self) -> None:
        """Forget every fiducial's history (the bank restarted)."""
        n = self.n
        self._cross = [0.0] * n
        self._square = [0.0] * n
        self._pairs = [0] * n
        self._prev: list[list[float] | None] = [None] * n

    def forget(self, rows: list[int]) -> None:
        """Forget the history of ``rows`` (their filters restarted)."""
        for i in rows:
            self._cross[i] = self._square[i] = 0.0
            self._pairs[i] = 0
            self._prev[i] = None

    def update(self, innovation_mm: FloatArray) -> float:
        """Add one frame's innovations (N, 3; NaN rows: not updated) and return the
        median ``ρ`` over fiducials with enough pairs (NaN if fewer than two have)."""
        alpha = self.smoothing
        wx, wy, wz = self._w
        cross_sums, square_sums, pairs, previous = (
            self._cross,
            self._square,
            self._pairs,
            self._prev,
        )
        rhos: list[float] = []
        # Plain floats: four rows of three numbers (``v - v == 0`` is False for NaN, inf).
        for i, row in enumerate(innovation_mm.tolist()):
            x, y, z = row
            if not (x - x == 0.0 and y - y == 0.0 and z - z == 0.0):
                previous[i] = None
                continue
            prev = previous[i]
            previous[i] = row
            if prev is None:
                continue
            px, py, pz = prev
            cross = cross_sums[i] + alpha * (
                x * px * wx + y * py * wy + z * pz * wz - cross_sums[i]
            )
            square = square_sums[i] + alpha * (
                x * x * wx + y * y * wy + z * z * wz - square_sums[i]
            )
            cross_sums[i], square_sums[i] = cross, square
            pairs[i] += 1
            if pairs[i] >= self.min_pairs and square > 0.0:
                rhos.append(cross / square)
        m = len(rhos)
        if m < 2:
            return math.nan
        rhos.sort()
        return rhos[m // 2] if m % 2 else 0.5 * (rhos[m // 2 - 1] + rhos[m // 2])
