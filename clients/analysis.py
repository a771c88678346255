"""The report's numbers: pure functions of numpy arrays (no I/O, no clock).

Shapes: T frames, N fiducials, 3 axes (x, y, z); positions in mm, times in ns.
NaN marks a position that was not there (not seen, lost, or a frame not received).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
AXES = ("x", "y", "z")


def match_by_seq(seq_a: IntArray, seq_b: IntArray) -> tuple[IntArray, IntArray]:
    """Indices ``(ia, ib)`` with ``seq_a[ia] == seq_b[ib]``, in increasing seq.

    Both inputs must be strictly increasing (one row per seq).
    """
    _, ia, ib = np.intersect1d(seq_a, seq_b, assume_unique=True, return_indices=True)
    return ia.astype(np.int64), ib.astype(np.int64)


@dataclass(frozen=True)
class ErrorCell:
    """One fiducial and axis of the paper's table (mm²; ``n`` = samples used)."""

    raw_mse: float
    filtered_mse: float
    raw_error_var: float
    filtered_error_var: float
    ratio: float
    n: int


def _mse_and_var(err: FloatArray) -> tuple[float, float]:
    """Mean of err² and variance of err (population, ddof=0) over the finite samples."""
    finite = err[np.isfinite(err)]
    if finite.size == 0:
        return math.nan, math.nan
    return float(np.mean(finite * finite)), float(np.var(finite))


def error_table(
    raw_mm: FloatArray, filtered_mm: FloatArray, truth_mm: FloatArray
) -> list[list[ErrorCell]]:
    """The paper's table, ``table[fiducial][axis]``, from aligned (T, N, 3) arrays.

    A sample counts where raw, filtered and truth are all finite, so both columns are
    averaged over the same frames and their ratio compares like with like. The error
    variance is the population variance of the error (MSE = variance + bias²).
    """
    both = np.isfinite(raw_mm) & np.isfinite(filtered_mm) & np.isfinite(truth_mm)
    raw_err = np.where(both, raw_mm - truth_mm, np.nan)
    filtered_err = np.where(both, filtered_mm - truth_mm, np.nan)
    table: list[list[ErrorCell]] = []
    for i in range(truth_mm.shape[1]):
        row = []
        for axis in range(3):
            raw_mse, raw_var = _mse_and_var(raw_err[:, i, axis])
            filt_mse, filt_var = _mse_and_var(filtered_err[:, i, axis])
            ratio = raw_mse / filt_mse if filt_mse > 0 else math.nan
            n = int(np.count_nonzero(both[:, i, axis]))
            row.append(ErrorCell(raw_mse, filt_mse, raw_var, filt_var, ratio, n))
        table.append(row)
    return table


def mean_over_fiducials(table: list[list[ErrorCell]], field: str) -> list[float]:
    """Per axis, the mean of one ErrorCell ``field`` over the fiducials that have it."""
    out = []
    for axis in range(3):
        values = [getattr(row[axis], field) for row in table]
        finite = [v for v in values if math.isfinite(v)]
        out.append(sum(finite) / len(finite) if finite else math.nan)
    return out


def percentiles(values: NDArray[np.float64] | IntArray) -> dict[str, float]:
    """``{n, p50, p90, p99, max}`` of ``values`` (NaN statistics when empty)."""
    data = np.asarray(values, dtype=np.float64)
    if data.size == 0:
        return {"n": 0, "p50": math.nan, "p90": math.nan, "p99": math.nan, "max": math.nan}
    p50, p90, p99 = np.percentile(data, [50, 90, 99])
    return {
        "n": int(data.size),
        "p50": float(p50),
        "p90": float(p90),
        "p99": float(p99),
        "max": float(data.max()),
    }


