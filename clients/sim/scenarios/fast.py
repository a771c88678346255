"""Fast motion with heavy dropouts: a synthetic optical-tracker take of a swung rigid body.

The equivalent of a real marker-based motion-capture take (issue 14: an OptiTrack
4-marker rigid body at 120 Hz, up to 2.6 m/s, each marker missing in a quarter of the
frames, gaps of seconds). What is simulated, and why:

- **The body** (``FAST_GEOMETRY_MM``): four markers of a non-coplanar, asymmetric rigid
  body 60–130 mm across (the unique pairwise distances a motion-capture rigid body
  needs), about its centroid; ``geometry_mm`` takes another array (the paper's).
- **The motion**: pauses (the array truly still, 0.1–0.8 s) between moves. Each move
  carries the centre along a straight line and turns the body about a random axis, both
  on one minimum-jerk profile ``s(τ) = 10τ³ − 15τ⁴ + 6τ⁵``. One move in seven is a
  creep: 5–30 mm/s at its peak for 1–3 s (a slow repositioning while markers drop out,
  where the real take's false alarms were). The others peak at a speed drawn
  log-uniformly from 20 mm/s to ``max_speed_mm_s`` (3 m/s); half of them are swings, as
  short as keeps every marker within ``max_speed_mm_s`` and ``max_accel_mm_s2``
  (30 m/s²) and up to 1.5× that, half sweeps of 0.2–1.5 s. The bounds hold by
  construction: each move's peak speed and acceleration (centripetal part included) are
  evaluated on its unit profile and scale as 1/T and 1/T², and no move is shorter than
  they allow (a unit test checks them with finite differences on the frames). A move
  that would leave ``WORKSPACE_MM`` of the start heads back.
- **Dropouts**: each marker on its own alternates seen and missing spells, missing in
  ``dropout_fraction`` (25 %) of the frames on average after a 0.5 s lead-in. Missing
  spells are flickers (1–3 frames, half of them), short gaps (4–40 frames, 35 %) and
  long ones (41 frames up to ``max_gap_s``, 15 %): a long gap outlasts the service's
  ``lost_after_frames`` (0.33 s at 120 Hz), so the fiducial is dropped and re-acquired.
  Spells are recorded in ``events`` as ``("missing:ID", first, end)``.
- **Noise**: Gaussian, ``NOISE_STD_MM`` = 0.03 mm per axis, isotropic (the real takes'
  raw noise was 0.02–0.05 mm per axis; the service is configured with its default
  R = 0.15² mm², as in the measurement the issue reports). At this noise a filtered
  position's distance from the raw one is almost all lag.

- **Returns with a spike** (``return_spike_mm``, 0 by default): a marker coming out of
  an occlusion is often partly hidden for a frame, its centroid displaced. With it, on
  half the returns after a gap of ``SPIKE_AFTER_FRAMES`` or more, the first frame seen
  is displaced by that much in a random direction (``events``: ``("spike:ID", k,
  k + 1)``).

Every frame is sent (a marker the cameras lose is a null row, not a missing frame).
"""

from __future__ import annotations

import math

import numpy as np

from .base import BoolArray, FloatArray, Scenario, measured
from .motion import axis_angle, min_jerk

MAX_SPEED_MM_S = 3000.0
MAX_ACCEL_MM_S2 = 30000.0
#: Raw noise per axis, mm: the middle of the 0.02–0.05 mm of real takes.
NOISE_STD_MM = (0.03, 0.03, 0.03)
DROPOUT_FRACTION = 0.25
MAX_GAP_S = 2.0
#: Slowest target peak speed of a move, mm/s.
MIN_PEAK_SPEED_MM_S = 20.0
#: Share of the moves that are creeps, their peak speeds (mm/s) and durations (s).
CREEP_SHARE = 0.15
CREEP_SPEED_MM_S = (5.0, 30.0)
CREEP_S = (1.0, 3.0)
#: Moves keep the centre within this distance of where it started, mm.
WORKSPACE_MM = 600.0
#: Frames at the start with every marker seen (the tracker and the filters start).
LEAD_IN_S = 0.5
#: Gap after which a return may carry a spike (``return_spike_mm``), frames; and the
#: share of such returns that do.
SPIKE_AFTER_FRAMES = 4
SPIKE_SHARE = 0.5
#: Share of the bounds a move's computed peaks may use: the unit profile is sampled,
#: the frames fall between its samples.
BOUND_MARGIN = 0.97
#: Missing-spell kinds: (share, shortest, longest frames); the longest of the last is
#: ``max_gap_s`` at the stream's rate.
_FLICKER = (0.50, 1, 3)
_SHORT = (0.35, 4, 40)
_LONG_SHARE, _LONG_FIRST = 0.15, 41

