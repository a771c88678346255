"""Estimates of a covered fiducial that do not inherit the pose's lever-arm error.

Reconstructing a fiducial from the rigid fit of the others magnifies their errors by its
lever arm: on the paper's coplanar array, fiducial 1 rebuilt from the thin triangle 2-3-4
carries ~14× their error along the normal (``reconstruction_gain``; ``docs/robustness.md``).
A covered fiducial is still *seen*, shifted by a constant step ``b``, and before the
cover its own filter knew where it was. Two estimates use that:

* ``StillAnchor`` (still array): the fiducial's position from before the cover (the
  mean of its measurements before the onset, found as a change point, fused with its
  filter's state), carried along by the array's *common* displacement since then (the
  mean displacement of the trusted fiducials, which averages their errors instead of
  magnifying them). A slow turn of the array moves it against that mean; its own
  shifted measurements show that as a trend of their residual (``b`` is constant), so a
  ridge regression of the residual learns the drift. The residual against the anchor is
  ≈ ``b`` while covered and ≈ 0 once the cover is off: a clearing test without the
  lever-arm error.
* ``StepEstimate`` (any motion): ``b`` accumulated over the cover, each frame's
  observation weighted by its covariance (a measurement against the anchor, or the
  fiducial's own filtered position against the pose's reconstruction, whose covariance
  is large only along the directions the pose magnifies). The fiducial is then its own
  filtered (shifted) position minus ``b``, fused with the reconstruction.

Units: mm and mm²; frames are counts.
"""

from __future__ import annotations

