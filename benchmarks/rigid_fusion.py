"""Issue 15's targets for the rigid fusion, each beside its baseline measured in the same run.

Usage::

    .venv/bin/python benchmarks/rigid_fusion.py [--seeds 100] [--held-seeds 3]

* **The paper's dataset** (``kf_clients.sim.scenarios.paper``, 1000 frames at 200 fps,
  the first 100 left out as in the paper) through ``ArrayTracker`` built from
  ``deploy/or.yaml`` with the paper array's geometry (``arrays:``), with the fusion
  (``filter.fusion.enabled: true``, the file's default) and without it; beside them
  ``deploy/paper.yaml`` (the paper's filter) and the floor: a plain Kabsch projection
  of the unfused published positions onto the geometry, frame by frame. Each of the 24
  cells (fiducial × axis × {MSE, error variance}) is the median over seeds; printed:
  the mean of the 24 medians, the mean of the 12 MSE medians, the worst cell, and the
  largest ratio fused / unfused over the 24.
* **Hand-held** (``motion``, 60 s streams at 200 fps, the paper's noise): 3-D error
  from the truth after the first 100 frames, RMS (median and worst over seeds) and
  max, with the fusion, without it, and without geometry.

Targets (issue 15): paper mean of the 24 medians ≤ 3.5e-4 mm² with no cell worse than
without the fusion; hand-held ≤ 0.10 mm RMS and ≤ 1.0 mm max.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from kf_clients.sim.scenarios import motion, paper
from kf_clients.sim.scenarios.base import Scenario
from kf_service.assembly import build_tracker
from kf_service.config import ArrayConfig, ServiceConfig, load_config
from kf_service.core.geometry import RigidFitter

FloatArray = NDArray[np.float64]
DEPLOY = Path(__file__).resolve().parents[1] / "deploy"
IDS = [1, 2, 3, 4]
BURN_IN = paper.BURN_IN_FRAMES


def configuration(name: str, geometry_mm: FloatArray | None, fusion: bool = True) -> ServiceConfig:
    """``deploy/{name}`` with ``filter.fusion.enabled`` set and the array ``a`` of
    ``geometry_mm`` (ids 1-4) listed, or no array."""
    loaded = load_config(DEPLOY / name).service
    section = loaded.filter.model_copy(
        update={"fusion": loaded.filter.fusion.model_copy(update={"enabled": fusion})}
    )
    arrays: tuple[ArrayConfig, ...] = ()
    if geometry_mm is not None:
        fiducials = {fid: tuple(map(float, row)) for fid, row in zip(IDS, geometry_mm, strict=True)}
        arrays = (ArrayConfig(name="a", fiducials=fiducials),)  # type: ignore[arg-type]
    return loaded.model_copy(update={"filter": section, "arrays": arrays})


def published(config: ServiceConfig, scenario: Scenario) -> FloatArray:
    """Every frame's published positions, (T, 4, 3) mm."""
    tracker = build_tracker(config, "a", IDS)
    dt = 1.0 / scenario.rate_hz
    return np.array(
        [tracker.step(z, dt if k else 1.0).position_mm for k, z in enumerate(scenario.raw_mm)]
    )


def kabsch(positions_mm: FloatArray, geometry_mm: FloatArray) -> FloatArray:
    """Each frame's positions (T, 4, 3) replaced by the geometry placed at their plain
    (unweighted) rigid fit, mm."""
    fitter, rows = RigidFitter(geometry_mm), np.ones(geometry_mm.shape[0], dtype=bool)
    out = np.empty_like(positions_mm)
    for k, frame in enumerate(positions_mm):
        fit = fitter.fit(frame, rows)
        assert fit is not None
        out[k] = geometry_mm @ fit.rotation.T + fit.translation_mm
    return out


def cells(estimate_mm: FloatArray, truth_mm: FloatArray) -> FloatArray:
    """MSE and error variance per fiducial and axis after burn-in, (2, 4, 3) mm²."""
    error = (estimate_mm - truth_mm)[BURN_IN:]
    return np.stack([np.mean(error * error, axis=0), np.var(error, axis=0)])


