"""The step a cover put on a moving fiducial, from its own recent measurements.

On a moving array a covered fiducial's step ``b`` can be learnt from the others' pose,
but along the directions the pose magnifies (the normal of a coplanar array, for its
far fiducial: ~14× the others' errors) that takes hundreds of frames. The fiducial's
own track tells it sooner: over a fraction of a second a hand's motion is a smooth
curve, and the cover adds a jump to it. ``step_in_motion`` fits, per axis, a cubic in
time plus a step at an unknown onset to the last frames' measurements, and returns the
step at the onset that explains them best, with its variance: a prior for
``covered.StepEstimate``. Measured on the hand-held streams (``benchmarks/
robustness.py``), its error is 0.07–0.15 mm per axis, about the regression's own
prediction; longer spans lose to the motion's curvature, lower degrees more so.

Units: mm, mm², s; frames are counts.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

#: Degree of the polynomial that stands for the motion over the span.
DEGREE = 3

#: Frames before the onset, at least (the polynomial must be pinned down before it).
MIN_BEFORE = 20

#: Frames after the onset, at least.
MIN_AFTER = 5

#: The step's statistic (χ²-like, 3 dof) below which the span shows no step.
MIN_SCORE = 20.0


def step_in_motion(
    z_mm: FloatArray, times_s: FloatArray, r_mm2: FloatArray
) -> tuple[FloatArray, FloatArray] | None:
    """The step in a fiducial's recent measurements and its variance per axis.

    Args:
        z_mm: its measurements, oldest first, NaN rows where unseen or gated, (T, 3) mm.
        times_s: their times, (T,) s.
        r_mm2: measurement variance per axis, (3,) mm².

    Returns:
        ``(b, var)``, each (3,) (mm, mm²), for the onset (searched over the span, at
        least ``MIN_BEFORE`` seen frames before and ``MIN_AFTER`` after) whose step is
        largest against its own variance; None if the span is too short or that
        statistic stays below ``MIN_SCORE``.
    """
    seen = np.isfinite(z_mm).all(axis=1)
    z, t = z_mm[seen], times_s[seen]
    n = z.shape[0]
    if n < MIN_BEFORE + MIN_AFTER:
        return None
    # Time centred and scaled to the span, so that the cubic's columns are well conditioned.
    tau = (t - t.mean()) / max(float(np.ptp(t)), 1e-9)
    motion = np.column_stack([tau**d for d in range(DEGREE + 1)])
    r = np.asarray(r_mm2, dtype=np.float64)
    best: tuple[float, FloatArray, FloatArray] | None = None
    for onset in range(MIN_BEFORE, n - MIN_AFTER + 1):
        step = (np.arange(n) >= onset).astype(np.float64)
        design = np.column_stack([motion, step])
        normal = np.linalg.inv(design.T @ design)
        coef = normal @ design.T @ z  # (DEGREE + 2, 3)
        b, var = coef[-1], normal[-1, -1] * r
        score = float((b * b / var).sum())
        if best is None or score > best[0]:
            best = (score, b, var)
    if best is None or best[0] < MIN_SCORE:
        return None
    return best[1], best[2]