#: A non-coplanar, asymmetric 4-marker body about its centroid, mm.
_BODY_MM = np.array(
    [
        [0.0, 0.0, 0.0],
        [110.0, 15.0, 0.0],
        [30.0, 85.0, 10.0],
        [60.0, 35.0, 55.0],
    ]
)
FAST_GEOMETRY_MM = _BODY_MM - _BODY_MM.mean(axis=0)
#: Where the body starts, mm (about 1.5 m in front of the cameras).
FAST_CENTRE_MM = np.array([0.0, 0.0, 1500.0])

# The unit minimum-jerk profile on a fine grid: s, ds/dτ, d²s/dτ².
_TAU = np.linspace(0.0, 1.0, 401)
_S = min_jerk(_TAU)
_DS = 30.0 * _TAU**2 * (1.0 - _TAU) ** 2
_DDS = 60.0 * _TAU * (1.0 - _TAU) * (1.0 - 2.0 * _TAU)


def _unit(rng: np.random.Generator) -> FloatArray:
    v = rng.normal(size=3)
    unit: FloatArray = v / np.linalg.norm(v)
    return unit


def _skew(k: FloatArray) -> FloatArray:
    return np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])


def unit_peaks(
    points_mm: FloatArray, move_mm: FloatArray, axis: FloatArray, angle_rad: float
) -> tuple[float, float]:
    """Peak speed and acceleration over ``points_mm`` (N, 3, about the centre) of a move
    of duration 1 s: the centre travels ``move_mm`` and the body turns ``angle_rad``
    about ``axis``, both on the minimum-jerk profile. A duration ``T`` divides them by
    ``T`` and ``T²``.
    """
    k = _skew(axis)
    peak_v = peak_a = 0.0
    for s, ds, dds in zip(_S.tolist(), _DS.tolist(), _DDS.tolist(), strict=True):
        rotated = points_mm @ axis_angle(axis, angle_rad * s).T
        # p(s) = R(φ s) g + c + D s:  dp/ds = φ K R g + D,  d²p/ds² = φ² K² R g
        dp = angle_rad * rotated @ k.T + move_mm
        ddp = angle_rad**2 * rotated @ (k @ k).T
        velocity = dp * ds
        accel = ddp * ds * ds + dp * dds
        peak_v = max(peak_v, float(np.linalg.norm(velocity, axis=1).max()))
        peak_a = max(peak_a, float(np.linalg.norm(accel, axis=1).max()))
    return peak_v, peak_a


