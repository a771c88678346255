"""What a rigid array's pose models share: its geometry, and how a frame measures it.

``PoseGeometry`` turns one frame's measurements into the increment of the pose (the
``R⁻¹``-weighted rigid fit, one Gauss–Newton step from a predicted pose) and keeps the
variance of each of the increment's six components for the fiducials in use. It also
holds the process-noise rule (``RigidNoise``) that carries a per-fiducial model over to
the pose. ``pose_filter.PoseFilter`` is the filter; ``docs/robustness.md`` the why.

Degrees of freedom, in this order everywhere: the centroid ``c`` of the geometry along
the tracker's x, y, z (mm), then the rotation about the geometry's three principal axes
in the array's own frame (rad): with ``Γ = Σ [g_i − ḡ]×ᵀ [g_i − ḡ]×`` (mm²), ``V`` its
eigenvectors and ``λ`` its eigenvalues, a pose is ``p_i = R̂·exp([V θ]×)·(g_i − ḡ) + c``.

The measurement, linearised at a predicted pose ``(R̂, c⁻)``: with lever arms
``q_i = R̂ (g_i − ḡ)``, residuals ``y_i = z_i − (q_i + c⁻)`` and ``H_i = [I, −[q_i]×]``,
the information ``J = Σ H_iᵀ R⁻¹ H_i`` (6, 6) and ``u = Σ H_iᵀ R⁻¹ y_i`` give the
increment ``m = J⁻¹ u`` (its rotation then turned into the principal axes, ``Vᵀ R̂ᵀ``).
With every fiducial, ``Σ q_i = 0`` and ``J`` is block-diagonal (``J_tt = N·R⁻¹``).

Units: mm, rad, mm² (and 1/mm², rad⁻² for information).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .geometry import RigidFitter, is_collinear
from .noise import ProcessNoise
from .small_rotations import Mat3, Vec3, angle_between, mat_mul, mat_t_vec, solve_sym3

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: Degrees of freedom of a pose.
DOF = 6

#: The measurement variances are taken again when the array has turned this far from
#: the orientation they were taken at, rad: the weights ``R⁻¹`` are per tracker axis
#: (depth is noisier), so ``J`` turns with the array, by about the angle times that
#: anisotropy (2×): 10 % at most here. A gain off by that loses under 1 % of precision
#: (its error is second order), and each refresh unfreezes the gains.
REFERENCE_TURN_RAD = 0.1


@dataclass(frozen=True)
class RigidNoise:
    """A per-fiducial process-noise model carried over to the pose.

    The pose's ``Q`` per degree of freedom is ``s_d·Q₁(Δt)``, ``Q₁`` the per-fiducial
    model's block of one axis: ``s = τ/N`` for the centroid, ``ρ/λ_k`` for the rotations
    (``PoseGeometry.scale``). With ``τ = ρ = 1`` that is the per-fiducial ``Q`` of every
    fiducial, independent from fiducial to fiducial, restricted to the rigid motions
    (``(HᵀH)⁻¹``): the model made rigid, as the still model is the paper's. A hand moves
    the whole array: ``τ = N`` (the centroid moves as a fiducial would) and
    ``ρ = N·share`` (``common``).

    Attributes:
        noise: the per-fiducial model.
        translation: ``τ``, in units of the projected per-fiducial noise.
        rotation: ``ρ``, in the same units.
    """

    noise: ProcessNoise
    translation: float = 1.0
    rotation: float = 1.0

    @staticmethod
    def common(noise: ProcessNoise, n: int, rotation_share: float) -> RigidNoise:
        """A hand's motion: the centroid moves as a fiducial does, and rotation carries
        ``rotation_share`` of that (in the same projected units)."""
        return RigidNoise(noise, float(n), float(n) * rotation_share)


class PoseGeometry:
    """An array's geometry, measurement weights and the variances of the increment.

    Args:
        geometry_mm: the fiducials in the array's frame, (N, 3) mm, not collinear.
        r_mm2: measurement variance per tracker axis, (3,) mm².
    """

    def __init__(self, geometry_mm: FloatArray, r_mm2: FloatArray | tuple[float, float, float]):
        geometry = np.asarray(geometry_mm, dtype=np.float64)
        self.n = geometry.shape[0]
        self.centre_mm = geometry.mean(axis=0)
        #: The geometry about its centroid, (N, 3) mm, and as rows of floats.
        self.g = geometry - self.centre_mm
        self.g_rows: list[Vec3] = self.g.tolist()
        self.w: FloatArray = 1.0 / np.asarray(r_mm2, dtype=np.float64).reshape(3)
        self.w_list: Vec3 = self.w.tolist()
        gram = self.g.T @ self.g
        # Γ = Σ (|g|² I − g gᵀ); V its eigenvectors (columns), λ its eigenvalues.
        lam, vec = np.linalg.eigh(np.trace(gram) * np.eye(3) - gram)
        self.inertia_mm2: FloatArray = lam
        self.axes: FloatArray = vec
        self.axes_rows: Mat3 = vec.tolist()
        self.fitter = RigidFitter(geometry)
        #: Bumped whenever ``variances`` change: a frozen gain holds for one version.
        self.version = 0
        #: The increment's variance per degree of freedom (6,) for the rows in use at
        #: the reference orientation; and per fiducial, tracker axis and principal
        #: rotation the squared lever there (N × 3 × 3), for the placements' 1-σ.
        self.variances: Vec3 = [1.0] * DOF
        self.arm2: list[list[Vec3]] = [[[0.0] * 3 for _ in range(3)] for _ in range(self.n)]
        self._rows: list[bool] = []
        self._reference: Mat3 = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
        self._measuring: dict[tuple[bool, ...], bool] = {}

    def measures(self, rows: list[bool]) -> bool:
        """Whether ``rows`` (N bools) determine a pose: three or more, not on one line
        (three collinear fiducials leave the turn about their line unmeasured, and
        ``information`` singular). Remembered per set of rows, up to 256 sets."""
        key = tuple(rows)
        known = self._measuring.get(key)
        if known is None:
            known = sum(rows) >= 3 and not is_collinear(self.g[np.array(rows)])
            if len(self._measuring) < 256:
                self._measuring[key] = known
        return known

    def scale(self, model: RigidNoise) -> list[float]:
        """``s_d`` of ``model``: each degree of freedom's share of ``Q₁`` and ``P0``."""
        rotations: list[float] = (model.rotation / self.inertia_mm2).tolist()
        return [model.translation / self.n] * 3 + rotations

    def prepare(self, rows: list[bool], rotation: Mat3) -> None:
        """Take ``variances`` (and ``arm2``) for ``rows`` (N bools) at ``rotation`` if the
        rows changed or the array turned past ``REFERENCE_TURN_RAD`` since."""
        if rows == self._rows and angle_between(rotation, self._reference) <= (REFERENCE_TURN_RAD):
            return
        r = np.array(rotation)
        q = self.g[np.array(rows)] @ r.T
        cov = np.linalg.inv(self.information(q))
        # The rotation block into the principal axes: U = R̂ V, Uᵀ C U.
        turn = r @ self.axes
        var = np.empty(DOF)
        var[:3] = np.diag(cov)[:3]
        var[3:] = np.einsum("ij,ik,kj->j", turn, cov[3:, 3:], turn)
        self.variances = var.tolist()
        lever = self.g @ r.T
        # The placement of fiducial i moves by U_k × q_i per unit of rotation k.
        arms = np.stack([np.cross(turn[:, k], lever) for k in range(3)], axis=2)
        self.arm2 = (arms * arms).tolist()
        self._rows = list(rows)
        self._reference = rotation
        self.version += 1

    def increment(
        self, z_rows: list[Vec3], rows: list[bool], rotation: Mat3, centre: Vec3
    ) -> list[float]:
        """The weighted fit's increment from the pose ``(rotation, centre)`` to the
        measurements ``z_rows`` (N rows of floats) of ``rows`` (N bools, at least three
        not collinear), per degree of freedom (6 floats)."""
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = rotation
        c0, c1, c2 = centre
        w0, w1, w2 = self.w_list
        u0 = u1 = u2 = v0 = v1 = v2 = 0.0
        t00 = t01 = t02 = t11 = t12 = t22 = s0 = s1 = s2 = 0.0
        m = 0
        for (gx, gy, gz), (zx, zy, zz), used in zip(self.g_rows, z_rows, rows, strict=True):
            if not used:
                continue
            m += 1
            qx = r00 * gx + r01 * gy + r02 * gz
            qy = r10 * gx + r11 * gy + r12 * gz
            qz = r20 * gx + r21 * gy + r22 * gz
            ex = (zx - qx - c0) * w0
            ey = (zy - qy - c1) * w1
            ez = (zz - qz - c2) * w2
            # u = Σ H_iᵀ R⁻¹ y_i = [Σ R⁻¹ y_i; Σ q_i × R⁻¹ y_i]
            u0 += ex
            u1 += ey
            u2 += ez
            v0 += qy * ez - qz * ey
            v1 += qz * ex - qx * ez
            v2 += qx * ey - qy * ex
            t00 += qx * qx
            t01 += qx * qy
            t02 += qx * qz
            t11 += qy * qy
            t12 += qy * qz
            t22 += qz * qz
            s0 += qx
            s1 += qy
            s2 += qz
        # J_θθ = Σ [q]×ᵀ W [q]×
        j_rr = [
            [w1 * t22 + w2 * t11, -w2 * t01, -w1 * t02],
            [-w2 * t01, w0 * t22 + w2 * t00, -w0 * t12],
            [-w1 * t02, -w0 * t12, w0 * t11 + w1 * t00],
        ]
        if m == self.n:
            # Every fiducial: Σq = 0 and J is block-diagonal, J_tt = N·W.
            turn_w = solve_sym3(j_rr, [v0, v1, v2])
            shift = [u0 / (m * w0), u1 / (m * w1), u2 / (m * w2)]
        else:
            # J_tθ = −W [Σq]×: eliminate the translation (its block is diagonal), solve
            # the rotation's Schur complement, then back-substitute.
            # J_tθ = [[0, w0 s2, −w0 s1], [−w1 s2, 0, w1 s0], [w2 s1, −w2 s0, 0]]
            b = [[0.0, w0 * s2, -w0 * s1], [-w1 * s2, 0.0, w1 * s0], [w2 * s1, -w2 * s0, 0.0]]
            inv_t = [1.0 / (m * w0), 1.0 / (m * w1), 1.0 / (m * w2)]
            schur = [
                [j_rr[i][j] - sum(b[k][i] * inv_t[k] * b[k][j] for k in range(3)) for j in range(3)]
                for i in range(3)
            ]
            u_t = [u0, u1, u2]
            rhs = [
                value - sum(b[k][i] * inv_t[k] * u_t[k] for k in range(3))
                for i, value in enumerate((v0, v1, v2))
            ]
            turn_w = solve_sym3(schur, rhs)
            shift = [
                inv_t[k] * (u_t[k] - sum(b[k][j] * turn_w[j] for j in range(3))) for k in range(3)
            ]
        # The rotation, tracker frame, into the principal axes: Vᵀ R̂ᵀ θ = (R̂ V)ᵀ θ.
        return shift + mat_t_vec(mat_mul(rotation, self.axes_rows), turn_w)

    def information(self, q: FloatArray) -> FloatArray:
        """``J = Σ H_iᵀ R⁻¹ H_i`` over the lever arms ``q`` (M, 3) mm, (6, 6)."""
        w0, w1, w2 = self.w_list
        m = q.shape[0]
        (s0, s1, s2) = q.sum(axis=0).tolist()
        (t00, t01, t02), (_, t11, t12), (_, _, t22) = (q.T @ q).tolist()
        # J_tt = M·W;  J_tθ = −W [Σq]×;  J_θθ = Σ [q]×ᵀ W [q]×
        return np.array(
            [
                [m * w0, 0.0, 0.0, 0.0, w0 * s2, -w0 * s1],
                [0.0, m * w1, 0.0, -w1 * s2, 0.0, w1 * s0],
                [0.0, 0.0, m * w2, w2 * s1, -w2 * s0, 0.0],
                [0.0, -w1 * s2, w2 * s1, w1 * t22 + w2 * t11, -w2 * t01, -w1 * t02],
                [w0 * s2, 0.0, -w2 * s0, -w2 * t01, w0 * t22 + w2 * t00, -w0 * t12],
                [-w0 * s1, w1 * s0, 0.0, -w1 * t02, -w0 * t12, w0 * t11 + w1 * t00],
            ]
        )


def log_sum(values: list[float]) -> float:
    """``Σ log v`` of positive floats."""
    return sum(math.log(value) for value in values)
