"""Rigid geometry of a surgical array: pose fit, FRE, deletion test and reconstruction.

Conventions: ``geometry_mm`` (N, 3) holds the fiducials in the array's own frame and
``points_mm`` (N, 3) the same fiducials in the tracker frame; a pose ``(R, t)`` maps the
first onto the second, ``p = R·g + t``. Every function takes a boolean ``mask`` (N,) of
the rows to use, so callers keep one row order for the whole array.

What leave-one-out can tell, and what it cannot (see ``docs/robustness.md``): a rigid
fit absorbs any shift of a point that a small rotation and translation of the whole set
can explain. For a *coplanar* array (the paper's), out-of-plane displacements and rigid
out-of-plane motions (``t_z``, tilts) are both affine functions over the plane, so of
the ``N`` out-of-plane coordinates only ``N − 3`` are checked by geometry: with four
fiducials, one number, and that number is the *same* whichever fiducial is blamed. A
shift along the array's normal is therefore visible to the fit (weakly, in proportion
to the fiducial's out-of-plane ``1 − leverage``) but can never be *named* by geometry;
the filter's innovations (a jump of one fiducial against its own history) must do it.

Cost: the tracker fits every frame, twice. A fit of up to ``SMALL_FIT_ROWS`` points runs
in plain Python floats by Horn's quaternion method (``qcp.fit_small``), about half the
cost of the SVD's dozen small numpy calls; the SVD (``_kabsch``) stays the reference,
and the answer wherever the quaternion's eigenvalue is not well separated.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from .qcp import SmallGeometry, fit_small

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: Directions in which a fit keeps less than this fraction (relative to the best) of a
#: fiducial's shift are treated as blind by the deletion test.
BLIND_RTOL = 0.02

#: A point set whose second singular value is below this fraction of its first is
#: treated as collinear: the rotation about the line through it is not determined.
COLLINEAR_RTOL = 1e-6

#: Largest subset fitted in plain floats by ``qcp.fit_small``; above it numpy's per-call
#: cost is amortised and the SVD is used (benchmarks/geometry_speed.py).
SMALL_FIT_ROWS = 8


class RigidFit(NamedTuple):
    """``p ≈ rotation · g + translation_mm`` over the fitted rows.

    Attributes:
        rotation: proper rotation (det = +1), (3, 3).
        translation_mm: (3,), mm.
        fre_mm: RMS distance between the fitted points and the mapped geometry, mm.
        residual_mm: ``p − (R·g + t)`` of the fitted rows, in their order, (M, 3) mm.
    """

    rotation: FloatArray
    translation_mm: FloatArray
    fre_mm: float
    residual_mm: FloatArray

    def place(self, point_mm: FloatArray) -> FloatArray:
        """Where the pose puts one point of the geometry, ``R·g + t``, (3,) mm (the
        reconstruction of that fiducial)."""
        placed: FloatArray = self.rotation @ point_mm + self.translation_mm
        return placed


def is_collinear(geometry_mm: FloatArray) -> bool:
    """Whether the points (M, 3) lie on one line (or one point), to ``COLLINEAR_RTOL``."""
    centred = geometry_mm - geometry_mm.mean(axis=0)
    shape = np.linalg.svd(centred, compute_uv=False)
    return bool(shape.shape[0] < 2 or shape[1] <= COLLINEAR_RTOL * shape[0])


def _kabsch(g0: FloatArray, g_mean: FloatArray, points_mm: FloatArray) -> RigidFit:
    """The fit by SVD, for a geometry already centred (``g0``, its mean ``g_mean``), (M, 3).

    The reference method: any set of points, any conditioning.
    """
    m = g0.shape[0]
    # np.mean's bookkeeping costs more than the sum itself for a handful of rows.
    p_mean = points_mm.sum(axis=0) / m
    p0 = points_mm - p_mean
    # Cross-covariance H = Σ g0ᵢ p0ᵢᵀ; with H = U S Vᵀ the best rotation is V D Uᵀ.
    u, _, vt = np.linalg.svd(g0.T @ p0)
    # D = diag(1, 1, det(V Uᵀ)) keeps a proper rotation: without it a noisy or planar
    # set can be "fitted" by a reflection, which no rigid array can do.
    rotation = (u @ vt).T
    if _det3(rotation) < 0.0:
        vt[2] = -vt[2]
        rotation = (u @ vt).T
    translation = p_mean - rotation @ g_mean
    residual = p0 - g0 @ rotation.T
    fre = math.sqrt(float((residual * residual).sum()) / m)
    return RigidFit(rotation, translation, fre, residual)


def _det3(m: FloatArray) -> float:
    """Determinant of a 3×3 matrix, without LAPACK's overhead."""
    (a, b, c), (d, e, f), (g, h, i) = m.tolist()
    return float(a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g))


