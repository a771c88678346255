"""A fiducial seen again after a gap: vouched for by the others, started with their motion.

While a fiducial is not seen its filter coasts, and after more than a few frames of a
fast array its prediction says little: at 0.5 m/s a constant-acceleration prediction
can be 200 mm away after 15 frames. Judging its return against that prediction (the
spike gate) rejects the true measurement. ``ArrayTracker`` asks this module instead:

* ``Vouch``: with the array's geometry, the rigid fit of the *other* fiducials seen on
  this frame places the returning one at ``R·g + t``; its measurement is consistent
  with that placement (χ², 3 dof, below ``level``) or not, with the placement's own
  uncertainty (the lever-arm gain of ``covered.reconstruction_gain``) added to the
  measurement's. It vouches when the measurement agrees and the coasted prediction
  does not: the return is taken at once, its filter restarted at the measurement and
  trusted. It refutes when the measurement disagrees: a spike, rejected as the gate
  would. It cannot tell without geometry, with fewer than three others seen, or when
  the placement is too uncertain to refute the prediction either; then a return is
  taken (its coasted prediction alone cannot call it a spike), a spike is not.
* ``rigid_rate``: the velocity (or acceleration) of a point of a rigid body from the
  other points' filtered ones, ``v(p) = u + ω × (p − c)`` fitted by least squares; a
  restarted filter begins with it instead of ``v = a = 0``.

Units: mm, mm/s, mm/s², mm²; χ² dimensionless.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from .covered import reconstruction_gain
from .geometry import RigidFitter

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: χ² (3 dof) of the jump from the prediction to the measurement, in the placement's
#: covariance, above which the geometry tells the two apart (exceeded by chance with
#: probability 1.1·10⁻³): lower than the gate's level, since the gate has already found
#: the prediction and the measurement far apart in the filter's own covariance.
DISTINCT_LEVEL = 16.0
#: How much nearer (in χ²) the placement must be to the measurement than the prediction
#: for the geometry to vouch: a genuine return sits at its placement (χ² ~ 3) and far from
#: a stale prediction; a spike along a direction the fit hardly sees is near neither.
NEARER = 4.0


class Vouch:
    """Whether the other fiducials' rigid fit agrees with a returning one's measurement.

    Args:
        geometry_mm: the array's fiducials in its own frame, rows in the tracker's
            order, (N, 3) mm.
        r_mm2: measurement variance per axis, (3,) mm².
        level: largest χ² (3 dof) of the measurement against its placement that
            counts as agreement.
        fitter: a ``RigidFitter`` of the same geometry to share (its subsets cached).
    """

    def __init__(
        self,
        geometry_mm: FloatArray,
        r_mm2: FloatArray,
        level: float,
        fitter: RigidFitter | None = None,
    ) -> None:
        self.geometry_mm = geometry_mm
        self.level = level
        self._r = np.diag(np.asarray(r_mm2, dtype=np.float64))
        self._r_mean = float(np.mean(r_mm2))
        self._fitter = fitter if fitter is not None else RigidFitter(geometry_mm)
        self._gains: dict[tuple[bytes, int], FloatArray] = {}

    def judge(
        self,
        z_mm: FloatArray,
        row: int,
        others: BoolArray,
        predicted_mm: FloatArray | None = None,
    ) -> bool | None:
        """Whether the rigid fit of ``z_mm[others]`` vouches for ``z_mm[row]``.

        ``z_mm`` (N, 3) mm, ``others`` (N,) the seen rows to fit (not ``row``),
        ``predicted_mm`` (3,) the filter's prediction for ``row`` if it has one.

        True: the measurement agrees with its placement, and the placement is precise
        enough to tell it from the prediction (their difference above
        ``DISTINCT_LEVEL`` and ``NEARER`` times the measurement's own χ²): the
        prediction is what is wrong. False: the measurement disagrees (a spike). None:
        cannot tell: fewer than three others (or collinear ones), or the placement is
        too uncertain to tell the two apart (a direction the others' lever arm
        magnifies, like the normal of a coplanar array at its far fiducial).
        """
        fit = self._fitter.fit(z_mm, others)
        if fit is None:
            return None
        rotation = fit.rotation
        placed = rotation @ self.geometry_mm[row] + fit.translation_mm
        # Cov = R + r̄·Rot·K·Rotᵀ: the measurement's noise and the placement's, the others'
        # noise carried over by the lever arm (K in the array frame).
        cov = self._r + self._r_mean * (rotation @ self._gain(others, row) @ rotation.T)
        inverse = np.linalg.inv(cov)
        residual = z_mm[row] - placed
        off = float(residual @ inverse @ residual)
        if off > self.level:
            return False
        if predicted_mm is None:
            return True
        # The jump from the prediction, against the placement's uncertainty: whether the
        # geometry tells the measurement from the prediction at all, and puts it much
        # nearer the measurement (a spike the fit barely sees is as near to both).
        jump = z_mm[row] - predicted_mm
        apart = float(jump @ inverse @ jump)
        return True if apart > DISTINCT_LEVEL and apart > NEARER * off else None

    def _gain(self, others: BoolArray, row: int) -> FloatArray:
        key = (others.tobytes(), row)
        gain = self._gains.get(key)
        if gain is None:
            gain = self._gains[key] = reconstruction_gain(self.geometry_mm, others, row)
        return gain


def rigid_rate(points_mm: FloatArray, rates: FloatArray, at_mm: FloatArray) -> FloatArray:
    """The rate (velocity or acceleration) at ``at_mm`` (3,) of the rigid motion that best
    explains ``rates`` (M, 3) at ``points_mm`` (M, 3), M ≥ 1.

    Fits ``rate(p) = u + ω × (p − c)`` (``c`` the points' centre) by least squares, the
    minimum-norm ``ω`` where it is not determined (two points: the turn about their
    line). For accelerations this is the rigid form without the centripetal term, a
    first guess that the restarted filter corrects within frames.
    """
    m = points_mm.shape[0]
    if m == 1:
        one: FloatArray = rates[0].copy()
        return one
    centre = points_mm.mean(axis=0)
    design = np.zeros((3 * m, 6))
    for k, (dx, dy, dz) in enumerate((points_mm - centre).tolist()):
        # ω × d = −d × ω = −[d]× ω
        design[3 * k : 3 * k + 3, :3] = np.eye(3)
        design[3 * k : 3 * k + 3, 3:] = [[0.0, dz, -dy], [-dz, 0.0, dx], [dy, -dx, 0.0]]
    solution = np.linalg.lstsq(design, rates.reshape(-1), rcond=None)[0]
    u, omega = solution[:3], solution[3:]
    out: FloatArray = np.asarray(u + np.cross(omega, at_mm - centre), dtype=np.float64)
    return out
