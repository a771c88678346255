"""The statistical limit: false alarms per hour vs detection of a 0.3 mm z step within 25 frames.

A still fiducial with a perfectly known reference (the best case for any step test), noise
σ = 0.21 mm along z and 0.15 mm in x, y, 200 fps. Statistics (χ²-scale, 3 dof):
  window W: W·|mean of the last W whitened samples|²
  GLR:      max over n in [n_lo, n_hi] of n·|mean of the last n|² (growing window, onset unknown)
Alarm: 3 consecutive frames above h (the judge's confirm_frames). Detection: the alarm fires
at or before frame 25 of the step (its 25th frame: 23 step samples after the gated spike
frame; the judge counts the spike frame as frame 0 and the raise at index ≤ 25).

    python benchmarks/detection_limit.py     # a few minutes: 10 array-hours of noise per window

The last two tables are the shipped step test's case: the still filter's reference
(σ_ref,z ≈ 0.03 mm) and 3 or 8 frames to confirm (``step_confirm_frames``).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

#: Noise per axis, mm.
SIG = np.array([0.15, 0.15, 0.21])
LEVELS = (20.0, 25.0, 30.0, 35.0, 40.0)


def stats_windows(x: FloatArray, lengths: list[int]) -> FloatArray:
    """x (T, 3) whitened; returns (T, len(lengths)) window statistics (NaN before full)."""
    c = np.concatenate([np.zeros((1, 3)), np.cumsum(x, axis=0)])
    T = x.shape[0]
    out = np.full((T, len(lengths)), np.nan)
    for i, n in enumerate(lengths):
        s = c[n:] - c[:-n]  # sums over windows ending at n-1 .. T-1
        out[n - 1 :, i] = (s**2).sum(axis=1) / n
    return out


def alarms3(stat: FloatArray, h: float, confirm: int = 3) -> int:
    """Alarms of ``stat`` (T,): episodes of ``confirm`` consecutive frames above ``h``."""
    run3 = _runs(stat > h, confirm)
    # count rising edges of the run indicator (one alarm per episode)
    return int((run3[1:] & ~run3[:-1]).sum() + run3[0])


def _runs(above: NDArray[np.bool_], confirm: int) -> NDArray[np.bool_]:
    """Where ``confirm`` consecutive entries of ``above`` end (length T − confirm + 1)."""
    out = above[confirm - 1 :].copy()
    for lag in range(1, confirm):
        out &= above[confirm - 1 - lag : above.shape[0] - lag]
    return out


def false_alarm_rates(
    lengths: list[int],
    hours_per_chunk: float,
    chunks: int,
    rng: np.random.Generator,
    confirm: int = 3,
) -> FloatArray:
    """False alarms per array-hour (4 fiducials) at each of ``LEVELS``, on pure noise,
    an alarm being ``confirm`` consecutive frames above the level."""
    T = int(hours_per_chunk * 3600 * 200)
    counts = np.zeros(len(LEVELS))
    for _ in range(chunks):
        x = rng.normal(size=(T, 3))
        s = np.nanmax(stats_windows(x, lengths), axis=1)
        s = np.nan_to_num(s, nan=0.0)
        for i, h in enumerate(LEVELS):
            counts[i] += alarms3(s, h, confirm)
    fid_hours = hours_per_chunk * chunks
    rates: FloatArray = counts / fid_hours * 4  # per array-hour (4 fiducials)
    return rates


def detection(
    lengths: list[int],
    runs: int,
    rng: np.random.Generator,
    b: float = 0.3,
    axis: int = 2,
    pre: int = 80,
    deadline: int = 25,
    confirm: int = 3,
    ref_std_mm: float = 0.0,
) -> FloatArray:
    """Fraction of ``b`` mm steps along ``axis`` raised within ``deadline`` frames.

    ``ref_std_mm``: the reference's own error per axis (the service's still filter,
    ≈ 0.03 mm along z after 2 s): a constant offset of the run, and the statistic is
    normalised by the window's variance plus its variance, as ``occlusion.StepTest``'s.
    """
    hits = np.zeros(len(LEVELS))
    window = max(lengths)
    # Per axis: the whitened scale's inflation by the reference's variance (full window).
    inflate = np.sqrt(1.0 + window * (ref_std_mm / SIG) ** 2)
    for _ in range(runs):
        x = rng.normal(size=(pre + deadline + 1, 3))
        x += rng.normal(size=3) * ref_std_mm / SIG  # the reference error, in every sample
        x /= inflate
        x[pre + 1 :, axis] += b / SIG[axis] / inflate[axis]  # frame pre is the spike: no sample
        x[pre] = 0.0
        s = np.nanmax(stats_windows(x, lengths), axis=1)[pre : pre + deadline + 1]
        s = np.nan_to_num(s, nan=0.0)
        for i, h in enumerate(LEVELS):
            hits[i] += bool(_runs(s > h, confirm).any())
    fractions: FloatArray = hits / runs
    return fractions


if __name__ == "__main__":
    rng = np.random.default_rng(0)
    for name, lengths in (
        ("window 20", [20]),
        ("window 23", [23]),
        ("GLR n=5..60", list(range(5, 61))),
    ):
        chunks, hpc = (40, 1.0) if len(lengths) == 1 else (6, 0.5)
        fa = false_alarm_rates(lengths, hpc, chunks, rng)
        det = detection(lengths, 2000, rng)
        print(f"{name:12s} ({hpc * chunks:.0f} fiducial-hours of noise, 2000 steps)")
        for h, f, d in zip(LEVELS, fa, det, strict=True):
            print(
                f"   h = {h:4.0f}: false alarms {f:8.3f} per array-hour, "
                f"0.3 mm z step raised within 25 frames {d:.2f}"
            )
    # The service's step test as shipped: a 20-frame window, the still filter's reference
    # (σ_ref,z ≈ 0.03 mm), and 8 frames to confirm a candidate only it names.
    for confirm in (3, 8):
        fa = false_alarm_rates([20], 1.0, 40, rng, confirm)
        perfect = detection([20], 2000, rng, confirm=confirm)
        service = detection([20], 2000, rng, confirm=confirm, ref_std_mm=0.03)
        print(f"window 20, {confirm} frames to confirm (40 fiducial-hours, 2000 steps)")
        for h, f, d, e in zip(LEVELS, fa, perfect, service, strict=True):
            print(
                f"   h = {h:4.0f}: false alarms {f:8.3f} per array-hour, 0.3 mm z step "
                f"within 25 frames {d:.2f} (perfect reference), {e:.2f} (σ_ref 0.03 mm)"
            )
