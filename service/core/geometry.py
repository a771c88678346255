"""Rigid geometry of a surgical array: pose fit, FRE, leave-one-out and reconstruction.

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
in plain Python floats by Horn's quaternion method (``_fit_small``), about half the
cost of the SVD's dozen small numpy calls; the SVD (``_kabsch``) stays the reference,
and the answer wherever the quaternion's eigenvalue is not well separated.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: Directions in which a fit keeps less than this fraction (relative to the best) of a
#: fiducial's shift are treated as blind by the deletion test.
BLIND_RTOL = 0.02

#: A point set whose second singular value is below this fraction of its first is
#: treated as collinear: the rotation about the line through it is not determined.
COLLINEAR_RTOL = 1e-6

#: Largest subset fitted in plain floats by ``_fit_small``; above it numpy's per-call
#: cost is amortised and the SVD is used (benchmarks/geometry_speed.py).
SMALL_FIT_ROWS = 8

#: ``_fit_small`` answers only when the gap between the two largest eigenvalues of
#: Horn's matrix is at least this fraction of its scale ``E₀``; below it the SVD does.
#: At the limit both still agree to about 1e-11 (rotation entries; mm for the rest);
#: the paper's array has a gap of 4 % of ``E₀``, its three-point subsets 0.8 % or more.
QCP_GAP_RTOL = 1e-3

#: Newton–Raphson on Horn's characteristic quartic: the most steps, and the relative
#: step below which the root is taken as found.
NEWTON_STEPS = 50
NEWTON_RTOL = 1e-10

#: Largest tilt of the quaternion (radians; the rotation's error is about twice it)
#: accepted from Newton's root without one Rayleigh-quotient refinement.
QCP_TILT_MAX = 1e-13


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


def rigid_fit(geometry_mm: FloatArray, points_mm: FloatArray) -> RigidFit | None:
    """Least-squares rigid fit (Kabsch/Umeyama without scale) of ``geometry_mm`` to ``points_mm``.

    Both are (M, 3), rows paired. Returns None for fewer than three points or a
    (near-)collinear geometry, whose rotation about its own line is undetermined.
    """
    if geometry_mm.shape[0] < 3 or is_collinear(geometry_mm):
        return None
    g_mean = geometry_mm.mean(axis=0)
    g0 = geometry_mm - g_mean
    if g0.shape[0] <= SMALL_FIT_ROWS:
        fit = _fit_small(_SmallGeometry.of(g0, g_mean), points_mm.tolist())
        if fit is not None:
            return fit
    return _kabsch(g0, g_mean, points_mm)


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


class _SmallGeometry(NamedTuple):
    """A centred geometry of at most ``SMALL_FIT_ROWS`` rows, as plain floats.

    Attributes:
        rows: the centred rows ``g0ᵢ``, (M,) triples, mm.
        mean: the geometry's mean ``ḡ``, mm.
        sum_sq: ``Σ |g0ᵢ|²``, mm².
    """

    rows: tuple[tuple[float, float, float], ...]
    mean: tuple[float, float, float]
    sum_sq: float

    @staticmethod
    def of(g0: FloatArray, g_mean: FloatArray) -> _SmallGeometry:
        """From the centred geometry ``g0`` (M, 3) and its mean (3,), both mm."""
        rows = tuple((float(x), float(y), float(z)) for x, y, z in g0.tolist())
        x, y, z = g_mean.tolist()
        return _SmallGeometry(rows, (x, y, z), sum(a * a + b * b + c * c for a, b, c in rows))


def _fit_small(geometry: _SmallGeometry, points: list[list[float]]) -> RigidFit | None:
    """The fit of a few points by Horn's quaternion method (QCP), or None to use the SVD.

    ``points`` holds the M rows paired with ``geometry.rows``, mm. The rotation maximises
    ``Σ p0ᵢ·(R g0ᵢ)`` over proper rotations, as the SVD with its sign guard does: it is
    the unit quaternion of the largest eigenvalue ``λ₁`` of Horn's symmetric 4×4 matrix
    ``K`` (Horn, JOSA A 1987). ``λ₁`` is the largest root of ``det(K − λI)``, found by
    Newton–Raphson from ``E₀ = (Σ|g0|² + Σ|p0|²)/2 ≥ λ₁`` (Theobald, Acta Cryst. A 2005),
    from above, where a real-rooted quartic is convex, so it converges monotonically;
    the quaternion is a column of the adjugate of ``K − λ₁I`` (Liu, Agrafiotis &
    Theobald, J. Comput. Chem. 2010).

    Every operation is on plain floats: for a handful of rows numpy's per-call cost is
    most of the SVD path's time. Returns None (the caller falls back to the SVD) unless
    the answer is well determined: the gap ``λ₁ − λ₂`` must be at least
    ``QCP_GAP_RTOL·E₀``, which bounds both methods' rounding error (each is about
    ``ε·E₀/gap``). A small gap is the ill-posed case itself (near-collinear points, or a
    near-reflection, ``s₂ ≈ s₃`` with ``det H < 0``), where only the SVD's answer is
    today's answer.
    """
    m = len(points)
    sx = sy = sz = 0.0
    for x, y, z in points:
        sx += x
        sy += y
        sz += z
    mx, my, mz = sx / m, sy / m, sz / m
    # Cross-covariance H = Σ g0ᵢ p0ᵢᵀ (hab = Σ g0ᵢ,a p0ᵢ,b) and the centred points.
    hxx = hxy = hxz = hyx = hyy = hyz = hzx = hzy = hzz = p_sq = 0.0
    centred = []
    for (gx, gy, gz), (x, y, z) in zip(geometry.rows, points, strict=True):
        x -= mx
        y -= my
        z -= mz
        centred.append((x, y, z))
        hxx += gx * x
        hxy += gx * y
        hxz += gx * z
        hyx += gy * x
        hyy += gy * y
        hyz += gy * z
        hzx += gz * x
        hzy += gz * y
        hzz += gz * z
        p_sq += x * x + y * y + z * z
    e0 = 0.5 * (geometry.sum_sq + p_sq)
    q = _horn_quaternion((hxx, hxy, hxz, hyx, hyy, hyz, hzx, hzy, hzz), e0)
    if q is None:
        return None
    q0, q1, q2, q3 = q
    norm_sq = q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3
    s = 2.0 / norm_sq
    rxx = 1.0 - s * (q2 * q2 + q3 * q3)
    ryy = 1.0 - s * (q1 * q1 + q3 * q3)
    rzz = 1.0 - s * (q1 * q1 + q2 * q2)
    rxy, ryx = s * (q1 * q2 - q0 * q3), s * (q1 * q2 + q0 * q3)
    rxz, rzx = s * (q1 * q3 + q0 * q2), s * (q1 * q3 - q0 * q2)
    ryz, rzy = s * (q2 * q3 - q0 * q1), s * (q2 * q3 + q0 * q1)
    gx, gy, gz = geometry.mean
    # One array for all three results (views into it): each np.array call costs about
    # as much as the whole residual loop.
    out = [
        rxx, rxy, rxz, ryx, ryy, ryz, rzx, rzy, rzz,
        mx - (rxx * gx + rxy * gy + rxz * gz),
        my - (ryx * gx + ryy * gy + ryz * gz),
        mz - (rzx * gx + rzy * gy + rzz * gz),
    ]  # fmt: skip
    sq = 0.0
    for (gx, gy, gz), (x, y, z) in zip(geometry.rows, centred, strict=True):
        x -= rxx * gx + rxy * gy + rxz * gz
        y -= ryx * gx + ryy * gy + ryz * gz
        z -= rzx * gx + rzy * gy + rzz * gz
        out += (x, y, z)
        sq += x * x + y * y + z * z
    # Rows: the rotation's three, the translation, then the residuals.
    table = np.array(out).reshape(-1, 3)
    return RigidFit(table[:3], table[3], math.sqrt(sq / m), table[4:])


Quaternion = tuple[float, float, float, float]
#: Horn's symmetric 4×4 matrix by its upper triangle: k00, k01, k02, k03, k11, k12, k13,
#: k22, k23, k33.
Horn = tuple[float, float, float, float, float, float, float, float, float, float]


#: A 3×3 matrix by rows: xx, xy, xz, yx, yy, yz, zx, zy, zz.
Matrix3 = tuple[float, float, float, float, float, float, float, float, float]


def _horn_quaternion(h: Matrix3, e0: float) -> Quaternion | None:
    """The unnormalised quaternion of the best rotation for cross-covariance ``h``, or None.

    ``h`` is ``H = Σ g0ᵢ p0ᵢᵀ`` (mm²) and ``e0`` an upper bound of ``λ₁`` (mm²). None
    when the eigen-gap is below ``QCP_GAP_RTOL·e0`` or the iteration does not settle.
    """
    hxx, hxy, hxz, hyx, hyy, hyz, hzx, hzy, hzz = h
    # Horn's K: symmetric, traceless; its eigenvalues are ±s₁ ± s₂ ± s₃ (H's singular
    # values, with an odd number of minus signs on s₃ when det H < 0).
    k = (
        hxx + hyy + hzz, hyz - hzy, hzx - hxz, hxy - hyx,
        hxx - hyy - hzz, hxy + hyx, hzx + hxz,
        -hxx + hyy - hzz, hyz + hzy,
        -hxx - hyy + hzz,
    )  # fmt: skip
    # det(K − λI) = λ⁴ + c2 λ² + c1 λ + c0.
    c2 = -2.0 * (
        hxx * hxx + hxy * hxy + hxz * hxz + hyx * hyx + hyy * hyy
        + hyz * hyz + hzx * hzx + hzy * hzy + hzz * hzz
    )  # fmt: skip
    c1 = -8.0 * (
        hxx * (hyy * hzz - hyz * hzy) - hxy * (hyx * hzz - hyz * hzx)
        + hxz * (hyx * hzy - hyy * hzx)
    )  # fmt: skip
    lam = _largest_root(c2, c1, _det4_symmetric(*k), e0)
    if lam is None:
        return None
    # P'(λ₁) = Π (λ₁ − λⱼ) over j ≥ 2, with every factor ≤ λ₁ − λ₄ ≤ 2E₀: so
    # gap ≥ P'(λ₁) / (2E₀)², and gap ≥ QCP_GAP_RTOL·E₀ is implied by the test below.
    slope = 4.0 * lam * lam * lam + 2.0 * c2 * lam + c1
    if not slope >= 4.0 * QCP_GAP_RTOL * e0 * e0 * e0:
        return None
    floor = 0.25 * slope * slope
    first = _adjugate_column(k, lam, floor)
    if first is None:
        return None
    # Newton's root carries the quartic's rounding, about ε·E₀²/gap, and the adjugate
    # tilts q towards the other eigenvectors by that error over the gap. The Rayleigh
    # quotient of that q is off by only gap·tilt² + ε·E₀, so it measures the tilt; when
    # that is above ``QCP_TILT_MAX``, its adjugate column is taken instead, as accurate as
    # the SVD's rotation (about ε·E₀/gap).
    refined = _rayleigh(k, first)
    if abs(lam - refined) * 4.0 * e0 * e0 <= QCP_TILT_MAX * slope:
        return first
    return _adjugate_column(k, refined, floor)


def _largest_root(c2: float, c1: float, c0: float, start: float) -> float | None:
    """The largest root of ``λ⁴ + c2 λ² + c1 λ + c0`` (all roots real), by Newton from
    ``start`` at or above it; None if it does not settle in ``NEWTON_STEPS``.

    Above its largest root a real-rooted quartic is increasing and convex, so the
    iteration falls monotonically onto it, and quadratically once near.
    """
    lam = start
    for _ in range(NEWTON_STEPS):
        lam2 = lam * lam
        b = (lam2 + c2) * lam
        a = b + c1
        slope = 2.0 * lam2 * lam + b + a  # P'(λ)
        if not slope > 0.0:  # a double root at the start, or NaN
            return None
        step = (a * lam + c0) / slope
        lam -= step
        # After a step this small the next would be about 1e-20·λ.
        if abs(step) <= NEWTON_RTOL * lam:
            return lam
    return None


def _adjugate_column(k: Horn, lam: float, floor: float) -> Quaternion | None:
    """An eigenvector of ``k`` for the simple eigenvalue ``lam``, unnormalised, or None.

    Column j of ``adj(K − λ₁I)`` is ``−P'(λ₁)·qⱼ·q``, of squared norm ``P'²·qⱼ²``; some
    ``|qⱼ| ≥ 1/2``. It is the vector of signed minors of the other three rows: the row of
    the identity quaternion is tried first (small rotations), then the others, and the
    first column whose squared norm reaches ``floor`` (``P'²/4``) is taken.
    """
    k00, k01, k02, k03, k11, k12, k13, k22, k23, k33 = k
    r0 = (k00 - lam, k01, k02, k03)
    r1 = (k01, k11 - lam, k12, k13)
    r2 = (k02, k12, k22 - lam, k23)
    r3 = (k03, k13, k23, k33 - lam)
    for u, v, w in ((r1, r2, r3), (r0, r2, r3), (r0, r1, r3), (r0, r1, r2)):
        q = _null4(u, v, w)
        if q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3] >= floor:
            return q
    return None


def _rayleigh(k: Horn, q: Quaternion) -> float:
    """The Rayleigh quotient ``qᵀKq / qᵀq``."""
    k00, k01, k02, k03, k11, k12, k13, k22, k23, k33 = k
    q0, q1, q2, q3 = q
    quad = (
        k00 * q0 * q0 + k11 * q1 * q1 + k22 * q2 * q2 + k33 * q3 * q3
        + 2.0 * (q0 * (k01 * q1 + k02 * q2 + k03 * q3) + q1 * (k12 * q2 + k13 * q3) + k23 * q2 * q3)
    )  # fmt: skip
    return quad / (q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)


def _det4_symmetric(
    a: float, b: float, c: float, d: float, e: float,
    f: float, g: float, h: float, i: float, j: float,
) -> float:  # fmt: skip
    """Determinant of the symmetric ``[[a, b, c, d], [b, e, f, g], [c, f, h, i], [d, g, i, j]]``.

    Laplace expansion by the 2×2 minors of the first two rows and of the last two.
    """
    return (
        (a * e - b * b) * (h * j - i * i)
        - (a * f - b * c) * (f * j - g * i)
        + (a * g - b * d) * (f * i - g * h)
        + (b * f - e * c) * (c * j - d * i)
        - (b * g - e * d) * (c * i - d * h)
        + (c * g - f * d) * (c * g - d * f)
    )


def _null4(u: Quaternion, v: Quaternion, w: Quaternion) -> Quaternion:
    """The 4-vector of signed 3×3 minors of ``[u; v; w]``, orthogonal to all three.

    ``n·x = det([x; u; v; w])``: for three rows of a rank-3 4×4 matrix it spans the
    matrix's null space (it is a column of the adjugate).
    """
    m01 = u[0] * v[1] - u[1] * v[0]
    m02 = u[0] * v[2] - u[2] * v[0]
    m03 = u[0] * v[3] - u[3] * v[0]
    m12 = u[1] * v[2] - u[2] * v[1]
    m13 = u[1] * v[3] - u[3] * v[1]
    m23 = u[2] * v[3] - u[3] * v[2]
    return (
        w[1] * m23 - w[2] * m13 + w[3] * m12,
        w[2] * m03 - w[0] * m23 - w[3] * m02,
        w[0] * m13 - w[1] * m03 + w[3] * m01,
        w[1] * m02 - w[0] * m12 - w[2] * m01,
    )


class RigidFitter:
    """``rigid_fit`` for one array's geometry, with per-subset work done once.

    The geometry never changes, so centring and the collinearity check of each subset
    of rows are cached (a 4-fiducial array has 16 subsets at most).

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
            fit = _fit_small(
                subset.small, rows if subset.rows is None else [rows[i] for i in subset.rows]
            )
            if fit is not None:
                return fit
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
        small: ``g0`` as floats for ``_fit_small``, or None above ``SMALL_FIT_ROWS``.
    """

    g0: FloatArray
    g_mean: FloatArray
    rows: list[int] | None
    small: _SmallGeometry | None

    @staticmethod
    def of(geometry_mm: FloatArray, mask: BoolArray) -> _Subset | None:
        """The subset of ``geometry_mm`` (N, 3) in ``mask``; None if it cannot be fitted."""
        sub = geometry_mm[mask]
        if sub.shape[0] < 3 or is_collinear(sub):
            return None
        g_mean = sub.mean(axis=0)
        g0 = sub - g_mean
        rows = None if bool(mask.all()) else np.flatnonzero(mask).tolist()
        small = _SmallGeometry.of(g0, g_mean) if g0.shape[0] <= SMALL_FIT_ROWS else None
        return _Subset(g0, g_mean, rows, small)


def rigid_fit_masked(
    geometry_mm: FloatArray, points_mm: FloatArray, mask: BoolArray
) -> RigidFit | None:
    """``rigid_fit`` over the rows where ``mask`` is True (NaN rows must be masked out)."""
    return rigid_fit(geometry_mm[mask], points_mm[mask])


def map_geometry(fit: RigidFit, geometry_mm: FloatArray) -> FloatArray:
    """Where the fitted pose puts every fiducial of ``geometry_mm``, (N, 3) mm.

    This is the reconstruction of a fiducial that is hidden or untrusted.
    """
    placed: FloatArray = geometry_mm @ fit.rotation.T + fit.translation_mm
    return placed


def leave_one_out_residuals(
    geometry_mm: FloatArray, points_mm: FloatArray, mask: BoolArray
) -> FloatArray:
    """Residual ``pᵢ − (R₋ᵢ gᵢ + t₋ᵢ)`` of each masked fiducial against the fit of the others.

    Returns (N, 3) mm; NaN for rows outside ``mask`` and wherever the others cannot be
    fitted (fewer than three, or collinear).
    """
    out = np.full(points_mm.shape, np.nan)
    for i in np.flatnonzero(mask):
        others = mask.copy()
        others[i] = False
        fit = rigid_fit_masked(geometry_mm, points_mm, others)
        if fit is not None:
            out[i] = points_mm[i] - (fit.rotation @ geometry_mm[i] + fit.translation_mm)
    return out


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
        # Small rigid motion of point k: δp = τ + ω × gₖ = [I | −[gₖ]×] · [τ; ω]
        design = np.zeros((3 * m, 6))
        for k in range(m):
            gx, gy, gz = g[k]
            design[3 * k : 3 * k + 3, :3] = np.eye(3)
            design[3 * k : 3 * k + 3, 3:] = -np.array([[0, -gz, gy], [gz, 0, -gx], [-gy, gx, 0]])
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

    def statistics(self, residual_array_mm: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Per covered row: the deletion statistic ``dⱼ`` (mm²) and the implied shift (mm).

        ``residual_array_mm`` holds the full-fit residuals of the covered rows expressed
        in the array frame (``Rᵀ·(p − R g − t)``), shape (M, 3). The shift is returned in
        the array frame too, (M, 3).
        """
        shift = (self.inv_blocks @ residual_array_mm[:, :, None])[:, :, 0]
        d = (residual_array_mm * shift).sum(axis=1)
        return d, shift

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
