"""Reproduce Table 1 of the paper (simulated array): MSE and error variance per cell.

Usage::

    .venv/bin/python benchmarks/paper_table.py [--seeds 100] [--json]

For each seed, ``kf_clients.sim.scenarios.paper.generate(seed)`` draws the paper's
dataset (4 fiducials, 1000 frames at 200 fps, noise std 0.15/0.15/0.21 mm); the paper's
filter runs over it with R = diag(0.15², 0.15², 0.21²) mm², P0 = I and two readings of
its process noise:

* ``Q = 1e-6·I`` ("variance 0.001 mm²" read as a standard deviation), the reading whose
  numbers match the paper's;
* ``Q = 1e-3·I``, the literal reading.

The first 100 frames (burn-in) are left out, as in the paper. Each of the 12 cells
(fiducial × axis; 24 numbers with the raw and the filtered MSE) gets the median and
inter-quartile range over seeds of the raw and filtered MSE and error variance (the
variance of the error over the frames), printed beside the paper's own value.

All seeds run through one ``FilterBank`` of 4 × seeds fiducials: they share their
history, hence their covariance, so this is the same arithmetic as one bank per seed.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np
from numpy.typing import NDArray

from kf_clients.sim.scenarios.paper import BURN_IN_FRAMES, PAPER_TABLE, generate
from kf_service.core import FilterBank, PaperNoise

FloatArray = NDArray[np.float64]

#: R = the simulated noise's variance per axis, mm²: the squares of the standard
#: deviations 0.15, 0.15, 0.21 mm of ``scenarios.base.PAPER_NOISE_STD_MM``.
R_MM2: FloatArray = np.array([0.15**2, 0.15**2, 0.21**2]).round(12)
P0_DIAG = (1.0, 1.0, 1.0)
READINGS = {"matching": 1e-6, "literal": 1e-3}  # name -> q of Q = q·I
AXES = "XYZ"


def filter_all(raw_mm: FloatArray, q: float, r_mm2: FloatArray, rate_hz: float) -> FloatArray:
    """Filtered positions of every seed's fiducials, like ``raw_mm``: (S, T, 4, 3), mm."""
    n_seeds, n_frames, n_fid, _ = raw_mm.shape
    bank = FilterBank(n_seeds * n_fid, PaperNoise(q), r_mm2, P0_DIAG)
    # Frame-major, every seed's fiducials side by side: (T, S·4, 3).
    frames = raw_mm.transpose(1, 0, 2, 3).reshape(n_frames, n_seeds * n_fid, 3)
    out = np.empty_like(frames)
    for k in range(n_frames):
        out[k] = bank.step(frames[k], 1.0 / rate_hz).position_mm
    filtered: FloatArray = out.reshape(n_frames, n_seeds, n_fid, 3).transpose(1, 0, 2, 3)
    return filtered


