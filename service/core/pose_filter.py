"""A constant-acceleration Kalman filter on an array's rigid pose, fed by its fiducials.

The per-fiducial filters (``kalman.FilterBank``) give the array twelve degrees of
freedom where a rigid one has six: each smooths its own noise alone, and a lag common
to the array (a reach followed late) stays in every one of them. ``PoseFilter`` tracks
the pose itself, with the paper's constant-acceleration model on each of its six
degrees of freedom (``pose_geometry``: the centroid along x, y, z and the rotation
about the geometry's principal axes), measured on every frame by the raw positions of
the fiducials it is given: four fiducials measure six numbers twice over.

**Per degree of freedom.** Each has a state ``[p, v, a]`` (mm or rad, per s, per s²),
the transition ``A₁`` of the paper's filter and the noise ``s_d·Q₁(Δt)``
(``RigidNoise``), and takes its component of the frame's increment (the weighted rigid
fit from the prediction, ``PoseGeometry.increment``) as a scalar measurement with that
component's own variance. The rotation's ``p`` is a small angle about the nominal
``R̂``, folded into ``R̂`` after every step (the multiplicative, error-state form): the
linear filter never sees a large angle.

**Why six filters rather than one of eighteen states.** The covariance then depends on
the interval, the rows in use and the reference orientation of their variances only,
never on the measured values: it converges and the gain is frozen, as in
``FilterBank``; and the state's step is a few dozen float operations. Where the
coupling vanishes (every fiducial in use, an isotropic ``R``) the six filters are the
coupled 18-state one; ``tests/unit/test_rigid_fusion.py`` holds the still model there
to the paper's filters projected onto the geometry (within 2 % of their error). (The
stopped first engineer compared it with a coupled 18-state reference; that reference
was not committed, and its figures are not re-measured here.)

The per-frame path is plain floats (three states of six degrees of freedom; numpy's
per-call cost would be most of the time); the covariance steps before the gain freezes
are numpy's, over all six at once.

Units: mm, rad, s.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from .noise import transition_block
from .pose_geometry import DOF, PoseGeometry, RigidNoise, log_sum
from .small_rotations import Mat3, Vec3, cross, mat_mul, mat_vec, rotation_of

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: Relative change of a step's covariance below which its gain is frozen. The filter
#: approximates the coupled one to about 1 %; 1e-9 is far below that.
FREEZE_RTOL = 1e-9


class PoseStep(NamedTuple):
    """What one step of a ``PoseFilter`` reports.

    Attributes:
        log_likelihood: ``Σ_d log N(ν_d; 0, S_d)`` of the frame's innovation without the
            ``2π`` terms; 0 without an update.
        nis: ``Σ_d ν_d² / S_d`` (χ², 6 dof); NaN without an update.
        updated: the measurements updated the filter.
    """

    log_likelihood: float
    nis: float
    updated: bool


class _Step(NamedTuple):
    """A step's gain (6 rows of 3), innovation variance (6) and its ``Σ log``, and the
    prior's position variance without this model's noise, ``(A P Aᵀ)₀₀`` (6)."""

    gain: list[list[float]]
    s: list[float]
    log_det: float
    propagated: list[float]


class PoseFilter:
    """The rigid pose of one array, filtered (see the module doc).

    Args:
        geometry: the array's shared ``PoseGeometry``.
        model: the process noise, carried over from a per-fiducial model.
        p0_diag: the per-fiducial initial covariance of ``[p, v, a]``, (3,); the pose's
            is built from it as ``Q`` is.
    """

    def __init__(
        self,
        geometry: PoseGeometry,
        model: RigidNoise,
        p0_diag: FloatArray | tuple[float, float, float],
    ) -> None:
        self.geometry = geometry
        self.model = model
        self._scale = np.array(geometry.scale(model))
        self._p0 = np.asarray(p0_diag, dtype=np.float64).reshape(3)
        # State per degree of freedom, [p, v, a]. Between frames the rotations' p is 0
        # (folded into the rotation); after ``predict`` it is the predicted turn.
        self._x: list[list[float]] = [[0.0, 0.0, 0.0] for _ in range(DOF)]
        #: Covariance per degree of freedom, (6, 3, 3).
        self.P: FloatArray = np.zeros((DOF, 3, 3))
        # The nominal rotation R̂ (array frame to tracker frame).
        self._rotation: Mat3 = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
        self.started = False
        self._dt = math.nan
        self._ad: tuple[float, float] = (math.nan, math.nan)  # Δt, Δt²/2
        self._a = np.eye(3)
        self._q = np.zeros((DOF, 3, 3))
        self._q00: list[float] = [0.0] * DOF
        # The frozen step, and the (interval, geometry version) it holds for.
        self._frozen: _Step | None = None
        self._frozen_for: tuple[float, int] = (math.nan, -1)
        # The last update's step; ``one_step_variance``'s last answer and the step of
        # the other model it was for.
        self._last = _Step([[0.0] * 3] * DOF, [1.0] * DOF, 0.0, [0.0] * DOF)
        self._proxy: tuple[list[float], float] = ([1.0] * DOF, 0.0)
        self._proxy_of: _Step | None = None

    # -- starting ----------------------------------------------------------------------

    def start(self, z_mm: FloatArray, rows: BoolArray) -> bool:
        """Start at the rigid fit of the measurements ``z_mm`` (N, 3) of ``rows`` (N,), at
        rest, with ``P0``; False (not started) if they cannot be fitted."""
        geometry = self.geometry
        fit = geometry.fitter.fit(z_mm, rows)
        if fit is None:
            return False
        self._rotation = fit.rotation.tolist()
        centre = (fit.rotation @ geometry.centre_mm + fit.translation_mm).tolist()
        self._x = [[c, 0.0, 0.0] for c in centre] + [[0.0, 0.0, 0.0] for _ in range(3)]
        self.P = self._scale[:, None, None] * np.diag(self._p0)
        self._frozen = None
        self.started = True
        return True

    def start_from(self, x: FloatArray, p_axes: FloatArray, rows: BoolArray) -> bool:
        """Start at per-fiducial filters' estimates, projected onto the rigid motions.

        ``x`` (N, 3, 3) holds their states (fiducial × axis × ``[p, v, a]``) and
        ``p_axes`` (N, 3, 3, 3) their per-axis covariances; ``rows`` (N,) the fiducials
        to use. The pose is their rigid fit (Kabsch, then one step weighted by
        ``R⁻¹``), the rates the weighted least-squares rigid motion of their velocities
        and of their accelerations (less the centripetal part), and the covariance that
        projection's of theirs, taken as independent (its diagonal per degree of
        freedom): for the paper's model made rigid, where the pose filter would be had
        it run from the filters' first frame. False (not started) if the rows cannot be
        fitted.
        """
        geometry = self.geometry
        positions = x[:, :, 0]
        fit = geometry.fitter.fit(positions, rows)
        if fit is None:
            return False
        rotation = fit.rotation
        centre = rotation @ geometry.centre_mm + fit.translation_mm
        q = geometry.g[rows] @ rotation.T
        m = q.shape[0]
        # G = J⁻¹ Σ H_iᵀ R⁻¹, the weighted projection onto the rigid motions, (6, 3M),
        # its rotation rows turned into the principal axes (Vᵀ R̂ᵀ).
        h_w = _jacobians(q).transpose(0, 2, 1) * geometry.w  # (M, 6, 3): H_iᵀ R⁻¹
        g = np.linalg.solve(geometry.information(q), h_w.transpose(1, 0, 2).reshape(DOF, 3 * m))
        g[3:] = (rotation @ geometry.axes).T @ g[3:]
        state = np.zeros((DOF, 3))
        pose = g @ (positions[rows] - (q + centre)).reshape(-1)
        state[:3, 0] = centre + pose[:3]
        state[3:, 0] = pose[3:]
        state[:, 1] = g @ x[rows, :, 1].reshape(-1)
        omega = rotation @ geometry.axes @ state[3:, 1]  # tracker frame
        centripetal = np.cross(omega, np.cross(omega, q))
        state[:, 2] = g @ (x[rows, :, 2] - centripetal).reshape(-1)
        block = p_axes[rows]  # (M, 3, 3, 3): fiducial × axis × state × state
        cov = np.empty((DOF, 3, 3))
        g2 = g * g
        for k in range(3):
            for j in range(k, 3):
                cov[:, k, j] = cov[:, j, k] = g2 @ block[:, :, k, j].reshape(-1)
        self._rotation = rotation.tolist()
        self._x = state.tolist()
        self.P = cov
        self._fold()
        self._frozen = None
        self.started = True
        return True

    def copy_from(self, other: PoseFilter) -> None:
        """Take ``other``'s state, covariance and orientation (same geometry); its frozen
        gain too, when the models are the same."""
        self._x = [list(row) for row in other._x]
        self.P = other.P.copy()
        self._rotation = other._rotation
        self.started = other.started
        same = other.model == self.model
        self._frozen = other._frozen if same else None
        self._frozen_for = other._frozen_for if same else (math.nan, -1)

    def stop(self) -> None:
        """Forget the state: the filter must be started again."""
        self.started = False

    # -- one frame ---------------------------------------------------------------------

    def predict(self, dt_s: float) -> None:
        """``x⁻ = A x``; the predicted turn stays in the rotations' ``p`` (about
        ``rotation``) until ``update`` or ``coast`` folds it in."""
        self._set_interval(dt_s)
        dt, half = self._ad
        self._x = [[p + v * dt + a * half, v + a * dt, a] for p, v, a in self._x]

    def coast(self) -> PoseStep:
        """No measurement on this frame (after ``predict``): ``P⁻ = A P Aᵀ + Q``."""
        a = self._a
        self.P = a @ self.P @ a.T + self._q
        self._frozen = None
        self._fold()
        return PoseStep(0.0, math.nan, False)

    def innovation(self, m: list[float]) -> list[float]:
        """The frame's innovation (6) from its increment ``m`` (6), taken about
        ``rotation`` and the predicted centre (``PoseGeometry.increment``): ``m`` less
        the predicted turn."""
        x = self._x
        return [*m[:3], m[3] - x[3][0], m[4] - x[4][0], m[5] - x[5][0]]

    def update(self, nu: list[float]) -> PoseStep:
        """Take the innovation ``nu`` (6) (after ``predict``; ``PoseGeometry.prepare``
        holds the variances of the rows that measured it)."""
        step = self._last = self._gain()
        # x = x⁻ + K ν
        self._x = [
            [p + k0 * n, v + k1 * n, a + k2 * n]
            for (p, v, a), (k0, k1, k2), n in zip(self._x, step.gain, nu, strict=True)
        ]
        self._fold()
        nis = sum(n * n / s for n, s in zip(nu, step.s, strict=True))
        return PoseStep(-0.5 * (nis + step.log_det), nis, True)

    def one_step_variance(self, prior: PoseFilter, dt_s: float) -> tuple[list[float], float]:
        """The innovation variance (6) and its ``Σ log`` this model would have on a step
        of ``dt_s`` from the covariance ``prior`` had before its last update (a model
        that waits as a copy of ``prior``): ``S = (A P Aᵀ)₀₀ + Q₀₀ + r``."""
        self._set_interval(dt_s)
        step = prior._last
        if step is self._proxy_of:
            return self._proxy
        s = [
            p + q + r
            for p, q, r in zip(step.propagated, self._q00, self.geometry.variances, strict=True)
        ]
        self._proxy = (s, log_sum(s))
        self._proxy_of = step
        return self._proxy

    # -- what it says ------------------------------------------------------------------

    @property
    def rotation(self) -> Mat3:
        """The nominal rotation ``R̂``, array frame to tracker frame (3 rows)."""
        return self._rotation

    @property
    def centre(self) -> Vec3:
        """The geometry's centroid in the tracker frame, mm."""
        x = self._x
        return [x[0][0], x[1][0], x[2][0]]

    def placement(self) -> tuple[list[Vec3], list[Vec3], list[Vec3]]:
        """``positions``, ``velocities`` and ``variances`` in one pass."""
        x, rotation = self._x, self._rotation
        body = mat_vec(self.geometry.axes_rows, [x[3][1], x[4][1], x[5][1]])
        wx, wy, wz = mat_vec(rotation, body)
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = rotation
        c0, c1, c2 = x[0][0], x[1][0], x[2][0]
        v0, v1, v2 = x[0][1], x[1][1], x[2][1]
        positions, velocities = [], []
        for gx, gy, gz in self.geometry.g_rows:
            qx = r00 * gx + r01 * gy + r02 * gz
            qy = r10 * gx + r11 * gy + r12 * gz
            qz = r20 * gx + r21 * gy + r22 * gz
            positions.append([qx + c0, qy + c1, qz + c2])
            # v + ω × q
            velocities.append(
                [v0 + wy * qz - wz * qy, v1 + wz * qx - wx * qz, v2 + wx * qy - wy * qx]
            )
        return positions, velocities, self.variances()

    def positions(self) -> list[Vec3]:
        """Every fiducial where the pose places it (N rows), mm."""
        return placed(self._rotation, self.centre, self.geometry.g_rows)

    def velocities(self) -> list[Vec3]:
        """Every fiducial's velocity ``v + ω × R̂ g_i`` (N rows), mm/s."""
        x, rotation = self._x, self._rotation
        body = mat_vec(self.geometry.axes_rows, [x[3][1], x[4][1], x[5][1]])
        omega = mat_vec(rotation, body)
        v0, v1, v2 = x[0][1], x[1][1], x[2][1]
        out = []
        for g in self.geometry.g_rows:
            wx, wy, wz = cross(omega, mat_vec(rotation, g))
            out.append([v0 + wx, v1 + wy, v2 + wz])
        return out

    def variances(self) -> list[Vec3]:
        """Variance of every fiducial's placement per tracker axis (N rows), mm²: the
        centroid's plus each principal rotation's times its squared lever (at the
        reference orientation of ``PoseGeometry.prepare``)."""
        p = self.P[:, 0, 0].tolist()
        t0, t1, t2, r0, r1, r2 = p
        out = []
        for ax, ay, az in self.geometry.arm2:  # per tracker axis: 3 squared levers
            out.append(
                [
                    t0 + ax[0] * r0 + ax[1] * r1 + ax[2] * r2,
                    t1 + ay[0] * r0 + ay[1] * r1 + ay[2] * r2,
                    t2 + az[0] * r0 + az[1] * r1 + az[2] * r2,
                ]
            )
        return out

    def translation(self) -> Vec3:
        """``t`` with ``p = R̂ g + t`` for the geometry as given (not centred), mm."""
        c = self.centre
        offset = mat_vec(self._rotation, self.geometry.centre_mm.tolist())
        return [c[0] - offset[0], c[1] - offset[1], c[2] - offset[2]]

    # -- internals ---------------------------------------------------------------------

    def _set_interval(self, dt_s: float) -> None:
        if dt_s != self._dt:
            self._a = transition_block(dt_s)
            q1 = np.asarray(self.model.noise.q_block(dt_s), dtype=np.float64)
            self._q = self._scale[:, None, None] * q1
            self._q00 = self._q[:, 0, 0].tolist()
            self._ad = (dt_s, 0.5 * dt_s * dt_s)
            self._dt = dt_s

    def _gain(self) -> _Step:
        """The step's gain, innovation variance and its ``Σ log``; moves the covariance
        (unless frozen)."""
        key = (self._dt, self.geometry.version)
        if self._frozen is not None and self._frozen_for == key:
            return self._frozen
        a = self._a
        # P⁻ = A P Aᵀ + Q;  S = P⁻₀₀ + r;  K = P⁻ Hᵀ / S;  P = P⁻ − K H P⁻
        p_prior = a @ self.P @ a.T + self._q
        s = p_prior[:, 0, 0] + np.array(self.geometry.variances)
        gain = p_prior[:, :, 0] / s[:, None]
        p_next = p_prior - gain[:, :, None] * p_prior[:, None, 0, :]
        change = float(np.abs(p_next - self.P).max())
        s_list = s.tolist()
        propagated = [v - q for v, q in zip(p_prior[:, 0, 0].tolist(), self._q00, strict=True)]
        step = _Step(gain.tolist(), s_list, log_sum(s_list), propagated)
        if change <= FREEZE_RTOL * float(np.abs(p_next).max()):
            self._frozen, self._frozen_for = step, key
        else:
            self._frozen = None
        self.P = p_next
        return step

    def _fold(self) -> None:
        """Move the small rotation in the rotations' ``p`` into ``R̂`` and zero it."""
        x = self._x
        theta = [x[3][0], x[4][0], x[5][0]]
        if theta[0] or theta[1] or theta[2]:
            body = mat_vec(self.geometry.axes_rows, theta)
            self._rotation = mat_mul(self._rotation, rotation_of(body))
            x[3][0] = x[4][0] = x[5][0] = 0.0


def placed(rotation: Mat3, centre: Vec3, g_rows: list[Vec3]) -> list[Vec3]:
    """``R̂ g_i + c`` for every row, mm."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = rotation
    c0, c1, c2 = centre
    return [
        [
            r00 * gx + r01 * gy + r02 * gz + c0,
            r10 * gx + r11 * gy + r12 * gz + c1,
            r20 * gx + r21 * gy + r22 * gz + c2,
        ]
        for gx, gy, gz in g_rows
    ]


def _jacobians(lever: FloatArray) -> FloatArray:
    """``H_i = [I, −[q_i]×]`` for each lever arm ``q_i`` (M, 3): (M, 3, 6)."""
    m = lever.shape[0]
    h = np.zeros((m, 3, DOF))
    h[:, 0, 0] = h[:, 1, 1] = h[:, 2, 2] = 1.0
    qx, qy, qz = lever[:, 0], lever[:, 1], lever[:, 2]
    # −[q]× = [[0, qz, −qy], [−qz, 0, qx], [qy, −qx, 0]]
    h[:, 0, 4], h[:, 0, 5] = qz, -qy
    h[:, 1, 3], h[:, 1, 5] = -qz, qx
    h[:, 2, 3], h[:, 2, 4] = qy, -qx
    return h
