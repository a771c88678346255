"""A translucent cover over one fiducial, like the paper's third experiment.

A drop of blood or a drape over a marker does not hide it: the tracker still sees it,
but refracted, so its measured position jumps by a small step (default 0.5 mm, in a
random direction) for as long as the cover stays, and by a few millimetres for a single
frame while the cover is being put on and taken off. The array is either still (the
paper's start pose) or hand-held (the ``motion`` scenario's trajectory).

``events`` holds ``("occluded:ID", first, end)``: the step applies to frames
``first … end − 1``; the placement spike is on frame ``first`` and the removal spike on
frame ``end``. With ``hidden=True`` the fiducial is simply not seen over the same span
(no step, no spikes; the label is then ``"missing:ID"``), the reconstruction case.
"""

from __future__ import annotations

import numpy as np

from .base import PAPER_NOISE_STD_MM, FloatArray, Scenario, measured
from .motion import hand_held_poses, hand_held_truth
from .paper import PAPER_CENTRE_MM, PAPER_FIDUCIALS_MM, PAPER_GEOMETRY_MM


def _unit(rng: np.random.Generator) -> FloatArray:
    v = rng.normal(size=3)
    unit: FloatArray = v / np.linalg.norm(v)
    return unit


def generate(
    seed: int = 0,
    duration_s: float = 6.0,
    rate_hz: float = 200.0,
    noise_std_mm: tuple[float, float, float] = PAPER_NOISE_STD_MM,
    fiducial: int = 1,
    shift_mm: float = 0.5,
    direction: tuple[float, float, float] | None = None,
    start_s: float = 2.0,
    cover_s: float = 2.0,
    spike_mm: float = 4.0,
    moving: bool = False,
    hidden: bool = False,
    geometry_mm: FloatArray | None = None,
) -> Scenario:
    """A stream with fiducial ``fiducial`` covered from ``start_s`` for ``cover_s`` seconds.

    Args:
        seed: seed of ``numpy.random.default_rng``; drawn in order: trajectory (if
            moving), step direction, spike directions, noise.
        duration_s: length of the stream, s.
        rate_hz: frames per second.
        noise_std_mm: measurement noise standard deviation per axis (x, y, z), mm.
        fiducial: wire id of the covered fiducial (the paper's 1 to 4).
        shift_mm: size of the step while covered, mm.
        direction: the step's direction in the tracker frame (normalised here), or None
            for a random one.
        start_s: when the cover is put on, s from the first frame.
        cover_s: how long it stays, s.
        spike_mm: size of the one-frame spikes at placement and removal, mm (0 for none).
        moving: hand-held array instead of a still one.
        hidden: the fiducial is not seen at all during the span (instead of shifted).
        geometry_mm: another array's four fiducials about its centre, (4, 3) mm, placed
            at the paper's centre (still) or carried by the same hand (moving); None for
            the paper's array. Drawn in the same order, so a seed gives the same
            trajectory, step and noise whatever the geometry.
    """
    n_frames = max(1, round(duration_s * rate_hz))
    ids = np.arange(1, 5)
    if fiducial not in ids:
        raise ValueError(f"fiducial must be one of {ids.tolist()}, got {fiducial}")
    row = int(fiducial) - 1
    rng = np.random.default_rng(seed)
    if geometry_mm is None:
        geometry = PAPER_GEOMETRY_MM
        if moving:
            truth = hand_held_truth(rng, n_frames, rate_hz)
        else:
            truth = np.broadcast_to(PAPER_FIDUCIALS_MM, (n_frames, 4, 3)).copy()
    else:
        geometry = np.asarray(geometry_mm, dtype=float)
        if geometry.shape != (4, 3):
            raise ValueError(f"geometry_mm must have shape (4, 3), got {geometry.shape}")
        if moving:
            r_max = float(np.linalg.norm(geometry, axis=1).max())
            rotations, offsets = hand_held_poses(rng, n_frames, rate_hz, r_max)
            truth = (
                np.einsum("tij,nj->tni", rotations, geometry)
                + (PAPER_CENTRE_MM + offsets)[:, None, :]
            )
        else:
            truth = np.broadcast_to(geometry + PAPER_CENTRE_MM, (n_frames, 4, 3)).copy()
    step_dir = _unit(rng) if direction is None else np.asarray(direction, float)
    step_dir = step_dir / np.linalg.norm(step_dir)
    spikes = np.stack([_unit(rng), _unit(rng)]) * spike_mm
    raw = measured(truth, rng, noise_std_mm)

    first = min(n_frames, round(start_s * rate_hz))
    end = min(n_frames, first + round(cover_s * rate_hz))
    if hidden:
        raw[first:end, row] = np.nan
        label = f"missing:{fiducial}"
    else:
        raw[first:end, row] += shift_mm * step_dir
        if spike_mm > 0.0:
            if first < n_frames:
                raw[first, row] += spikes[0]
            if end < n_frames:
                raw[end, row] += spikes[1]
        label = f"occluded:{fiducial}"
    return Scenario(
        name="occlusion",
        rate_hz=rate_hz,
        fiducial_ids=ids,
        geometry_mm=geometry,
        truth_mm=truth,
        raw_mm=raw,
        frame_sent=np.ones(n_frames, dtype=bool),
        events=[(label, first, end)],
    )