def seq_gaps(seq: IntArray) -> list[tuple[int, int]]:
    """Runs of missing seq numbers ``(first_missing, last_missing)`` in a sorted unique ``seq``."""
    if seq.size < 2:
        return []
    jumps = np.flatnonzero(np.diff(seq) > 1)
    return [(int(seq[j]) + 1, int(seq[j + 1]) - 1) for j in jumps]


def unanswered(raw_seq: IntArray, filtered_seq: IntArray) -> IntArray:
    """Raw seqs with no filtered frame of the same seq: frames the service rejected (or lost)."""
    return np.setdiff1d(raw_seq, filtered_seq, assume_unique=True).astype(np.int64)


@dataclass(frozen=True)
class AlertEpisode:
    """One alert from raise to clear. ``cleared_*`` is None while still active at the end;
    ``raised_*`` is None for a clear whose raise came before the recording started."""

    kind: str
    fiducial: int | None
    raised_seq: int | None
    raised_t_ns: int | None
    cleared_seq: int | None
    cleared_t_ns: int | None
    severity: str
    value: float | None

    @property
    def duration_s(self) -> float | None:
        """Raise to clear in seconds of the tracker clock, if both ends were recorded."""
        if self.raised_t_ns is None or self.cleared_t_ns is None:
            return None
        return (self.cleared_t_ns - self.raised_t_ns) / 1e9

    @property
    def duration_frames(self) -> int | None:
        """Raise to clear in frames (seq difference), if both ends were recorded."""
        if self.raised_seq is None or self.cleared_seq is None:
            return None
        return self.cleared_seq - self.raised_seq


@dataclass(frozen=True)
class AlertEvent:
    """The fields of one alert message that pairing needs."""

    kind: str
    fiducial: int | None
    seq: int
    t_ns: int
    active: bool
    severity: str = "warning"
    value: float | None = None


def alert_episodes(events: Sequence[AlertEvent]) -> list[AlertEpisode]:
    """Pair raises with clears per (kind, fiducial), in the order given (arrival order).

    A repeated raise while already active is the same episode (alerts are edge-triggered,
    so a repeat is a duplicate message); episodes come out sorted by their first seq.
    """
    open_: dict[tuple[str, int | None], AlertEvent] = {}
    episodes: list[AlertEpisode] = []
    for ev in events:
        slot = (ev.kind, ev.fiducial)
        if ev.active:
            open_.setdefault(slot, ev)
            continue
        raised = open_.pop(slot, None)
        episodes.append(
            AlertEpisode(
                ev.kind,
                ev.fiducial,
                None if raised is None else raised.seq,
                None if raised is None else raised.t_ns,
                ev.seq,
                ev.t_ns,
                ev.severity if raised is None else raised.severity,
                ev.value if raised is None else raised.value,
            )
        )
    for raised in open_.values():
        episodes.append(
            AlertEpisode(
                raised.kind,
                raised.fiducial,
                raised.seq,
                raised.t_ns,
                None,
                None,
                raised.severity,
                raised.value,
            )
        )
    return sorted(
        episodes, key=lambda e: e.raised_seq if e.raised_seq is not None else e.cleared_seq or 0
    )


# -- noise calibration -------------------------------------------------------------------

#: Standard normal quantile of 0.975, for two-sided 95 % intervals.
Z_975 = 1.959963984540054


def chi2_quantile(p_z: float, dof: int) -> float:
    """Wilson–Hilferty approximation of the chi-square quantile at normal quantile ``p_z``.

    χ²_p(k) ≈ k (1 − 2/(9k) + z_p √(2/(9k)))³; its relative error is below 1e-3 for
    k ≥ 30, far under the sampling error of any recording long enough to calibrate on
    (numpy has no chi-square quantile and scipy is not a dependency).
    """
    c = 2.0 / (9.0 * dof)
    return dof * (1.0 - c + p_z * math.sqrt(c)) ** 3


