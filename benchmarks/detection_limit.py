"""The statistical limit: false alarms per hour vs detection of a 0.3 mm z step within 25 frames.

A still fiducial with a perfectly known reference (the best case for any step test), noise
σ = 0.21 mm along z and 0.15 mm in x, y, 200 fps. Statistics (χ²-scale, 3 dof):
  window W: W·|mean of the last W whitened samples|²
  GLR:      max over n in [n_lo, n_hi] of n·|mean of the last n|² (growing window, onset unknown)
Alarm: 3 consecutive frames above h (the judge's confirm_frames). Detection: the alarm fires
at or before frame 25 of the step (its 25th frame: 23 step samples after the gated spike
frame; the judge counts the spike frame as frame 0 and the raise at index ≤ 25).

    python benchmarks/detection_limit.py     # a few minutes: 10 array-hours of noise per window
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


def alarms3(stat: FloatArray, h: float) -> int:
    """Alarms of ``stat`` (T,): episodes of 3 consecutive frames above ``h``."""
    a = stat > h
    run3 = a[2:] & a[1:-1] & a[:-2]
    # count rising edges of the 3-run indicator (one alarm per episode)
    return int((run3[1:] & ~run3[:-1]).sum() + run3[0])


def false_alarm_rates(
    lengths: list[int], hours_per_chunk: float, chunks: int, rng: np.random.Generator
) -> FloatArray:
    """False alarms per array-hour (4 fiducials) at each of ``LEVELS``, on pure noise."""
    T = int(hours_per_chunk * 3600 * 200)
    counts = np.zeros(len(LEVELS))
    for _ in range(chunks):
        x = rng.normal(size=(T, 3))
        s = np.nanmax(stats_windows(x, lengths), axis=1)
        s = np.nan_to_num(s, nan=0.0)
        for i, h in enumerate(LEVELS):
            counts[i] += alarms3(s, h)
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
) -> FloatArray:
    """Fraction of ``b`` mm steps along ``axis`` raised within ``deadline`` frames."""
    hits = np.zeros(len(LEVELS))
    for _ in range(runs):
        x = rng.normal(size=(pre + deadline + 1, 3))
        x[pre + 1 :, axis] += b / SIG[axis]  # frame pre is the (gated) spike: no sample
        x[pre] = 0.0
        s = np.nanmax(stats_windows(x, lengths), axis=1)[pre : pre + deadline + 1]
        s = np.nan_to_num(s, nan=0.0)
        for i, h in enumerate(LEVELS):
            a = s > h
            hits[i] += bool((a[2:] & a[1:-1] & a[:-2]).any())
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
