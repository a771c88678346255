"""numpy versions of statistics the core computes on plain floats, for tests only.

At N = 4 a frame is twelve numbers, so production keeps one implementation of each
statistic in plain Python floats (``service/core/occlusion.py``, ``geometry.py``,
``qcp.py``). These are the same statistics written the direct numpy way, as they were
before; the tests hold the production path to them (1e-12, or exactly for verdicts).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from kf_service.core.geometry import DeletionTest
from kf_service.core.occlusion import COMMON_SHRINK, MOVED_LEVEL

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]


def nis_gate(nis: FloatArray, gate: float, over_run: IntArray, max_consecutive: int) -> BoolArray:
    """``occlusion.gate_rows`` on arrays: which measurements the spike gate rejects."""
    finite = np.isfinite(nis)
    over: BoolArray = (nis > gate) & finite & (over_run < max_consecutive)
    if int(over.sum()) > (int(finite.sum()) - 1) // 2:
        return np.zeros(nis.shape, dtype=bool)
    return over


class WindowMean:
    """``occlusion.WindowMean`` on arrays: the mean of the last ``window`` frames."""

    def __init__(self, n: int, window: int) -> None:
        self.window = window
        self._values = np.zeros((window, n, 3))
        self._seen = np.zeros((window, n))
        self._sum = np.zeros((n, 3))
        self.count = np.zeros(n)
        self._k = 0

    def push(self, values: FloatArray) -> None:
        slot = self._k % self.window
        seen = np.isfinite(values).all(axis=1)
        clean = np.where(seen[:, None], values, 0.0)
        self._sum += clean - self._values[slot]
        self.count += seen - self._seen[slot]
        self._values[slot] = clean
        self._seen[slot] = seen
        self._k += 1

    def clear(self, rows: BoolArray) -> None:
        self._values[:, rows, :] = 0.0
        self._seen[:, rows] = 0.0
        self._sum[rows] = 0.0
        self.count[rows] = 0.0

    def mean(self) -> FloatArray:
        with np.errstate(invalid="ignore", divide="ignore"):
            mean: FloatArray = self._sum / self.count[:, None]
        return mean


_MEDIAN_VARIANCE = {3: 0.449, 4: 0.298}


class StepTest:
    """``occlusion.StepTest`` on arrays: the window mean of the measurements against the
    filter's prediction from before the window, the common displacement soft-thresholded
    away, abstaining when a second fiducial moved."""

    def __init__(self, n: int, window: int, r_mm2: FloatArray) -> None:
        self.window = window
        self._r = np.asarray(r_mm2, dtype=np.float64)
        self._z = WindowMean(n, window)
        self._past = np.full((window + 1, n, 3, 3), np.nan)  # position, velocity, std
        self._k = 0

    def push(
        self,
        z_mm: FloatArray,
        position_mm: FloatArray,
        velocity_mm_s: FloatArray,
        std_mm: FloatArray,
    ) -> None:
        self._z.push(z_mm)
        self._k += 1
        slot = self._past[self._k % (self.window + 1)]
        slot[:, 0], slot[:, 1], slot[:, 2] = position_mm, velocity_mm_s, std_mm

    def clear(self, rows: BoolArray) -> None:
        self._z.clear(rows)
        self._past[:, rows] = np.nan

    def statistic(self, dt_s: float) -> FloatArray:
        w = self.window
        ref = self._past[(self._k + 1) % (w + 1)]
        count = self._z.count
        d = self._z.mean() - (ref[:, 0] + ref[:, 1] * (dt_s * (w + 1) / 2.0))
        d[count < w // 2] = np.nan
        ok = np.isfinite(d).all(axis=1)
        m = int(ok.sum())
        if m < 3:
            return np.full(d.shape[0], np.nan)
        var = self._r / np.maximum(count, 1.0)[:, None] + ref[:, 2] ** 2
        raw = np.where(ok, np.sum(d**2 / var, axis=1), 0.0)
        if np.sort(raw)[-2] > MOVED_LEVEL:
            return np.full(d.shape[0], np.nan)
        median = np.median(d[ok], axis=0)
        factor = _MEDIAN_VARIANCE.get(m, math.pi / (2.0 * m))
        noise = np.sqrt(factor * var[ok].mean(axis=0))
        common = np.sign(median) * np.maximum(np.abs(median) - COMMON_SHRINK * noise, 0.0)
        stat: FloatArray = np.sum((d - common) ** 2 / var, axis=1)
        return stat


def deletion_statistics(
    test: DeletionTest, residual_array_mm: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """``DeletionTest.statistic_rows`` on arrays, with the implied shift of each row:
    ``dⱼ = rⱼᵀ (I − Hatⱼⱼ)⁺ rⱼ`` (mm²) and ``(I − Hatⱼⱼ)⁺ rⱼ`` (mm), residuals in the
    array frame, (M, 3)."""
    shift = (test.inv_blocks @ residual_array_mm[:, :, None])[:, :, 0]
    d = (residual_array_mm * shift).sum(axis=1)
    return d, shift


def svd_fit(g: FloatArray, p: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, float]:
    """The Kabsch fit by SVD, written out: (R, t, residual, FRE) of ``p ≈ R g + t``."""
    g_mean, p_mean = g.mean(axis=0), p.mean(axis=0)
    u, _, vt = np.linalg.svd((g - g_mean).T @ (p - p_mean))
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(vt.T @ u.T))])
    rotation = vt.T @ d @ u.T
    translation = p_mean - rotation @ g_mean
    residual = p - (g @ rotation.T + translation)
    return rotation, translation, residual, float(np.sqrt((residual**2).sum() / len(g)))


def leave_one_out_residuals(g: FloatArray, p: FloatArray) -> FloatArray:
    """Residual ``pᵢ − (R₋ᵢ gᵢ + t₋ᵢ)`` of each row against the SVD fit of the others,
    (M, 3) mm."""
    out = np.full(p.shape, np.nan)
    for i in range(len(g)):
        others = np.arange(len(g)) != i
        rotation, translation, _, _ = svd_fit(g[others], p[others])
        out[i] = p[i] - (rotation @ g[i] + translation)
    return out
