"""A slow drift: an array on a limb that settles, at 1–5 mm/s, between true stillness.

The equivalent of a real take (issue 14: an NDI Optotrak 3-marker cluster at 70 Hz
drifting at about 3 mm/s while a limb settles). The array (the paper's four fiducials,
or ``geometry_mm``) alternates still spells (1–4 s, exactly still) and drifts (3–8 s).
In a drift the centre moves along a slowly turning direction with a speed that rises
from zero to its peak and back on a smooth bump, ``v(τ) = V·sin²(πτ)``, and the array
turns a little about a random axis (the turn's share of any fiducial's speed is at
most ``TURN_SHARE``), so the velocity changes all the time, as a settling limb's does:
no constant-velocity model fits it for long. Each drift's peak speed ``V`` is drawn
uniformly from ``speed_mm_s`` (1–5 mm/s): the centre peaks at ``V − ω·r_max`` and no
fiducial is faster than ``V``; accelerations stay below ~15 mm/s².
``events`` holds ``("drift", first, end)`` per drift.

Noise: Gaussian, ``NOISE_STD_MM`` = 0.02 mm per axis (the low end of the 0.02–0.05 mm
of real takes; an Optotrak's is about that), with the service at its default
R = 0.15² mm². A position that followed the truth exactly would be 0.035 mm (3D RMS)
from the measurements at this noise; at 0.05 mm per axis it would be 0.087 mm.
"""

from __future__ import annotations

import math

import numpy as np

from .base import FloatArray, Scenario, measured
from .motion import axis_angle
from .paper import PAPER_CENTRE_MM, PAPER_GEOMETRY_MM

NOISE_STD_MM = (0.02, 0.02, 0.02)
SPEED_MM_S = (1.0, 5.0)
STILL_S = (1.0, 4.0)
DRIFT_S = (3.0, 8.0)
#: Largest share of a fiducial's peak speed that comes from the array's turn.
TURN_SHARE = 0.3
#: The drift's direction turns at most this fast, rad/s.
_DIRECTION_TURN_RAD_S = 0.5


def _unit(rng: np.random.Generator) -> FloatArray:
    v = rng.normal(size=3)
    unit: FloatArray = v / np.linalg.norm(v)
    return unit


def drift_poses(
    rng: np.random.Generator,
    n_frames: int,
    rate_hz: float,
    r_max_mm: float,
    speed_mm_s: tuple[float, float],
) -> tuple[FloatArray, FloatArray, list[tuple[str, int, int]]]:
    """Rotations (T, 3, 3), centre offsets (T, 3) mm and the drifts' spans."""
    dt = 1.0 / rate_hz
    rotations = np.empty((n_frames, 3, 3))
    offsets = np.empty((n_frames, 3))
    events: list[tuple[str, int, int]] = []
    rotation = np.eye(3)
    offset = np.zeros(3)
    k = 0
    drifting = False
    while k < n_frames:
        if not drifting:
            length = max(1, round(rng.uniform(*STILL_S) * rate_hz))
            rotations[k : k + length] = rotation
            offsets[k : k + length] = offset
        else:
            length = max(2, round(rng.uniform(*DRIFT_S) * rate_hz))
            peak = rng.uniform(*speed_mm_s)
            # The turn's angular speed at the peak, and the centre's share of the peak.
            omega_peak = TURN_SHARE * peak / r_max_mm * rng.uniform(0.0, 1.0)
            centre_peak = peak - omega_peak * r_max_mm
            axis = _unit(rng)
            direction = _unit(rng)
            bend = _unit(rng)  # the direction turns towards this one
            turn_rate = rng.uniform(-1.0, 1.0) * _DIRECTION_TURN_RAD_S
            n = min(length, n_frames - k)
            for j in range(n):
                # v(τ) = V sin²(πτ) over the drift, integrated frame by frame (midpoint).
                tau = (j + 0.5) / length
                bump = math.sin(math.pi * tau) ** 2
                heading = direction * math.cos(turn_rate * j * dt) + bend * math.sin(
                    turn_rate * j * dt
                )
                heading /= np.linalg.norm(heading)
                offset = offset + heading * centre_peak * bump * dt
                rotation = axis_angle(axis, omega_peak * bump * dt) @ rotation
                rotations[k + j] = rotation
                offsets[k + j] = offset
            events.append(("drift", k, k + n))
        k += length
        drifting = not drifting
    return rotations, offsets, events


def generate(
    seed: int = 0,
    duration_s: float = 60.0,
    rate_hz: float = 70.0,
    noise_std_mm: tuple[float, float, float] = NOISE_STD_MM,
    speed_mm_s: tuple[float, float] = SPEED_MM_S,
    geometry_mm: FloatArray | None = None,
) -> Scenario:
    """A drifting array for ``round(duration_s · rate_hz)`` frames.

    Args:
        seed: seed of ``numpy.random.default_rng``; the trajectory is drawn first,
            then the noise, so a seed gives the same bits.
        duration_s: length of the stream, s.
        rate_hz: frames per second (the real take's 70 by default).
        noise_std_mm: measurement noise standard deviation per axis, mm.
        speed_mm_s: range of each drift's peak fiducial speed, mm/s (``(3, 3)``: every
            drift peaks at 3 mm/s).
        geometry_mm: the array's fiducials about its centre, (N, 3) mm; None for the
            paper's.
    """
    geometry = PAPER_GEOMETRY_MM if geometry_mm is None else np.asarray(geometry_mm, dtype=float)
    n_frames = max(1, round(duration_s * rate_hz))
    rng = np.random.default_rng(seed)
    r_max = float(np.linalg.norm(geometry, axis=1).max())
    rotations, offsets, events = drift_poses(rng, n_frames, rate_hz, r_max, speed_mm_s)
    truth: FloatArray = (
        np.einsum("tij,nj->tni", rotations, geometry) + (PAPER_CENTRE_MM + offsets)[:, None, :]
    )
    raw = measured(truth, rng, noise_std_mm)
    return Scenario(
        name="drift",
        rate_hz=rate_hz,
        fiducial_ids=np.arange(1, geometry.shape[0] + 1),
        geometry_mm=geometry,
        truth_mm=truth,
        raw_mm=raw,
        frame_sent=np.ones(n_frames, dtype=bool),
        events=events,
    )
