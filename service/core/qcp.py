"""The rigid fit of a few points in plain floats: Horn's quaternion method (QCP).

The tracker fits every frame, twice. For a handful of rows numpy's per-call cost is
most of the SVD's time (a dozen small calls), so a fit of up to
``geometry.SMALL_FIT_ROWS`` points runs here, on Python floats, in about half of it.
``geometry._kabsch`` (the SVD) stays the reference the tests hold this to, and the
answer wherever the quaternion's eigenvalue is not well separated (``fit_small``
returns None). Units: mm, mm².
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

#: ``fit_small`` answers only when the gap between the two largest eigenvalues of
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


class SmallGeometry(NamedTuple):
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
    def of(g0: FloatArray, g_mean: FloatArray) -> SmallGeometry:
        """From the centred geometry ``g0`` (M, 3) and its mean (3,), both mm."""
        rows = tuple((float(x), float(y), float(z)) for x, y, z in g0.tolist())
        x, y, z = g_mean.tolist()
        return SmallGeometry(rows, (x, y, z), sum(a * a + b * b + c * c for a, b, c in rows))


def fit_small(
    geometry: SmallGeometry, points: list[list[float]]
) -> tuple[FloatArray, float] | None:
    """The fit of a few points by Horn's quaternion method (QCP), or None to use the SVD.

    ``points`` holds the M rows paired with ``geometry.rows``, mm. Returns the fit as one
    table, (M + 4, 3): the rotation's three rows, the translation (mm), then the residuals
    ``p − (R·g + t)`` (mm); and the FRE (mm). The rotation maximises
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
    table: FloatArray = np.array(out).reshape(-1, 3)
    return table, math.sqrt(sq / m)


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