import math
from collections import deque
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from .geometry import rigid_motion_design

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: Frames of history kept: more than the worst detection delay measured (52 frames for
#: a 0.3 mm step, ``benchmarks/robustness.py``), so that the span can predate the onset.
HISTORY_FRAMES = 80


#: Frames on each side of the change point, at least: a mean of fewer is too noisy.
MIN_SEGMENT_FRAMES = 5

#: Prior standard deviation of the drift, mm/s: a ridge that keeps a short cover's
#: noisy slope near zero (a still array) while a long one measures a slow turn.
DRIFT_PRIOR_MM_S = 0.2

#: The change point's statistic (χ²-like, 3 dof, maximised over the splits) below which
#: no step is seen in the history: the cover began before it and no anchor is set.
MIN_STEP_SCORE = 20.0


class Anchor(NamedTuple):
    """One fiducial's reference, taken at the last frame before the cover's onset.

    Attributes:
        position_mm: its position at the reference frame, (3,).
        others_mm: the carrying fiducials' filtered positions at that frame, NaN for
            the rest, (N, 3).
        carriers: the rows of ``others_mm`` that hold a position, (N,).
        step_mm: the step its measurements took at the onset, (3,).
        step_var_mm2: that step's variance per axis, (3,).
        time_s: the reference frame's time on the anchor's clock, s.
        drift: the regression of its drift (updated in place).
    """

    position_mm: FloatArray
    others_mm: FloatArray
    carriers: BoolArray
    step_mm: FloatArray
    step_var_mm2: FloatArray
    time_s: float
    drift: DriftFit


class DriftFit:
    """Ridge regression ``r = b + d·τ`` per axis of a covered fiducial's residuals.

    ``r`` (mm) is its measurement against the anchor carried by the common displacement,
    ``τ`` (s) the time since the reference; the step ``b`` is constant, so the slope ``d``
    (mm/s) is how the fiducial drifts against the others' mean. Each residual waits
    ``lag_frames`` before it joins the fit, so that the clearing window never tests against
    a drift fitted to its own frames. Plain floats: three axes, a few sums.

    Args:
        r_mm2: measurement variance per axis, (3,) mm² (scales the ridge).
        lag_frames: frames a residual waits: the clearing window's length
            (``GeometrySettings.clear_window``).
    """

    def __init__(self, r_mm2: FloatArray, lag_frames: int) -> None:
        self._lag_frames = lag_frames
        self._ridge = [float(v) / DRIFT_PRIOR_MM_S**2 for v in r_mm2]
        self._n = self._st = self._stt = 0.0
        self._sr = [0.0, 0.0, 0.0]
        self._str = [0.0, 0.0, 0.0]
        self._pending: deque[tuple[float, list[float]]] = deque()

    def add(self, tau_s: float, residual_mm: list[float]) -> None:
        """Queue one residual (3 floats, mm) at ``tau_s``; the oldest beyond the lag joins."""
        self._pending.append((tau_s, residual_mm))
        if len(self._pending) > self._lag_frames:
            t, r = self._pending.popleft()
            self._n += 1.0
            self._st += t
            self._stt += t * t
            for axis in range(3):
                self._sr[axis] += r[axis]
                self._str[axis] += t * r[axis]

    def slope(self) -> list[float]:
        """The drift per axis, mm/s: min Σ(r − b − dτ)²/R + d²/σ_d², by its normal equations."""
        n, st = self._n, self._st
        out = []
        for axis in range(3):
            det = n * (self._stt + self._ridge[axis]) - st * st
            out.append((n * self._str[axis] - st * self._sr[axis]) / det if det > 0.0 else 0.0)
        return out


class StillAnchor:
    """History and per-fiducial anchors of one still array.

    Args:
        n: fiducials (rows).
        r_mm2: measurement variance per axis, (3,) mm².
        lag_frames: frames a covered residual waits before its drift regression
            takes it (``DriftFit``).
        history: frames of history kept.
    """

    def __init__(
        self, n: int, r_mm2: FloatArray, lag_frames: int, history: int = HISTORY_FRAMES
    ) -> None:
        self.n = n
        self.history = history
        self._lag_frames = lag_frames
        self._r = np.asarray(r_mm2, dtype=np.float64)
        # Per frame: measurement, filtered position, its 1-σ and the filtered velocity,
        # each (N, 3); and the frame's time, s (the sum of the frame intervals).
        self._frames = np.full((history, 4, n, 3), np.nan)
        self._times = np.zeros(history)
        self._now_s = 0.0
        self._k = 0
        self.anchors: dict[int, Anchor] = {}

    def push(
        self,
        z_mm: FloatArray,
        position_mm: FloatArray,
        std_mm: FloatArray,
        velocity_mm_s: FloatArray,
        dt_s: float,
    ) -> None:
        """This frame's measurements (after the spike gate), filtered positions, their 1-σ
        and velocities, each (N, 3) (mm, mm/s), NaN rows where there is none; ``dt_s`` is
        the time since the previous frame, s."""
        slot = self._k % self.history
        frame = self._frames[slot]
        frame[0] = z_mm
        frame[1] = position_mm
        frame[2] = std_mm
        frame[3] = velocity_mm_s
        self._now_s += dt_s
        self._times[slot] = self._now_s
        self._k += 1

    def recent(self, row: int) -> tuple[FloatArray, FloatArray]:
        """``row``'s measurements over the history kept, oldest first, (T, 3) mm (NaN
        where unseen or gated), and their times, (T,) s."""
        h = min(self._k, self.history)
        order = np.arange(self._k - h, self._k) % self.history
        return self._frames[order, 0, row], self._times[order]

    def start(self, row: int, others: BoolArray, frames: int) -> bool:
        """Anchor ``row`` within the last ``frames`` frames of history; True if it could be.

        ``others`` (N,) are the fiducials whose displacement carries the anchor (those
        filtered over the whole span are used). Each measurement of ``row`` is carried
        back to the span's first frame by their mean displacement since; the onset of the
        cover is the change point of that series (two segments of unknown means, the
        split maximising ``n₁n₂/n · |mean₁ − mean₂|²`` whitened by R). The reference is
        the last frame before it: ``row``'s filter there (the longest-converged state the
        step has not touched) is fused per axis with the mean of its earlier measurements
        carried to that frame, and its velocity relative to the carriers' is kept (a slow
        turn of the array moves it against their mean). No anchor when the span is too
        short or shows no step: the cover may predate it.
        """
        h = min(self._k, self.history, frames)
        if h < 2 * MIN_SEGMENT_FRAMES:
            return False
        order = np.arange(self._k - h, self._k) % self.history
        span, times = self._frames[order], self._times[order]
        z, p, std = span[:, 0], span[:, 1], span[:, 2]
        carriers = others & np.isfinite(p).all(axis=(0, 2))
        if not carriers.any():
            return False
        common = p[:, carriers].mean(axis=1)
        seen = np.flatnonzero(
            np.isfinite(z[:, row]).all(axis=1) & np.isfinite(p[:, row]).all(axis=1)
        )
        n = seen.shape[0]
        if n < 2 * MIN_SEGMENT_FRAMES:
            return False
        carried = z[seen, row] - (common[seen] - common[0])
        before = np.cumsum(carried, axis=0)
        split = np.arange(MIN_SEGMENT_FRAMES, n - MIN_SEGMENT_FRAMES + 1)
        mean_pre = before[split - 1] / split[:, None]
        mean_post = (before[-1] - before[split - 1]) / (n - split)[:, None]
        score = (split * (n - split) / n) * (((mean_pre - mean_post) ** 2) / self._r).sum(axis=1)
        best = int(np.argmax(score))
        if score[best] < MIN_STEP_SCORE:
            return False
        onset = int(split[best])
        ref = int(seen[onset - 1])
        # Every measurement carried to the reference frame by the common displacement.
        to_ref = z[seen, row] - (common[seen] - common[ref])
        pre, post = to_ref[:onset].mean(axis=0), to_ref[onset:].mean(axis=0)
        var_pre = self._r / onset
        var_ref = np.maximum(std[ref, row] ** 2, 1e-12)  # no division by a zero σ
        position = (pre / var_pre + p[ref, row] / var_ref) / (1 / var_pre + 1 / var_ref)
        var_position = 1.0 / (1 / var_pre + 1 / var_ref)
        anchor = Anchor(
            position,
            np.where(carriers[:, None], p[ref], np.nan),
            carriers,
            post - position,
            self._r / (n - onset) + var_position,
            float(times[ref]),
            DriftFit(self._r, self._lag_frames),
        )
        # The covered frames already seen start the drift regression.
        for k, carried_k in zip(
            seen[onset:].tolist(), (to_ref[onset:] - position).tolist(), strict=True
        ):
            anchor.drift.add(float(times[k]) - anchor.time_s, carried_k)
        self.anchors[row] = anchor
        return True

    def stop(self, row: int) -> None:
        """Forget ``row``'s anchor."""
        self.anchors.pop(row, None)

    def stop_all(self) -> None:
        """Forget every anchor (the array started moving)."""
        self.anchors.clear()

    def estimate(
        self,
        row: int,
        position_mm: FloatArray,
        others: BoolArray,
        z_row_mm: FloatArray | None = None,
    ) -> FloatArray | None:
        """``row``'s position at the last frame pushed, (3,) mm; None if ``row`` has no
        anchor or none of ``others`` (N,) was filtered at its reference.

        The anchor is carried by the common displacement of ``others`` since the
        reference (their filtered positions in ``position_mm``, (N, 3)) plus ``row``'s own
        drift: a slow turn of the array moves it against their mean, which its shifted
        measurements show as a trend of their residual (the step is constant). That
        trend is a ridge regression over the residuals of the covered frames; the
        measurement ``z_row_mm`` (3,) mm, when given and finite, joins it
        ``lag_frames`` later.
        """
        anchor = self.anchors.get(row)
        if anchor is None:
            return None
        rows = others & anchor.carriers
        count = int(rows.sum())
        if count == 0:
            return None
        shift: FloatArray = (position_mm[rows] - anchor.others_mm[rows]).sum(axis=0) / count
        carried = anchor.position_mm + shift
        tau = self._now_s - anchor.time_s
        if z_row_mm is not None:
            residual: list[float] = (z_row_mm - carried).tolist()
            if all(math.isfinite(value) for value in residual):
                anchor.drift.add(tau, residual)
        slope = anchor.drift.slope()
        placed: FloatArray = carried + np.array(slope) * tau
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
    # A small rigid motion moves point k by τ + ω × g_k, and ``row`` likewise.
    at_row = rigid_motion_design((geometry_mm[row] - centre)[None])
    jac = at_row @ np.linalg.pinv(rigid_motion_design(g - centre))
    gain: FloatArray = jac @ jac.T
    return gain


class StepEstimate:
    """Information-weighted mean of observations of one fiducial's step ``b``, (3,) mm."""

    def __init__(self) -> None:
        self._info = np.zeros((3, 3))
        self._sum = np.zeros(3)

    def add(self, observed_mm: FloatArray, weight_mm2: FloatArray) -> None:
        """One observation of ``b``, (3,) mm, with its information (inverse covariance),
        (3, 3) 1/mm²: callers that reuse one covariance invert it once."""
        weight = weight_mm2
        self._info += weight
        self._sum += weight @ observed_mm

    def value(self) -> tuple[FloatArray, FloatArray] | None:
        """``b`` (3,) mm and its covariance (3, 3) mm², or None before any observation."""
        if not self._info.any():
            return None
        cov = inv3(self._info)
        step: FloatArray = cov @ self._sum
        return step, cov


def fuse(a_mm: FloatArray, a_cov: FloatArray, b_mm: FloatArray, b_cov: FloatArray) -> FloatArray:
    """Inverse-covariance fusion of two independent estimates, (3,) mm with (3, 3) mm²."""
    fused: FloatArray = a_mm + a_cov @ (inv3(a_cov + b_cov) @ (b_mm - a_mm))
    return fused


def inv3(m: FloatArray) -> FloatArray:
    """Inverse of an invertible 3×3 matrix by its adjugate.

    On plain floats: for one 3×3 matrix LAPACK's call overhead is several times the
    arithmetic, and this runs a few times per frame while a fiducial is covered.
    """
    (a, b, c), (d, e, f), (g, h, i) = m.tolist()
    co_a, co_b, co_c = e * i - f * h, f * g - d * i, d * h - e * g
    scale = 1.0 / (a * co_a + b * co_b + c * co_c)
    return np.array(
        [
            [co_a * scale, (c * h - b * i) * scale, (b * f - c * e) * scale],
            [co_b * scale, (a * i - c * g) * scale, (c * d - a * f) * scale],
            [co_c * scale, (b * g - a * h) * scale, (a * e - b * d) * scale],
        ]
    )