@dataclass(frozen=True)
class NoiseEstimate:
    """R per axis from a still recording (all arrays shape (3,), x/y/z).

    Attributes:
        var_mm2: pooled variance of each fiducial's positions about its own mean.
        ci95_mm2: its 95 % interval, shape (3, 2), from the chi-square distribution.
        dof: degrees of freedom per axis (samples minus one mean per fiducial).
        diff_var_mm2: half the mean squared frame-to-frame difference: also σ² for white
            noise, but blind to slow drift, so it stays right when the array moved.
        drift_mm: largest peak-to-peak spread of block means over the fiducials.
        drift_limit_mm: the spread above which the array is called not still.
        still: no axis of any fiducial drifted beyond its limit.
    """

    var_mm2: FloatArray
    ci95_mm2: FloatArray
    dof: IntArray
    diff_var_mm2: FloatArray
    drift_mm: FloatArray
    drift_limit_mm: FloatArray
    still: bool

    @property
    def std_mm(self) -> FloatArray:
        """Noise standard deviation per axis (mm)."""
        return np.sqrt(self.var_mm2)

    @property
    def recommended_r_mm2(self) -> FloatArray:
        """The variance to configure: about the mean if still, else the drift-blind one."""
        return self.var_mm2 if self.still else self.diff_var_mm2


def estimate_noise(xyz_mm: FloatArray, n_blocks: int = 10) -> NoiseEstimate:
    """Estimate the per-axis measurement noise of a still array from raw ``xyz_mm`` (T, N, 3).

    Stillness: each fiducial's samples are cut into ``n_blocks`` consecutive blocks; a
    still array's block means scatter by σ/√m (m samples a block), so the array is called
    not still when any fiducial's block means spread (max − min) by more than
    max(σ, 6σ/√m): more than the noise itself, and beyond what chance gives (for 10
    blocks the range exceeds 6 standard errors with probability about 1e-3).
    """
    ss = np.zeros(3)
    dof = np.zeros(3, dtype=np.int64)
    diff_ss = np.zeros(3)
    diff_n = np.zeros(3, dtype=np.int64)
    steps = np.diff(xyz_mm, axis=0)  # NaN where either frame lacks the fiducial
    for axis in range(3):
        for i in range(xyz_mm.shape[1]):
            v = xyz_mm[:, i, axis]
            v = v[np.isfinite(v)]
            if v.size >= 2:
                ss[axis] += float(np.sum((v - v.mean()) ** 2))
                dof[axis] += v.size - 1
            d = steps[:, i, axis]
            d = d[np.isfinite(d)]
            diff_ss[axis] += float(np.sum(d * d))
            diff_n[axis] += d.size
    if np.any(dof < 30) or np.any(diff_n == 0):
        raise ValueError("too few samples to estimate the noise (need at least 30 per axis)")
    var = ss / dof
    diff_var = diff_ss / (2.0 * diff_n)
    ci = np.array(
        [
            [k * s / chi2_quantile(Z_975, int(k)), k * s / chi2_quantile(-Z_975, int(k))]
            for k, s in zip(dof, var, strict=True)
        ]
    )
    drift = np.zeros(3)
    limit = np.zeros(3)
    sigma = np.sqrt(diff_var)
    still = True
    for axis in range(3):
        for i in range(xyz_mm.shape[1]):
            v = xyz_mm[:, i, axis]
            v = v[np.isfinite(v)]
            if v.size < 2 * n_blocks:
                continue
            blocks = np.array_split(v, n_blocks)
            means = np.array([b.mean() for b in blocks])
            m = min(b.size for b in blocks)
            spread = float(means.max() - means.min())
            allowed = float(max(sigma[axis], 6.0 * sigma[axis] / math.sqrt(m)))
            # Report the fiducial that came closest to (or went furthest past) its limit.
            if limit[axis] == 0.0 or spread / allowed > drift[axis] / limit[axis]:
                drift[axis], limit[axis] = spread, allowed
            still = still and spread <= allowed
    return NoiseEstimate(var, ci, dof, diff_var, drift, limit, still)