class RigidFitter:
    """The least-squares rigid fit (Kabsch, without scale) of one array's geometry, with
    per-subset work done once.

    ``fit`` returns None for fewer than three rows or a (near-)collinear geometry, whose
    rotation about its own line is undetermined. The geometry never changes, so
    centring and the collinearity check of each subset of rows are cached (a
    4-fiducial array has 16 subsets at most).

    Args:
        geometry_mm: the array's fiducials in its own frame, (N, 3) mm.
    """

    def __init__(self, geometry_mm: FloatArray) -> None:
        self.geometry_mm = geometry_mm
        self._cache: dict[bytes, _Subset | None] = {}

    def fit(
        self, points_mm: FloatArray, mask: BoolArray, rows: list[list[float]] | None = None
    ) -> RigidFit | None:
        """The fit over rows ``mask`` of ``points_mm`` (N, 3), or None if undetermined;
        ``rows`` is ``points_mm.tolist()`` if the caller has it already."""
        key = mask.tobytes()
        if key not in self._cache:
            self._cache[key] = _Subset.of(self.geometry_mm, mask)
        subset = self._cache[key]
        if subset is None:
            return None
        if subset.small is not None:
            # One conversion of the whole array beats selecting rows in numpy first.
            if rows is None:
                rows = points_mm.tolist()
            small = fit_small(
                subset.small, rows if subset.rows is None else [rows[i] for i in subset.rows]
            )
            if small is not None:
                table, fre = small
                return RigidFit(table[:3], table[3], fre, table[4:])
        # Boolean indexing copies; with every row in the fit there is nothing to select.
        return _kabsch(
            subset.g0, subset.g_mean, points_mm if subset.rows is None else points_mm[mask]
        )


class _Subset(NamedTuple):
    """What ``RigidFitter`` keeps of one subset of rows.

    Attributes:
        g0: the subset's geometry, centred, (M, 3) mm.
        g_mean: its mean, (3,) mm.
        rows: the subset's row indices, or None when it is every row.
        small: ``g0`` as floats for ``qcp.fit_small``, or None above ``SMALL_FIT_ROWS``.
    """

    g0: FloatArray
    g_mean: FloatArray
    rows: list[int] | None
    small: SmallGeometry | None

    @staticmethod
    def of(geometry_mm: FloatArray, mask: BoolArray) -> _Subset | None:
        """The subset of ``geometry_mm`` (N, 3) in ``mask``; None if it cannot be fitted."""
        sub = geometry_mm[mask]
        if sub.shape[0] < 3 or is_collinear(sub):
            return None
        g_mean = sub.mean(axis=0)
        g0 = sub - g_mean
        rows = None if bool(mask.all()) else np.flatnonzero(mask).tolist()
        small = SmallGeometry.of(g0, g_mean) if g0.shape[0] <= SMALL_FIT_ROWS else None
        return _Subset(g0, g_mean, rows, small)


