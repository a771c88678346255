"""A hand-held array: smooth reaches with rotation, separated by pauses.

The array is the paper's four fiducials, centred (the array frame's origin is their
centroid). It starts at rest at the paper's mean position and alternates a pause with a
reach. Each reach moves the centre along a straight line and turns the array about a
random axis through its centre, both on one minimum-jerk profile
``s(τ) = 10τ³ − 15τ⁴ + 6τ⁵`` over the reach's duration ``T``.

Documented bounds, at every fiducial (a unit test checks them on the truth with finite
differences): speed ≤ ``MAX_SPEED_MM_S`` (100 mm/s) and acceleration ≤
``MAX_ACCEL_MM_S2`` (1000 mm/s²). They hold by construction: a fiducial at distance
``r`` from the centre travels at most ``L = D + φ·r`` along the reach (translation ``D``
plus arc ``φ·r``), and the minimum-jerk profile's peaks are ``1.875·L/T`` (speed) and
``5.774·L/T²`` (tangential acceleration); the centripetal part ``(1.875·φ/T)²·r`` is
budgeted too. Each reach draws ``L`` between 50 % and 95 % of what the bounds allow, so
peaks near 100 mm/s are common.
"""

from __future__ import annotations

import numpy as np

from .base import PAPER_NOISE_STD_MM, FloatArray, Scenario, measured
from .paper import PAPER_CENTRE_MM, PAPER_GEOMETRY_MM

MAX_SPEED_MM_S = 100.0
MAX_ACCEL_MM_S2 = 1000.0
#: Peak speed and acceleration of the unit minimum-jerk profile, per unit distance.
_PEAK_SPEED = 1.875
_PEAK_ACCEL = 5.7735
#: Reaches keep the array within this distance of where it started, mm.
_WORKSPACE_MM = 150.0


def axis_angle(axis: FloatArray, angle_rad: float) -> FloatArray:
    """Rotation matrix of ``angle_rad`` about the unit vector ``axis`` (Rodrigues), (3, 3)."""
    kx, ky, kz = axis
    k = np.array([[0.0, -kz, ky], [kz, 0.0, -kx], [-ky, kx, 0.0]])
    rotation: FloatArray = np.eye(3) + np.sin(angle_rad) * k + (1.0 - np.cos(angle_rad)) * (k @ k)
    return rotation


def min_jerk(tau: FloatArray) -> FloatArray:
    """The minimum-jerk profile ``s(τ)`` for ``τ`` in [0, 1], from 0 to 1."""
    s: FloatArray = tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2)
    return s


def _unit(rng: np.random.Generator) -> FloatArray:
    v = rng.normal(size=3)
    unit: FloatArray = v / np.linalg.norm(v)
    return unit


def hand_held_poses(
    rng: np.random.Generator, n_frames: int, rate_hz: float, r_max_mm: float
) -> tuple[FloatArray, FloatArray]:
    """Rotations (T, 3, 3) and centre offsets (T, 3) mm of a pause/reach sequence.

    ``r_max_mm`` is the largest fiducial distance from the array's centre; it sets how
    much of each reach's path budget the rotation may use.
    """
    rotations = np.empty((n_frames, 3, 3))
    offsets = np.empty((n_frames, 3))
    rotation = np.eye(3)
    offset = np.zeros(3)
    k = 0
    reaching = False
    while k < n_frames:
        if not reaching:
            length = int(rng.uniform(0.4, 1.5) * rate_hz)
            rotations[k : k + length] = rotation
            offsets[k : k + length] = offset
        else:
            duration_s = rng.uniform(0.3, 1.5)
            length = max(2, int(duration_s * rate_hz))
            duration_s = length / rate_hz
            path_mm = min(
                MAX_SPEED_MM_S * duration_s / _PEAK_SPEED,
                MAX_ACCEL_MM_S2 * duration_s**2 / _PEAK_ACCEL,
            )
            path_mm *= rng.uniform(0.5, 0.95) * 0.97  # the rest is the centripetal margin
            share = rng.uniform(0.5, 1.0)  # of the path budget that is translation
            direction = _unit(rng)
            if np.linalg.norm(offset) > 0.5 * _WORKSPACE_MM:
                # Head back towards the start so a long stream stays in the workspace.
                direction = -offset / np.linalg.norm(offset) + 0.3 * _unit(rng)
                direction /= np.linalg.norm(direction)
            move = direction * share * path_mm
            angle = (1.0 - share) * path_mm / r_max_mm
            axis = _unit(rng)
            tau = np.arange(1, length + 1) / length
            s = min_jerk(tau)
            for j, sj in enumerate(s[: n_frames - k]):
                rotations[k + j] = axis_angle(axis, angle * sj) @ rotation
                offsets[k + j] = offset + move * sj
            rotation = axis_angle(axis, angle) @ rotation
            offset = offset + move
        k += length
        reaching = not reaching
    return rotations, offsets


def hand_held_truth(rng: np.random.Generator, n_frames: int, rate_hz: float) -> FloatArray:
    """The paper's array carried by hand: ``p = R·g + centre + offset``, (n_frames, 4, 3) mm."""
    r_max = float(np.linalg.norm(PAPER_GEOMETRY_MM, axis=1).max())
    rotations, offsets = hand_held_poses(rng, n_frames, rate_hz, r_max)
    truth: FloatArray = (
        np.einsum("tij,nj->tni", rotations, PAPER_GEOMETRY_MM)
        + (PAPER_CENTRE_MM + offsets)[:, None, :]
    )
    return truth


def generate(
    seed: int = 0,
    duration_s: float = 60.0,
    rate_hz: float = 200.0,
    noise_std_mm: tuple[float, float, float] = PAPER_NOISE_STD_MM,
) -> Scenario:
    """A hand-held stream of ``round(duration_s · rate_hz)`` frames.

    Args:
        seed: seed of ``numpy.random.default_rng``; the trajectory is drawn first, then
            the noise, so the same seed gives the same bits.
        duration_s: length of the stream, s.
        rate_hz: frames per second.
        noise_std_mm: measurement noise standard deviation per axis (x, y, z), mm.
    """
    n_frames = max(1, round(duration_s * rate_hz))
    rng = np.random.default_rng(seed)
    truth = hand_held_truth(rng, n_frames, rate_hz)
    raw = measured(truth, rng, noise_std_mm)
    return Scenario(
        name="motion",
        rate_hz=rate_hz,
        fiducial_ids=np.arange(1, 5),
        geometry_mm=PAPER_GEOMETRY_MM,
        truth_mm=truth,
        raw_mm=raw,
        frame_sent=np.ones(n_frames, dtype=bool),
    )