def fast_poses(
    rng: np.random.Generator,
    n_frames: int,
    rate_hz: float,
    geometry_mm: FloatArray,
    max_speed_mm_s: float,
    max_accel_mm_s2: float,
) -> tuple[FloatArray, FloatArray]:
    """Rotations (T, 3, 3) and centre offsets (T, 3) mm of a pause/move sequence."""
    rotations = np.empty((n_frames, 3, 3))
    offsets = np.empty((n_frames, 3))
    rotation = np.eye(3)
    offset = np.zeros(3)
    r_max = float(np.linalg.norm(geometry_mm, axis=1).max())
    k = 0
    moving = False
    while k < n_frames:
        if not moving:
            length = max(1, int(rng.uniform(0.1, 0.8) * rate_hz))
            rotations[k : k + length] = rotation
            offsets[k : k + length] = offset
        else:
            kind = rng.uniform()
            if kind < CREEP_SHARE:
                # A creep: a slow, long repositioning, the array barely moving.
                peak = math.exp(rng.uniform(math.log(CREEP_SPEED_MM_S[0]),
                                            math.log(CREEP_SPEED_MM_S[1])))  # fmt: skip
                duration_s = rng.uniform(*CREEP_S)
            else:
                peak = math.exp(
                    rng.uniform(math.log(MIN_PEAK_SPEED_MM_S), math.log(max_speed_mm_s))
                )
                # A minimum-jerk move peaks at 1.875 L / T in speed and 5.77 L / T² in
                # acceleration, so at this peak speed it lasts at least what the
                # acceleration bound allows. Half the moves are swings near that bound, the
                # others sweeps of 0.2–1.5 s.
                shortest = 3.08 * peak / max_accel_mm_s2
                if kind < CREEP_SHARE + (1.0 - CREEP_SHARE) / 2:
                    duration_s = max(shortest, 0.2) * rng.uniform(1.0, 1.5)
                else:
                    duration_s = max(shortest, rng.uniform(0.2, 1.5))
            path_mm = peak * duration_s / 1.875
            share = rng.uniform(0.5, 1.0)  # of the path that is translation
            direction = _unit(rng)
            if np.linalg.norm(offset) > 0.5 * WORKSPACE_MM:
                direction = -offset / np.linalg.norm(offset) + 0.3 * _unit(rng)
                direction /= np.linalg.norm(direction)
            move = direction * share * path_mm
            angle = min((1.0 - share) * path_mm / r_max, math.pi)
            axis = _unit(rng)
            points = geometry_mm @ rotation.T
            unit_v, unit_a = unit_peaks(points, move, axis, angle)
            # The shortest duration within both bounds (speed ~ 1/T, acceleration ~ 1/T²).
            duration_s = max(
                duration_s,
                unit_v / (BOUND_MARGIN * max_speed_mm_s),
                math.sqrt(unit_a / (BOUND_MARGIN * max_accel_mm_s2)),
            )
            length = max(2, math.ceil(duration_s * rate_hz))
            tau = np.arange(1, length + 1) / (duration_s * rate_hz)
            s = min_jerk(np.minimum(tau, 1.0))
            for j, sj in enumerate(s[: n_frames - k].tolist()):
                rotations[k + j] = axis_angle(axis, angle * sj) @ rotation
                offsets[k + j] = offset + move * sj
            rotation = axis_angle(axis, angle) @ rotation
            offset = offset + move
        k += length
        moving = not moving
    return rotations, offsets


def dropout_mask(
    rng: np.random.Generator,
    n_frames: int,
    n_fiducials: int,
    rate_hz: float,
    fraction: float,
    max_gap_s: float,
) -> tuple[BoolArray, list[tuple[str, int, int]]]:
    """Which (frame, fiducial) are missing (T, N), and the spells as events.

    Each fiducial alternates seen spells (exponential, with the mean that makes the
    missing share ``fraction``) and missing spells of the three kinds in the module
    docstring, from ``LEAD_IN_S`` on.
    """
    missing = np.zeros((n_frames, n_fiducials), dtype=bool)
    events: list[tuple[str, int, int]] = []
    if fraction <= 0.0:
        return missing, events
    longest = max(_LONG_FIRST, round(max_gap_s * rate_hz))
    mean_gap = (
        _FLICKER[0] * (_FLICKER[1] + _FLICKER[2]) / 2
        + _SHORT[0] * (_SHORT[1] + _SHORT[2]) / 2
        + _LONG_SHARE * (_LONG_FIRST + longest) / 2
    )
    mean_seen = mean_gap * (1.0 - fraction) / fraction
    start = round(LEAD_IN_S * rate_hz)
    for row in range(n_fiducials):
        k = start + int(rng.exponential(mean_seen))
        while k < n_frames:
            kind = rng.uniform()
            if kind < _FLICKER[0]:
                n = int(rng.integers(_FLICKER[1], _FLICKER[2] + 1))
            elif kind < _FLICKER[0] + _SHORT[0]:
                n = int(rng.integers(_SHORT[1], _SHORT[2] + 1))
            else:
                n = int(rng.integers(_LONG_FIRST, longest + 1))
            end = min(n_frames, k + n)
            missing[k:end, row] = True
            events.append((f"missing:{row + 1}", k, end))
            k = end + 1 + int(rng.exponential(mean_seen))
    events.sort(key=lambda event: (event[1], event[0]))
    return missing, events