def rigid_motion_design(offsets_mm: FloatArray) -> FloatArray:
    """How a small rigid motion moves points at ``offsets_mm`` (M, 3) from its centre:
    ``δpₖ = τ + ω × dₖ = [I | −[dₖ]×]·[τ; ω]``, stacked, (3M, 6)."""
    design = np.zeros((3 * offsets_mm.shape[0], 6))
    for k, (dx, dy, dz) in enumerate(offsets_mm.tolist()):
        # ω × d = −d × ω = −[d]× ω
        design[3 * k : 3 * k + 3, :3] = np.eye(3)
        design[3 * k : 3 * k + 3, 3:] = [[0.0, dz, -dy], [-dz, 0.0, dx], [dy, -dx, 0.0]]
    return design


def map_geometry(fit: RigidFit, geometry_mm: FloatArray) -> FloatArray:
    """Where the fitted pose puts every fiducial of ``geometry_mm``, (N, 3) mm.

    This is the reconstruction of a fiducial that is hidden or untrusted.
    """
    placed: FloatArray = geometry_mm @ fit.rotation.T + fit.translation_mm
    return placed


class DeletionTest(NamedTuple):
    """Linearised single-outlier test of a rigid fit, precomputed for one set of rows.

    Near a fit, the residuals of the array-frame points are ``r = (I − Hat)·z`` with the
    hat matrix of the six-parameter rigid motion (translation and small rotation). The
    statistic for "fiducial ``j`` alone is shifted" is the drop in residual sum of
    squares when ``j`` gets its own offset: ``dⱼ = rⱼᵀ (I − Hatⱼⱼ)⁺ rⱼ`` (mm²), the
    classic deletion (studentised) residual. Divided by the noise variance it is
    χ²-distributed with ``rank(I − Hatⱼⱼ)`` degrees of freedom under no shift.

    Attributes:
        rows: the fiducial rows the test covers, (M,).
        inv_blocks: ``(I − Hatⱼⱼ)⁺`` per covered row, (M, 3, 3); it also maps ``rⱼ`` to
            the least-squares shift of ``j`` (under that hypothesis ``rⱼ = (I − Hatⱼⱼ)·b``).
    """

    rows: NDArray[np.intp]
    inv_blocks: FloatArray

    @staticmethod
    def build(geometry_mm: FloatArray, mask: BoolArray) -> DeletionTest | None:
        """The test for the rows of ``mask`` (needs ≥ 4 non-collinear rows to say anything)."""
        rows = np.flatnonzero(mask)
        m = rows.shape[0]
        if m < 4:
            return None
        g = geometry_mm[rows] - geometry_mm[rows].mean(axis=0)
        if np.linalg.svd(g, compute_uv=False)[1] <= COLLINEAR_RTOL * float(np.abs(g).max()):
            return None
        design = rigid_motion_design(g)
        hat = design @ np.linalg.pinv(design)
        resid_op = np.eye(3 * m) - hat
        inv_blocks = np.empty((m, 3, 3))
        for k in range(m):
            block = resid_op[3 * k : 3 * k + 3, 3 * k : 3 * k + 3]
            # pinv, not inv: for a coplanar array a block can be singular (no check at
            # all), and a nearly blind direction (fiducial 1 of the paper's array along
            # the normal keeps 0.5 % of a shift) is dropped rather than magnified: there
            # any model error (the whitening is per tracker axis, the fit unweighted)
            # would be amplified hundreds of times into false alarms.
            inv_blocks[k] = np.linalg.pinv(block, rcond=BLIND_RTOL, hermitian=True)
        return DeletionTest(rows, inv_blocks)

    def statistic_rows(self, residual_rows: list[tuple[float, float, float]]) -> list[float]:
        """``statistics``' ``dⱼ`` for residuals given as M rows of three floats.

        The products and their sum in plain floats, in numpy's order (the shift's small
        matrix products stay numpy's, whose rounding plain floats may not reproduce).
        """
        residual = np.array(residual_rows)
        shift = (self.inv_blocks @ residual[:, :, None])[:, :, 0].tolist()
        return [
            x * a + y * b + z * c for (x, y, z), (a, b, c) in zip(residual_rows, shift, strict=True)
        ]
