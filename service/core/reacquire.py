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
* ``review``: the gate's verdict on one frame, reviewed with ``Vouch`` where a gap or
  the geometry has a say (the rules are in its docstring; ``ArrayTracker`` applies it).
* ``rigid_rate``: the velocity (or acceleration) of a point of a rigid body from the
  other points' filtered ones, ``v(p) = u + ω × (p − c)`` fitted by least squares; a
  restarted filter begins with it instead of ``v = a = 0``.

Units: mm, mm/s, mm/s², mm²; χ² dimensionless.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from .adaptive import MotionAdaptiveFilter
from .covered import reconstruction_gain
from .geometry import RigidFitter, rigid_motion_design
from .kalman import StepResult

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
        placed = fit.place(self.geometry_mm[row])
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


def rigid_seeds(
    position_mm: FloatArray,
    velocity_mm_s: FloatArray,
    accel_mm_s2: FloatArray,
    others: BoolArray,
    started: BoolArray,
) -> tuple[NDArray[np.intp], FloatArray, FloatArray]:
    """The velocity and acceleration of each ``started`` fiducial from the ``others``.

    All arrays are one bank's rows: positions, velocities, accelerations (N, 3) and the
    masks (N,); ``others`` must hold at least one row. Returns the started rows (M,)
    and their rigid velocities and accelerations (M, 3) at their positions.
    """
    points = position_mm[others]
    velocities, accels = velocity_mm_s[others], accel_mm_s2[others]
    rows = np.flatnonzero(started)
    v = np.array([rigid_rate(points, velocities, position_mm[r]) for r in rows])
    a = np.array([rigid_rate(points, accels, position_mm[r]) for r in rows])
    return rows, v, a


def seed_started(adaptive: MotionAdaptiveFilter, result: StepResult) -> StepResult:
    """Filters that started on this frame take the rigid motion of the others.

    The others are the output bank's fiducials that took a measurement on this frame
    (``result``, the motion-adaptive filter's step); their posterior velocities and
    accelerations, fitted as a rigid motion, give the velocity and acceleration at the
    started fiducial's measurement. With no such other fiducial a filter starts at
    rest, as the paper's does. Only the moving banks are seeded
    (``MotionAdaptiveFilter.seed``); the result's velocities follow where they are the
    output.
    """
    others = result.updated
    if not others.any():
        return result
    x = adaptive.output_bank.x
    rows, v, a = rigid_seeds(
        result.position_mm, result.velocity_mm_s, x[:, :, 2], others, result.initialised
    )
    adaptive.seed(rows, v, a)
    if not adaptive.moving:
        return result  # the output is the still bank, which is not seeded
    velocity = result.velocity_mm_s.copy()
    velocity[rows] = v
    return result._replace(velocity_mm_s=velocity)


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
    design = rigid_motion_design(points_mm - centre)
    solution = np.linalg.lstsq(design, rates.reshape(-1), rcond=None)[0]
    u, omega = solution[:3], solution[3:]
    out: FloatArray = np.asarray(u + np.cross(omega, at_mm - centre), dtype=np.float64)
    return out


class Review(NamedTuple):
    """The gate's verdict after ``review``, per fiducial.

    Attributes:
        rejected: the measurement is not used this frame, (N,).
        restart: the filters restart at this frame's measurement, (N,).
        trusted: rows the geometry vouched for: trusted at once after their (re)start.
    """

    rejected: list[bool]
    restart: list[bool]
    trusted: list[int]


class FrameGate(NamedTuple):
    """What ``review`` needs of one frame, per fiducial (lists of N).

    Attributes:
        rejected: the spike gate's own verdict (``occlusion.gate_rows``).
        returning: seen again, not seen since the filter last took a measurement.
        live: the output bank holds a filter.
        missed: the measurement is beyond the gate from the filter's prediction.
        stale: the gap outlasted the frames a coasted prediction is trusted for, on a
            moving array.
        spike_allowed: the gate may still reject it (under ``max_consecutive``).
        fast: the fast model is the output (then only the geometry calls a spike).
    """

    rejected: list[bool]
    returning: list[bool]
    live: list[bool]
    missed: list[bool]
    stale: list[bool]
    spike_allowed: list[bool]
    fast: bool


def review(frame: FrameGate, vouched: Callable[[int, bool], bool | None]) -> Review:
    """The gate's verdict, reviewed where the geometry or a gap has a say.

    ``vouched(row, against_prediction)`` is ``Vouch.judge`` for that row, with or
    without the filter's prediction (None: no geometry, or it cannot tell).

    * A fiducial seen on the last frame that the gate rejects is kept when the geometry
      vouches for it (the array turning faster than its filter, not a spike), and,
      while the fast model is the output, whenever the geometry cannot tell.
    * A returning fiducial whose filter was dropped (by the pipeline's ``lost``)
      restarts anyway; it is trusted at once if its measurement agrees with the fit.
    * A returning fiducial whose live filter's prediction misses, or is stale, restarts
      at its measurement, trusted at once when the geometry vouches for it; when the
      geometry refutes a miss it is rejected as a spike, for as long as the gate may
      reject one (a lasting disagreement, a covered fiducial coming back, is then
      taken, untrusted, for the occlusion tests). Otherwise an ordinary update.
    """
    rejected = list(frame.rejected)
    restart = [False] * len(rejected)
    trusted: list[int] = []
    for row, returning in enumerate(frame.returning):
        if not returning:
            if rejected[row]:
                verdict = vouched(row, True)
                if verdict or (verdict is None and frame.fast):
                    rejected[row] = False
            continue
        if not frame.live[row]:
            if vouched(row, False) is True:
                trusted.append(row)
            continue
        missed = frame.missed[row]
        if not missed and not frame.stale[row]:
            continue  # its coasted prediction holds: an ordinary update
        # A miss is for the geometry to confirm; a stale prediction that happens to be
        # near is not, so only the measurement's agreement is asked then.
        verdict = vouched(row, missed)
        if verdict is False and missed and frame.spike_allowed[row]:
            rejected[row] = True
            continue
        rejected[row] = False
        restart[row] = True
        if verdict:
            trusted.append(row)
    return Review(rejected, restart, trusted)