def paper_rows(n_seeds: int) -> tuple[list[str], dict[str, FloatArray]]:
    """The paper's dataset: one line per estimate, and the cell medians (2, 4, 3) by name."""
    runs: dict[str, list[FloatArray]] = {
        k: []
        for k in ("raw", "paper.yaml", "or.yaml unfused", "Kabsch of unfused", "or.yaml fused")
    }
    for seed in range(n_seeds):
        sc = paper.generate(seed)
        unfused = published(configuration("or.yaml", sc.geometry_mm, fusion=False), sc)
        runs["raw"].append(cells(sc.raw_mm, sc.truth_mm))
        runs["paper.yaml"].append(
            cells(published(configuration("paper.yaml", None), sc), sc.truth_mm)
        )
        runs["or.yaml unfused"].append(cells(unfused, sc.truth_mm))
        runs["Kabsch of unfused"].append(cells(kabsch(unfused, sc.geometry_mm), sc.truth_mm))
        fused = published(configuration("or.yaml", sc.geometry_mm, fusion=True), sc)
        runs["or.yaml fused"].append(cells(fused, sc.truth_mm))
    medians = {name: np.median(np.array(values), axis=0) for name, values in runs.items()}
    lines = []
    for name, med in medians.items():
        lines.append(
            f"paper data, {name:<18} mean of 24 cell medians {med.mean():.3e} mm², "
            f"of the 12 MSE {med[0].mean():.3e}, worst cell {med.max():.3e}"
        )
    unfused, floor_cells, fused = (
        medians[k] for k in ("or.yaml unfused", "Kabsch of unfused", "or.yaml fused")
    )
    for m, measure in enumerate(("MSE", "error variance")):
        lines.append(f"  {measure} medians, mm²: cell, unfused, Kabsch of unfused, fused, ratio")
        for f in range(4):
            for a, axis in enumerate("XYZ"):
                lines.append(
                    f"    {f + 1} {axis}  {unfused[m, f, a]:.3e}  {floor_cells[m, f, a]:.3e}  "
                    f"{fused[m, f, a]:.3e}  {fused[m, f, a] / unfused[m, f, a]:.3f}"
                )
    leverage = ", ".join(f"{value:.3f}" for value in z_leverages(paper.PAPER_GEOMETRY_MM))
    lines.append(f"  z leverages of fiducials 1-4 on the paper's coplanar array: {leverage}")
    ratio = medians["or.yaml fused"] / medians["or.yaml unfused"]
    floor = medians["or.yaml fused"] / medians["Kabsch of unfused"]
    lines.append(
        f"paper data, fused / unfused per cell: largest {ratio.max():.3f}, smallest "
        f"{ratio.min():.3f}; fused / Kabsch floor {floor.min():.3f}–{floor.max():.3f} "
        f"({n_seeds} seeds)"
    )
    return lines, medians


def z_leverages(geometry_mm: FloatArray) -> FloatArray:
    """Each fiducial's leverage on the pose's out-of-plane numbers (t_z and the two
    in-plane rotations) for a geometry in the x-y plane: the diagonal of the hat matrix
    of ``[1, y_i, −x_i]``, (N,). Near 1, a projection onto the rigid motions cannot
    average that fiducial's z noise."""
    design = np.column_stack([np.ones(len(geometry_mm)), geometry_mm[:, 1], -geometry_mm[:, 0]])
    hat = design @ np.linalg.solve(design.T @ design, design.T)
    leverages: FloatArray = np.diag(hat)
    return leverages


def held_rows(n_seeds: int, duration_s: float) -> list[str]:
    """Hand-held: one line per configuration."""
    lines = []
    scenarios = [motion.generate(seed, duration_s=duration_s) for seed in range(n_seeds)]
    for name, fusion, geometry in (
        ("fused", True, True),
        ("unfused, geometry", False, True),
        ("no geometry", True, False),
    ):
        rms, worst = [], []
        for sc in scenarios:
            config = configuration("or.yaml", sc.geometry_mm if geometry else None, fusion)
            e = np.linalg.norm(published(config, sc) - sc.truth_mm, axis=2)[BURN_IN:]
            rms.append(float(np.sqrt((e**2).mean())))
            worst.append(float(e.max()))
        lines.append(
            f"hand-held, {name:<18} 3D RMS {np.median(rms):.4f} mm (worst seed "
            f"{max(rms):.4f}), max {max(worst):.3f} mm ({n_seeds} × {duration_s:.0f} s)"
        )
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=100, help="paper-data seeds (default 100)")
    parser.add_argument("--held-seeds", type=int, default=3, help="hand-held seeds (default 3)")
    parser.add_argument("--held-s", type=float, default=60.0, help="hand-held stream length, s")
    args = parser.parse_args()
    t0 = time.perf_counter()
    lines, medians = paper_rows(args.seeds)
    lines += held_rows(args.held_seeds, args.held_s)
    fused, unfused = medians["or.yaml fused"], medians["or.yaml unfused"]
    for m, measure in enumerate(("the 12 MSE", "the 24 (MSE and error variance)")):
        cells_f, cells_u = (fused[0], unfused[0]) if m == 0 else (fused, unfused)
        worse = int((cells_f > cells_u).sum())
        lines.append(
            f"target, {measure}: mean ≤ 3.5e-4 mm²: {cells_f.mean():.3e} "
            f"({'met' if cells_f.mean() <= 3.5e-4 else 'not met'}); cells worse than "
            f"unfused: {worse} ({'met' if worse == 0 else 'not met'})"
        )
    print(f"rigid fusion, issue 15 ({time.perf_counter() - t0:.0f} s)")
    for line in lines:
        print(line)


if __name__ == "__main__":
    main()