def generate(
    seed: int = 0,
    duration_s: float = 60.0,
    rate_hz: float = 120.0,
    noise_std_mm: tuple[float, float, float] = NOISE_STD_MM,
    max_speed_mm_s: float = MAX_SPEED_MM_S,
    max_accel_mm_s2: float = MAX_ACCEL_MM_S2,
    dropout_fraction: float = DROPOUT_FRACTION,
    max_gap_s: float = MAX_GAP_S,
    geometry_mm: FloatArray | None = None,
    return_spike_mm: float = 0.0,
) -> Scenario:
    """A fast, dropout-ridden stream of ``round(duration_s · rate_hz)`` frames.

    Args:
        seed: seed of ``numpy.random.default_rng``; drawn in order: trajectory,
            dropouts, noise, so a seed gives the same bits.
        duration_s: length of the stream, s.
        rate_hz: frames per second (the real take's 120 by default).
        noise_std_mm: measurement noise standard deviation per axis, mm.
        max_speed_mm_s: no marker moves faster, mm/s (5000 with 1e5 below: motion past
            the service's model, like an arm in racing propulsion).
        max_accel_mm_s2: no marker accelerates more, mm/s².
        dropout_fraction: each marker's average share of missing frames, [0, 1).
        max_gap_s: longest missing spell, s.
        geometry_mm: the body's markers about its centre, (N, 3) mm; None for
            ``FAST_GEOMETRY_MM``.
        return_spike_mm: size of the spike on returns (module docstring), mm; drawn
            after the noise, so a seed's stream is otherwise the same.
    """
    if not 0.0 <= dropout_fraction < 1.0:
        raise ValueError(f"dropout_fraction must be in [0, 1), got {dropout_fraction}")
    geometry = FAST_GEOMETRY_MM if geometry_mm is None else np.asarray(geometry_mm, dtype=float)
    n_frames = max(1, round(duration_s * rate_hz))
    rng = np.random.default_rng(seed)
    rotations, offsets = fast_poses(
        rng, n_frames, rate_hz, geometry, max_speed_mm_s, max_accel_mm_s2
    )
    truth: FloatArray = (
        np.einsum("tij,nj->tni", rotations, geometry) + (FAST_CENTRE_MM + offsets)[:, None, :]
    )
    missing, events = dropout_mask(
        rng, n_frames, geometry.shape[0], rate_hz, dropout_fraction, max_gap_s
    )
    raw = measured(truth, rng, noise_std_mm)
    raw[missing] = np.nan
    if return_spike_mm > 0.0:
        spikes = []
        for label, first, end in events:
            row = int(label.split(":")[1]) - 1
            if end - first >= SPIKE_AFTER_FRAMES and end < n_frames and rng.uniform() < SPIKE_SHARE:
                raw[end, row] += return_spike_mm * _unit(rng)
                spikes.append((f"spike:{row + 1}", end, end + 1))
        events = sorted(events + spikes, key=lambda event: (event[1], event[0]))
    return Scenario(
        name="fast",
        rate_hz=rate_hz,
        fiducial_ids=np.arange(1, geometry.shape[0] + 1),
        geometry_mm=geometry,
        truth_mm=truth,
        raw_mm=raw,
        frame_sent=np.ones(n_frames, dtype=bool),
        events=events,
    )
