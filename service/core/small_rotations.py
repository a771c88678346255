"""Rotations and 3×3 algebra on plain floats, for the per-frame path of the pose filter.

A 3-vector is a list of three floats, a 3×3 matrix a list of three rows. At the sizes
of one array (a rotation, four fiducials) numpy's per-call cost is most of the time of
each operation, as in ``geometry._fit_small`` and ``occlusion.WindowMean``; these are
the few operations the pose filter needs, written out.

Units: radians; whatever the callers' vectors carry.
"""

from __future__ import annotations

import math

Vec3 = list[float]
Mat3 = list[list[float]]

#: Below this angle (rad) ``rotation_of`` and ``rotation_vector`` use their series: the
#: first neglected term is ~θ³/6, below 1e-24.
SMALL_ANGLE_RAD = 1e-8


def mat_mul(a: Mat3, b: Mat3) -> Mat3:
    """``a · b``."""
    (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = a
    (b00, b01, b02), (b10, b11, b12), (b20, b21, b22) = b
    return [
        [a00 * b00 + a01 * b10 + a02 * b20, a00 * b01 + a01 * b11 + a02 * b21,
         a00 * b02 + a01 * b12 + a02 * b22],
        [a10 * b00 + a11 * b10 + a12 * b20, a10 * b01 + a11 * b11 + a12 * b21,
         a10 * b02 + a11 * b12 + a12 * b22],
        [a20 * b00 + a21 * b10 + a22 * b20, a20 * b01 + a21 * b11 + a22 * b21,
         a20 * b02 + a21 * b12 + a22 * b22],
    ]  # fmt: skip


def mat_t_mul(a: Mat3, b: Mat3) -> Mat3:
    """``aᵀ · b``."""
    return mat_mul(transpose(a), b)


def transpose(a: Mat3) -> Mat3:
    """``aᵀ``."""
    (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = a
    return [[a00, a10, a20], [a01, a11, a21], [a02, a12, a22]]


def mat_vec(a: Mat3, v: Vec3) -> Vec3:
    """``a · v``."""
    x, y, z = v
    return [row[0] * x + row[1] * y + row[2] * z for row in a]


def mat_t_vec(a: Mat3, v: Vec3) -> Vec3:
    """``aᵀ · v``."""
    x, y, z = v
    (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = a
    return [a00 * x + a10 * y + a20 * z, a01 * x + a11 * y + a21 * z, a02 * x + a12 * y + a22 * z]


def cross(a: Vec3, b: Vec3) -> Vec3:
    """``a × b``."""
    ax, ay, az = a
    bx, by, bz = b
    return [ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx]


def rotation_of(theta: Vec3) -> Mat3:
    """``exp([θ]×)``: the rotation by ``|θ|`` about ``θ`` (Rodrigues)."""
    x, y, z = theta
    angle2 = x * x + y * y + z * z
    angle = math.sqrt(angle2)
    if angle < SMALL_ANGLE_RAD:
        a, b = 1.0, 0.5
    else:
        a, b = math.sin(angle) / angle, (1.0 - math.cos(angle)) / angle2
    # R = I + a [θ]× + b [θ]×²
    return [
        [1.0 - b * (y * y + z * z), -a * z + b * x * y, a * y + b * x * z],
        [a * z + b * x * y, 1.0 - b * (x * x + z * z), -a * x + b * y * z],
        [-a * y + b * x * z, a * x + b * y * z, 1.0 - b * (x * x + y * y)],
    ]


def rotation_vector(rotation: Mat3) -> Vec3:
    """``θ`` with ``exp([θ]×) = rotation`` (``rotation_of``'s inverse), below π."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = rotation
    angle = math.acos(max(-1.0, min(1.0, 0.5 * (r00 + r11 + r22 - 1.0))))
    # The axis times sin(angle) is the vee of the antisymmetric part.
    scale = 0.5 if angle < SMALL_ANGLE_RAD else 0.5 * angle / math.sin(angle)
    return [scale * (r21 - r12), scale * (r02 - r20), scale * (r10 - r01)]


def angle_between(a: Mat3, b: Mat3) -> float:
    """The angle of the rotation ``aᵀ b``, rad (from its trace: coarse below 1e-7)."""
    trace = sum(
        x * y for row_a, row_b in zip(a, b, strict=True) for x, y in zip(row_a, row_b, strict=True)
    )
    return math.acos(max(-1.0, min(1.0, 0.5 * (trace - 1.0))))


def solve_sym3(m: Mat3, b: Vec3) -> Vec3:
    """``m⁻¹ b`` for a symmetric invertible ``m``, by its adjugate (Cramer's rule)."""
    (a00, a01, a02), (_, a11, a12), (_, _, a22) = m
    b0, b1, b2 = b
    c00, c01, c02 = a11 * a22 - a12 * a12, a02 * a12 - a01 * a22, a01 * a12 - a02 * a11
    c11, c12, c22 = a00 * a22 - a02 * a02, a01 * a02 - a00 * a12, a00 * a11 - a01 * a01
    inv_det = 1.0 / (a00 * c00 + a01 * c01 + a02 * c02)
    return [
        (c00 * b0 + c01 * b1 + c02 * b2) * inv_det,
        (c01 * b0 + c11 * b1 + c12 * b2) * inv_det,
        (c02 * b0 + c12 * b1 + c22 * b2) * inv_det,
    ]