def error_stats(estimate_mm: FloatArray, truth_mm: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Per seed and cell, after burn-in: MSE and error variance, each (S, 4, 3), mm²."""
    error = (estimate_mm - truth_mm)[:, BURN_IN_FRAMES:]
    mse: FloatArray = np.mean(error * error, axis=1)
    variance: FloatArray = np.var(error, axis=1)
    return mse, variance


def summarise(values: FloatArray) -> dict[str, list[list[float]]]:
    """Median, 25th and 75th percentiles over seeds of an (S, 4, 3) array."""
    q25, median, q75 = np.percentile(values, [25.0, 50.0, 75.0], axis=0)
    return {"median": median.tolist(), "q25": q25.tolist(), "q75": q75.tolist()}


def compute(n_seeds: int, first_seed: int, r_mm2: FloatArray = R_MM2) -> dict[str, object]:
    """Every statistic of the table, as plain lists (fiducial-major, then axis)."""
    scenarios = [generate(seed) for seed in range(first_seed, first_seed + n_seeds)]
    raw = np.stack([s.raw_mm for s in scenarios])
    truth = np.stack([s.truth_mm for s in scenarios])
    rate_hz = scenarios[0].rate_hz
    raw_mse, raw_var = error_stats(raw, truth)
    stats: dict[str, object] = {
        "seeds": [first_seed, first_seed + n_seeds - 1],
        "burn_in_frames": BURN_IN_FRAMES,
        "frames": int(raw.shape[1]),
        "r_mm2": np.asarray(r_mm2).tolist(),
        "raw": {"mse": summarise(raw_mse), "error_variance": summarise(raw_var)},
    }
    paper = np.array([[PAPER_TABLE[(f + 1, a)] for a in AXES] for f in range(4)])  # (4, 3, 4)
    for name, q in READINGS.items():
        kf_mse, kf_var = error_stats(filter_all(raw, q, r_mm2, rate_hz), truth)
        stats[name] = {
            "q": q,
            "mse": summarise(kf_mse),
            "error_variance": summarise(kf_var),
            # Where the paper's single run falls among our seeds: the share of seeds
            # below its value, per cell (0.5 = our median).
            "paper_rank": {
                "mse": np.mean(kf_mse < paper[..., 1], axis=0).tolist(),
                "error_variance": np.mean(kf_var < paper[..., 3], axis=0).tolist(),
            },
            # Mean over the 12 cells of each seed, then the median over seeds.
            "cell_mean_mse_median": float(np.median(kf_mse.mean(axis=(1, 2)))),
        }
    stats["raw_cell_mean_mse_median"] = float(np.median(raw_mse.mean(axis=(1, 2))))
    stats["paper"] = {f"{f}{a}": list(v) for (f, a), v in PAPER_TABLE.items()}
    stats["paper_cell_mean"] = {
        "raw_mse": float(np.mean([v[0] for v in PAPER_TABLE.values()])),
        "kf_mse": float(np.mean([v[1] for v in PAPER_TABLE.values()])),
    }
    return stats


def _cell(summary: object, f: int, a: int) -> str:
    assert isinstance(summary, dict)
    med, lo, hi = (summary[k][f][a] for k in ("median", "q25", "q75"))
    return f"{med:.2e} [{lo:.2e}, {hi:.2e}]"


def markdown(stats: dict[str, object]) -> str:
    """The two tables (MSE, error variance) and the averages over cells, in Markdown."""
    raw, matching, literal = (stats[k] for k in ("raw", "matching", "literal"))
    assert isinstance(raw, dict) and isinstance(matching, dict) and isinstance(literal, dict)
    lines = []
    for measure, paper_raw, paper_kf, title in (
        ("mse", 0, 1, "MSE (mm²)"),
        ("error_variance", 2, 3, "Error variance (mm²)"),
    ):
        lines += [
            f"**{title}**: the paper's value, our median [inter-quartile range] over "
            "seeds, and the share of our seeds below the paper's value",
            "",
            "| cell | paper raw | raw | paper KF | KF, Q = 1e-6·I (matching) "
            "| paper's rank (matching) | KF, Q = 1e-3·I (literal) |",
            "|---|---:|---:|---:|---:|---:|---:|",
        ]
        for f in range(4):
            for a, axis in enumerate(AXES):
                paper = PAPER_TABLE[(f + 1, axis)]
                lines.append(
                    f"| {f + 1} {axis} | {paper[paper_raw]:.3g} | {_cell(raw[measure], f, a)} "
                    f"| {paper[paper_kf]:.3g} | {_cell(matching[measure], f, a)} "
                    f"| {100 * matching['paper_rank'][measure][f][a]:.0f} % "
                    f"| {_cell(literal[measure], f, a)} |"
                )
        lines.append("")
    paper_mean = stats["paper_cell_mean"]
    assert isinstance(paper_mean, dict)
    lines += [
        "**Mean over the 12 fiducial × axis cells** (median over seeds of each seed's mean): "
        f"raw {stats['raw_cell_mean_mse_median']:.2e} (paper {paper_mean['raw_mse']:.2e}); "
        f"KF matching {matching['cell_mean_mse_median']:.2e}, "
        f"literal {literal['cell_mean_mse_median']:.2e} (paper {paper_mean['kf_mse']:.2e}) mm².",
    ]
    seeds, r_mm2 = stats["seeds"], stats["r_mm2"]
    assert isinstance(seeds, list) and isinstance(r_mm2, list)
    r_text = ", ".join(f"{r:g}" for r in r_mm2)
    lines.append(
        f"\nSeeds {seeds[0]}–{seeds[1]}, {stats['frames']} frames each, "
        f"the first {stats['burn_in_frames']} excluded; R = diag({r_text}) mm², "
        "P0 = I."
    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, default=100, help="number of seeds (>= 1)")
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument(
        "--r-mm2",
        type=float,
        nargs=3,
        default=R_MM2.tolist(),
        metavar=("X", "Y", "Z"),
        help="the filter's R diagonal, mm² (default: the simulated noise, 0.15² 0.15² 0.21²)",
    )
    parser.add_argument("--json", action="store_true", help="print the statistics as JSON")
    args = parser.parse_args(argv)
    if args.seeds < 1:
        parser.error("--seeds must be at least 1")
    stats = compute(args.seeds, args.first_seed, np.asarray(args.r_mm2))
    print(json.dumps(stats, indent=1) if args.json else markdown(stats))
    return 0


if __name__ == "__main__":
    sys.exit(main())
