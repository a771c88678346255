"""The Kalman equations of the covariance, once: its prediction, the gain, its update.

Every filter of the core is built from these lines: the paper's 9×9 filter
(``textbook.py``) in the general form, with matrices as printed; the bank's own step
(``kalman.py``, a stack of covariance groups) and the fused step's matrix (``fused.py``)
in the form per axis. Why the two forms are the same filter is ``docs/method.md``
("Why the fast bank is exactly this filter"): with ``A``, ``Q`` and ``P0`` block-diagonal
per axis and ``R`` diagonal, the 9×9 filter is three 3-state filters, each measuring
its position only (``H = [1, 0, 0]``), so that ``S`` is a number and no matrix is
inverted. ``tests/unit/test_kalman.py`` holds the bank to the general form.

The state's own equations (``x⁻ = A x``, ``x = x⁻ + K y``) stay beside the state they
move: a row-major buffer in the bank, a column vector in the textbook filter.

Shapes: ``k`` states, ``m`` measured; the per-axis functions take any stack ``(..., 3,
3)`` of per-axis blocks. Units: mm, mm/s, mm/s² and their squares.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


def predict_covariance(p: FloatArray, a: FloatArray, q: FloatArray) -> FloatArray:
    """``P⁻ = A P Aᵀ + Q`` for ``p`` (..., k, k), ``a`` and ``q`` (k, k)."""
    p_prior: FloatArray = a @ p @ a.T + q
    return p_prior


class Gain(NamedTuple):
    """The update of a prior covariance by one measurement (the general form).

    Attributes:
        s: the innovation covariance ``S``, (m, m).
        s_inv: its inverse, (m, m).
        k: the gain ``K``, (k, m).
        p: the posterior covariance, (k, k).
    """

    s: FloatArray
    s_inv: FloatArray
    k: FloatArray
    p: FloatArray


def update(p_prior: FloatArray, h: FloatArray, r: FloatArray) -> Gain:
    """The gain and posterior of ``p_prior`` (k, k) measured by ``h`` (m, k) with noise
    ``r`` (m, m), as the paper prints them."""
    # S = H P⁻ Hᵀ + R
    s = h @ p_prior @ h.T + r
    s_inv = np.linalg.inv(s)
    # K = P⁻ Hᵀ (H P⁻ Hᵀ + R)⁻¹
    k = p_prior @ h.T @ s_inv
    # P = (I − K H) P⁻
    p = (np.eye(p_prior.shape[0]) - k @ h) @ p_prior
    return Gain(s, s_inv, k, p)


class AxisGain(NamedTuple):
    """The update of per-axis prior covariances by each axis's position.

    Attributes:
        s_mm2: the innovation variance ``S`` per axis, (..., 3), mm².
        k: the gain ``K`` per axis, (..., 3, 3): ... × axis × ``[p, v, a]``.
        p: the posterior covariance per axis, (..., 3, 3, 3).
    """

    s_mm2: FloatArray
    k: FloatArray
    p: FloatArray


def update_per_axis(p_prior: FloatArray, r_mm2: FloatArray) -> AxisGain:
    """``update`` with ``H = [1, 0, 0]`` per axis: ``p_prior`` (..., 3, 3, 3) per axis,
    ``r_mm2`` (3,) the measurement variance of each axis's position."""
    # S = H P⁻ Hᵀ + R   (a number per axis: H picks the position)
    s = p_prior[..., 0, 0] + r_mm2
    # K = P⁻ Hᵀ S⁻¹    (a 3-vector per axis)
    k = p_prior[..., :, 0] / s[..., None]
    # P = (I − K H) P⁻ = P⁻ − K (H P⁻): a rank-one downdate, symmetric by construction
    # (with the optimal gain it equals the Joseph form, which guards against a gain that
    # is not optimal; this one is).
    p = p_prior - k[..., :, None] * p_prior[..., None, 0, :]
    return AxisGain(s, k, p)


def _row_dot_einsum(a: FloatArray, b: FloatArray) -> FloatArray:
    out: FloatArray = np.einsum("ij,ij->i", a, b)
    return out


#: ``NIS = yᵀ S⁻¹ y`` per fiducial, from ``y`` and ``S⁻¹ y`` (N, 3) each (``S`` diagonal
#: across axes): a row-wise dot product. numpy >= 2 does it in one ufunc call (about half
#: the cost of ``(a * b).sum(1)`` at small N); einsum on older numpy.
nis_of: Callable[[FloatArray, FloatArray], FloatArray] = getattr(np, "vecdot", _row_dot_einsum)
