"""Estimates of a covered fiducial that do not inherit the pose's lever-arm error.

Reconstructing a fiducial from the rigid fit of the others magnifies their errors by its
lever arm: on the paper's coplanar array, fiducial 1 rebuilt from the thin triangle 2-3-4
carries ~14× their error along the normal (``reconstruction_gain``; ``docs/robustness.md``).
A covered fiducial is still *seen*, shifted by a constant step ``b``, and before the
cover its own filter knew where it was. Two estimates use that:

* ``StillAnchor`` (still array): the fiducial's own filtered position from before the
  cover (its filter had averaged hundreds of frames), carried along by the array's
  *common* displacement since then (the mean displacement of the trusted fiducials, which
  averages their errors instead of magnifying them). Rotation is neglected, which is what
  "still" buys. Its measurement's residual against the anchor is ≈ ``b`` while covered
  and ≈ 0 once the cover is off: a clearing test without the lever-arm error.
* ``StepEstimate`` (any motion): ``b`` accumulated over the cover, each frame's
  observation weighted by its covariance (a measurement against the anchor, or the
  fiducial's own filtered position against the pose's reconstruction, whose covariance
  is large only along the directions the pose magnifies). The fiducial is then its own
  filtered (shifted) position minus ``b``, fused with the reconstruction.

Units: mm and mm²; frames are counts.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: Frames of history kept: more than the worst detection delay measured (52 frames for
#: a 0.3 mm step, ``benchmarks/robustness.py``), so the reference predates the onset.
HISTORY_FRAMES = 80


class Anchor(NamedTuple):
    """One fiducial's reference.

    Attributes:
        position_mm: its filtered position at the reference frame, (3,).
        others_mm: the carrying fiducials' filtered positions at that frame, NaN for
            the rest, (N, 3).
    """

    position_mm: FloatArray
    others_mm: FloatArray


class StillAnchor:
    """History and per-fiducial anchors of one still array.

    Args:
        n: fiducials (rows).
        history: frames of history kept.
    """

    def __init__(self, n: int, history: int = HISTORY_FRAMES) -> None:
        self.n = n
        self.history = history
        self._p = np.full((history, n, 3), np.nan)
        self._k = 0
        self.anchors: dict[int, Anchor] = {}

    def push(self, position_mm: FloatArray) -> None:
        """This frame's filtered positions, (N, 3) mm, NaN rows without an estimate."""
        self._p[self._k % self.history] = position_mm
        self._k += 1

    def _ordered(self) -> FloatArray:
        """The history of filtered positions, oldest first, (H', N, 3)."""
        h = min(self._k, self.history)
        return self._p[np.arange(self._k - h, self._k) % self.history]

    def start(self, row: int, others: BoolArray) -> bool:
        """Anchor ``row`` to the oldest frame in the history; True if it could be.

        ``others`` (N,) are the fiducials whose displacement will carry the anchor; at
        least one of them, and ``row``, need a filtered position at that frame.
        """
        p = self._ordered()
        carriers = np.asarray(np.isfinite(p[:, others]).all(axis=2))
        usable = np.isfinite(p[:, row]).all(axis=1) & carriers.any(axis=1)
        if not usable.any():
            return False
        ref = int(np.flatnonzero(usable)[0])
        others_p = np.where(others[:, None], p[ref], np.nan)
        self.anchors[row] = Anchor(p[ref, row].copy(), others_p)
        return True

    def stop(self, row: int) -> None:
        """Forget ``row``'s anchor."""
        self.anchors.pop(row, None)

    def stop_all(self) -> None:
        """Forget every anchor (the array started moving)."""
        self.anchors.clear()

    def estimate(self, row: int, position_mm: FloatArray, others: BoolArray) -> FloatArray | None:
        """``row``'s position now, (3,) mm, from its anchor and the common displacement of
        ``others`` (N,) (their filtered positions in ``position_mm``, (N, 3)); None if
        ``row`` has no anchor or none of ``others`` was filtered at its reference."""
        anchor = self.anchors.get(row)
        if anchor is None:
            return None
        rows = others & np.isfinite(anchor.others_mm).all(axis=1)
        if not rows.any():
            return None
        shift: FloatArray = (position_mm[rows] - anchor.others_mm[rows]).mean(axis=0)
        placed: FloatArray = anchor.position_mm + shift
        return placed


def reconstruction_gain(geometry_mm: FloatArray, others: BoolArray, row: int) -> FloatArray:
    """How the others' errors reach ``row``'s reconstruction from their rigid fit, (3, 3).

    Linearised, the fit of the ``others`` rows (N,) of ``geometry_mm`` (N, 3) mm moves
    ``row`` by ``J·δp`` for errors ``δp`` of the others' positions; with independent
    errors of variance ``σ²`` per axis, ``row``'s reconstruction has covariance
    ``σ²·J·Jᵀ``, returned here for ``σ = 1`` in the array frame. Its trace is the
    squared lever-arm magnification (≈ 200 for fiducial 1 of the paper's array).
    """
    g = geometry_mm[others]
    centre = g.mean(axis=0)
    design = np.zeros((3 * g.shape[0], 6))
    for k, (gx, gy, gz) in enumerate((g - centre).tolist()):
        # A small rigid motion moves point k by τ + ω × g_k.
        design[3 * k : 3 * k + 3, :3] = np.eye(3)
        design[3 * k : 3 * k + 3, 3:] = [[0.0, gz, -gy], [-gz, 0.0, gx], [gy, -gx, 0.0]]
    x, y, z = (geometry_mm[row] - centre).tolist()
    at_row = np.hstack([np.eye(3), [[0.0, z, -y], [-z, 0.0, x], [y, -x, 0.0]]])
    jac = at_row @ np.linalg.pinv(design)
    gain: FloatArray = jac @ jac.T
    return gain


class StepEstimate:
    """Information-weighted mean of observations of one fiducial's step ``b``, (3,) mm."""

    def __init__(self) -> None:
        self._info = np.zeros((3, 3))
        self._sum = np.zeros(3)

    def add(self, observed_mm: FloatArray, cov_mm2: FloatArray) -> None:
        """One observation of ``b``, (3,) mm, with its covariance, (3, 3) mm²."""
        weight = np.linalg.inv(cov_mm2)
        self._info += weight
        self._sum += weight @ observed_mm

    def value(self) -> tuple[FloatArray, FloatArray] | None:
        """``b`` (3,) mm and its covariance (3, 3) mm², or None before any observation."""
        if not self._info.any():
            return None
        cov: FloatArray = np.asarray(np.linalg.inv(self._info), dtype=np.float64)
        step: FloatArray = cov @ self._sum
        return step, cov


def fuse(a_mm: FloatArray, a_cov: FloatArray, b_mm: FloatArray, b_cov: FloatArray) -> FloatArray:
    """Inverse-covariance fusion of two independent estimates, (3,) mm with (3, 3) mm²."""
    fused: FloatArray = a_mm + a_cov @ np.linalg.solve(a_cov + b_cov, b_mm - a_mm)
    return fused
