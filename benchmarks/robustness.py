"""Robustness figures: the simulator's scenarios through the pure ArrayTracker.

Prints one table (median and worst over seeds where it says so):

* MSE on the paper's dataset (worst of the 24 cells, median over seeds) for the paper
  configuration and the default;
* hand-held motion: 3D RMS and max error of every model;
* occlusion of each fiducial (still and hand-held, 0.3/0.5/1.0 mm, random directions):
  detection and clearing delays, wrong names, spikes reaching the output;
* false ``occluded``/``geometry`` alarms per hour on nominal still and hand-held streams;
* reconstruction RMS of a covered fiducial and of one missing for 2 s on a moving array,
  on the paper's coplanar array and on a tetrahedral one of similar size (what geometry
  would meet the targets), with each fiducial's lever-arm gain over the other three;
* the ``fast`` scenario (issue 14: up to 3 m/s and 30 m/s² at 120 fps, 25 % dropouts,
  0.03 mm noise), per band of true speed: the distance of the published position from
  the measurements and from the truth, beside the plain constant-acceleration filter's
  (``motion_bands.plain``); positions published while not seen; the worst frame after a
  gap; false alarms per hour. The same for motion past the model (2–5 m/s, 30–100 m/s²);
* the ``drift`` scenario (1–5 mm/s, 70 fps, 0.02 mm noise) and a 3 mm/s drift, and the
  distance from the measurements at other noise levels, with that of the truth itself.

Run: ``.venv/bin/python benchmarks/robustness.py [--seeds N] [--fast-seeds M]`` (default
3, at least 10 for the paper data; 10 fast streams; about 2 minutes on an idle 2-core
machine).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import robust_targets as targets  # benchmarks/, beside this script
from motion_bands import (  # benchmarks/, beside this script
    BANDS_MM_S,
    Bands,
    after_gap_worst,
    alarm_raises,
    band_name,
    plain,
    track,
)

from kf_clients.sim.scenarios import drift, fast, generator, motion, occlusion, paper
from kf_clients.sim.scenarios.base import PAPER_NOISE_STD_MM, Scenario, measured
from kf_service.assembly import build_tracker
from kf_service.config import ArrayConfig, FilterConfig, ServiceConfig
from kf_service.core import FilterBank, PaperNoise
from kf_service.core.covered import fuse, reconstruction_gain
from kf_service.core.geometry import RigidFitter
from kf_service.core.tracker import ArrayTracker, FiducialStatus, TrackResult

BURN_IN = paper.BURN_IN_FRAMES
MODELS: dict[str, dict[str, object]] = {
    "paper (q=1e-6)": {"model": "paper"},
    "white jerk 1e4": {"model": "white_jerk", "q_jerk_mm2_s5": 1e4},
    "white jerk 1e5": {"model": "white_jerk", "q_jerk_mm2_s5": 1e5},
    "adaptive (default)": {},
}


#: Filter keys every configuration of this run takes first (``--no-fusion`` sets
#: ``fusion.enabled: false``: the same run without the rigid fusion, for comparison).
BASE_SECTION: dict[str, object] = {}


def config(filter_section: dict[str, object], geometry_mm: np.ndarray | None) -> ServiceConfig:
    """A configuration with the given filter section and, optionally, the array's geometry."""
    filter_section = {**BASE_SECTION, **filter_section}
    arrays = ()
    if geometry_mm is not None:
        fiducials = {i + 1: tuple(map(float, row)) for i, row in enumerate(geometry_mm)}
        arrays = (ArrayConfig(name="array", fiducials=fiducials),)  # type: ignore[arg-type]
    return ServiceConfig(filter=FilterConfig.model_validate(filter_section), arrays=arrays)


def run(tracker: ArrayTracker, scenario: Scenario) -> list[TrackResult]:
    """Every frame of ``scenario`` through ``tracker`` (unsent frames skipped, dt kept)."""
    out = []
    last = -1
    for k in range(scenario.n_frames):
        if not scenario.frame_sent[k]:
            continue
        dt = (k - last) / scenario.rate_hz if last >= 0 else 1.0
        out.append(tracker.step(scenario.raw_mm[k], dt))
        last = k
    return out


#: A regular tetrahedron of circumradius 200 mm (the paper's fiducials lie 110–311 mm from
#: their centre): non-coplanar, no near-coincident pair.
TETRAHEDRON_MM = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]]) * 200.0 / np.sqrt(3)


def positions(results: list[TrackResult]) -> np.ndarray:
    return np.array([r.position_mm for r in results])


@dataclass
class Occlusions:
    """Occlusion outcomes collected over runs."""

    raise_delays: list[float] = field(default_factory=list)
    clear_delays: list[float] = field(default_factory=list)
    wrong_names: int = 0
    missed: int = 0
    spike_leaks: int = 0
    runs: int = 0
    covered_sq: list[float] = field(default_factory=list)


def occlusion_outcome(sc: Scenario, results: list[TrackResult], acc: Occlusions) -> None:
    label, first, end = sc.events[0]
    row = int(label.split(":")[1]) - 1
    occ = np.array([r.occluded for r in results])
    acc.runs += 1
    others = np.delete(occ, row, axis=1)
    acc.wrong_names += int(others.any())
    raised = np.flatnonzero(occ[first:end, row])
    if raised.size == 0:
        acc.missed += 1
        return
    acc.raise_delays.append(float(raised[0]))
    cleared = np.flatnonzero(~occ[end:, row])
    acc.clear_delays.append(float(cleared[0]) if cleared.size else float("inf"))
    pos = positions(results)
    err = np.linalg.norm(pos - sc.truth_mm, axis=2)
    # A spike reaching the output: an error of more than 2 mm on the spike frames.
    for k in (first, end):
        if k < sc.n_frames and err[k, row] > 2.0:
            acc.spike_leaks += 1
    start = first + int(raised[0])
    acc.covered_sq.extend((err[start:end, row] ** 2).tolist())


def alarms(results: list[TrackResult]) -> tuple[int, int]:
    """Raises of ``occluded`` (any fiducial) and of ``geometry`` in a nominal stream."""
    occ = np.array([r.occluded for r in results]).astype(int)
    geo = np.array([r.geometry_alarm for r in results]).astype(int)
    occ_raises = int((np.diff(occ, axis=0, prepend=0) == 1).sum())
    geo_raises = int((np.diff(geo, prepend=0) == 1).sum())
    return occ_raises, geo_raises


def covered_rms(
    fid: int, moving: bool, seeds: range, geometry_mm: np.ndarray | None = None
) -> float:
    """RMS error of fiducial ``fid`` covered by a 0.5 mm step, from its raise to the cover's end."""
    acc = Occlusions()
    for seed in seeds:
        sc = occlusion.generate(seed, fiducial=fid, moving=moving, geometry_mm=geometry_mm)
        tracker = build_tracker(config({}, sc.geometry_mm), "array", [1, 2, 3, 4])
        occlusion_outcome(sc, run(tracker, sc), acc)
    return float(np.sqrt(np.mean(acc.covered_sq))) if acc.covered_sq else float("nan")


def missing_rms(fid: int, seeds: range, geometry_mm: np.ndarray | None = None) -> float:
    """RMS error of fiducial ``fid`` missing for 2 s on a hand-held array."""
    sq: list[float] = []
    for seed in seeds:
        sc = occlusion.generate(
            seed, fiducial=fid, moving=True, hidden=True, geometry_mm=geometry_mm
        )
        _, first, end = sc.events[0]
        results = run(build_tracker(config({}, sc.geometry_mm), "array", [1, 2, 3, 4]), sc)
        status = np.array([r.status[fid - 1] for r in results[first:end]])
        assert (status == FiducialStatus.RECONSTRUCTED).all()
        err = np.linalg.norm(positions(results) - sc.truth_mm, axis=2)[first:end, fid - 1]
        sq.extend((err**2).tolist())
    return float(np.sqrt(np.mean(sq)))


def covered_bound_rms(fid: int, seeds: range) -> float:
    """What a covered fiducial on a hand-held array could be at best, RMS mm.

    Its step ``b`` known exactly (the cover-long mean of raw − truth): its own filter's
    (shifted) output minus ``b``, fused with the reconstruction from the others' filtered
    positions (covariances σ²·I and σ²·K). Any causal estimate must also *estimate* b.
    The filters are the default's without geometry, which is what the judge receives.
    """
    sq: list[float] = []
    row = fid - 1
    for seed in seeds:
        sc = occlusion.generate(seed, fiducial=fid, moving=True)
        _, first, end = sc.events[0]
        step = (sc.raw_mm[first + 1 : end, row] - sc.truth_mm[first + 1 : end, row]).mean(axis=0)
        filtered = positions(run(build_tracker(config({}, None), "x", [1, 2, 3, 4]), sc))
        others = np.arange(4) != row
        gain = reconstruction_gain(sc.geometry_mm, others, row)
        fitter = RigidFitter(sc.geometry_mm)
        for k in range(first + 25, end):  # about when the judge raises it
            fit = fitter.fit(filtered[k], others)
            assert fit is not None
            rebuilt = fit.rotation @ sc.geometry_mm[row] + fit.translation_mm
            k_rec = fit.rotation @ gain @ fit.rotation.T
            best = fuse(filtered[k, row] - step, np.eye(3), rebuilt, k_rec)
            sq.append(float(((best - sc.truth_mm[k, row]) ** 2).sum()))
    return float(np.sqrt(np.mean(sq)))


def covered_on_paper_trajectory(fid: int, seeds: range) -> tuple[float, float]:
    """Fiducial ``fid`` covered by 0.5 mm (random direction) for 2 s from 4 s on the paper's
    slowly turning trajectory (0.001 rad/s per axis): RMS error from its raise to the
    cover's end, mm, and the worst clearing delay, frames (inf if never cleared)."""
    sq: list[float] = []
    delays: list[float] = []
    row, first, end = fid - 1, 800, 1200
    truth = paper.paper_truth(1600)
    for seed in seeds:
        rng = np.random.default_rng(seed)
        raw = measured(truth, rng, PAPER_NOISE_STD_MM)
        direction = rng.normal(size=3)
        raw[first:end, row] += 0.5 * direction / np.linalg.norm(direction)
        tracker = build_tracker(config({}, paper.PAPER_GEOMETRY_MM), "array", [1, 2, 3, 4])
        results = [tracker.step(z, 0.005 if k else 1.0) for k, z in enumerate(raw)]
        occ = np.array([r.occluded[row] for r in results if r.occluded is not None])
        raised = np.flatnonzero(occ[first:end])
        if raised.size == 0:
            continue
        pos = positions(results)[first + int(raised[0]) : end, row]
        sq.extend(((pos - truth[first + int(raised[0]) : end, row]) ** 2).sum(axis=1).tolist())
        cleared = np.flatnonzero(~occ[end:])
        delays.append(float(cleared[0]) if cleared.size else float("inf"))
    return float(np.sqrt(np.mean(sq))), max(delays, default=float("nan"))


def lever_arm_gains(geometry_mm: np.ndarray) -> str:
    """√tr K per fiducial: 3D RMS of its reconstruction per unit error per axis of the others."""
    gains = []
    for row in range(geometry_mm.shape[0]):
        others = np.arange(geometry_mm.shape[0]) != row
        gains.append(np.sqrt(np.trace(reconstruction_gain(geometry_mm, others, row))))
    return ", ".join(f"{row + 1} {gain:.1f}" for row, gain in enumerate(gains))


def fast_rows(seeds: range) -> list[tuple[str, str]]:
    """The ``fast`` scenario per speed band beside the plain filter, gaps, false alarms;
    and motion past the model."""
    rows: list[tuple[str, str]] = []
    service, baseline = Bands(), Bands()
    gap_service = gap_plain = 0.0
    occluded = geometry = 0
    hours = 0.0
    for seed in seeds:
        sc = fast.generate(seed)
        positions, results = track(
            build_tracker(config({}, sc.geometry_mm), "array", [1, 2, 3, 4]), sc
        )
        reference = plain(sc)
        service.add(sc, positions)
        baseline.add(sc, reference)
        gap_service = max(gap_service, after_gap_worst(sc, positions))
        gap_plain = max(gap_plain, after_gap_worst(sc, reference))
        a, b = alarm_raises(results)
        occluded, geometry = occluded + a, geometry + b
        hours += sc.n_frames / sc.rate_hz / 3600.0
    for band, s, p in zip(BANDS_MM_S, service.bands, baseline.bands, strict=True):
        rows.append(
            (
                f"fast {band_name(band)} ({len(seeds)} × 60 s)",
                f"from the measurements {s.meas_rms:.3f} mm (max {s.meas_max:.2f}), truth "
                f"{s.truth_rms:.3f}; plain filter {p.meas_rms:.3f} (max {p.meas_max:.2f}), "
                f"truth {p.truth_rms:.3f}",
            )
        )
    s, p = service.overall(), baseline.overall()
    rows.append(
        (
            "fast, published while not seen",
            f"from the truth {s.unseen_rms:.1f} mm RMS (max {s.unseen_max:.0f}); plain "
            f"filter {p.unseen_rms:.1f} (max {p.unseen_max:.0f})",
        )
    )
    rows.append(
        (
            "fast, worst frame after a gap",
            f"{gap_service:.2f} mm from the measurement; plain filter {gap_plain:.2f} mm",
        )
    )
    alarms_per_h = (occluded + geometry) / hours
    rows.append(
        (
            "fast, false alarms",
            f"occluded {occluded}, geometry {geometry} in {hours * 60:.0f} min "
            + (
                f"(< {3 / hours:.0f}/h at 95 %)" if alarms_per_h == 0 else f"({alarms_per_h:.1f}/h)"
            ),
        )
    )
    past, past_plain = Bands(), Bands()
    for seed in seeds[:3]:
        sc = fast.generate(seed, rate_hz=70.0, max_speed_mm_s=5000.0, max_accel_mm_s2=1e5)
        positions, _ = track(build_tracker(config({}, sc.geometry_mm), "array", [1, 2, 3, 4]), sc)
        past.add(sc, positions)
        past_plain.add(sc, plain(sc))
    s, p = past.overall(), past_plain.overall()
    worst = max(band.meas_rms for band in past.bands if band.meas_n)
    rows.append(
        (
            "past the model (5 m/s, 100 m/s², 70 fps)",
            f"from the measurements {s.meas_rms:.3f} mm (worst band {worst:.3f}, max "
            f"{s.meas_max:.2f}); plain filter {p.meas_rms:.2f} (max {p.meas_max:.1f})",
        )
    )
    return rows


def drift_rows(seeds: range) -> list[tuple[str, str]]:
    """The ``drift`` scenario and a 3 mm/s drift beside the plain filter, and the distance
    from the measurements at other noise levels (beside that of the truth itself)."""
    rows: list[tuple[str, str]] = []
    cases: list[tuple[str, dict[str, object]]] = [
        ("drift 1–5 mm/s (70 fps, 0.02 mm)", {}),
        ("drift peaking at 3 mm/s", {"speed_mm_s": (3.0, 3.0)}),
    ]
    for noise in (0.01, 0.03, 0.05):
        cases.append((f"drift 1–5 mm/s, {noise} mm noise", {"noise_std_mm": (noise,) * 3}))
    for name, options in cases:
        errors: dict[str, list[np.ndarray]] = {"service": [], "plain": [], "truth": []}
        truth_err: list[np.ndarray] = []
        for seed in seeds:
            sc = drift.generate(seed, **options)  # type: ignore[arg-type]
            positions, _ = track(
                build_tracker(config({}, sc.geometry_mm), "array", [1, 2, 3, 4]), sc
            )
            start = round(sc.rate_hz)
            for label, out in (
                ("service", positions),
                ("plain", plain(sc)),
                ("truth", sc.truth_mm),
            ):
                errors[label].append(np.linalg.norm(out - sc.raw_mm, axis=2)[start:].ravel())
            truth_err.append(np.linalg.norm(positions - sc.truth_mm, axis=2)[start:].ravel())
        parts = []
        for label in ("service", "plain", "truth"):
            e = np.concatenate(errors[label])
            parts.append(f"{np.sqrt((e**2).mean()):.3f} (max {e.max():.3f})")
        t = np.concatenate(truth_err)
        rows.append(
            (
                name,
                f"from the measurements {parts[0]} mm, truth {np.sqrt((t**2).mean()):.3f}; "
                f"plain filter {parts[1]}; the truth itself {parts[2]}",
            )
        )
    return rows


def target_rows(
    seeds: range,
    accs: dict[tuple[bool, float], Occlusions],
    covered_still: dict[int, float],
    covered_held: dict[int, float],
    bounds: dict[int, float],
    false_alarms: int,
) -> list[tuple[str, str]]:
    """Issue 15's targets, each with its figure, its baseline and a verdict."""
    rows: list[tuple[str, str]] = []
    ok = targets.verdict
    for fid in (1, 2, 3, 4):
        own, fitted = targets.missing_with_plain(config, run, fid, seeds)
        rows.append(
            (
                f"target: missing {fid}, 2 s hand-held, paper array",
                f"RMS {own:.3f} mm; plain rigid fit of the others' published {fitted:.3f} mm; "
                f"ratio {own / fitted:.2f} (≤ 1.15: {ok(own <= 1.15 * fitted)})",
            )
        )
    for fid in (1, 2, 3, 4):
        limit = 1.2 * bounds[fid]
        rows.append(
            (
                f"target: covered {fid}, hand-held, paper array",
                f"RMS {covered_held[fid]:.3f} mm; 1.2 × bound {limit:.3f} "
                f"({ok(covered_held[fid] <= limit)}); still {covered_still[fid]:.3f} "
                f"(≤ 0.15: {ok(covered_still[fid] <= 0.15)})",
            )
        )
    tetra = targets.tilted(TETRAHEDRON_MM)
    for fid in (1, 2, 3, 4):
        still = covered_rms(fid, False, seeds, tetra)
        held = covered_rms(fid, True, seeds, tetra)
        own, fitted = targets.missing_with_plain(config, run, fid, seeds, tetra)
        rows.append(
            (
                f"target: tilted tetrahedron, fiducial {fid}",
                f"missing 2 s hand-held {own:.3f} mm (plain fit {fitted:.3f}; ≤ 0.18: "
                f"{ok(own <= 0.18)}); covered hand-held {held:.3f} (≤ 0.15: {ok(held <= 0.15)}),"
                f" still {still:.3f} (≤ 0.15: {ok(still <= 0.15)})",
            )
        )
    clear_worst = 0.0
    early = wrong = 0
    for (moving, shift), acc in sorted(accs.items()):
        where = "hand-held" if moving else "still"
        clear_worst = max(clear_worst, *acc.clear_delays, 0.0)
        wrong += acc.wrong_names
        if shift >= 0.5:
            worst = max(acc.raise_delays, default=float("inf"))
            hit = acc.missed == 0 and worst <= 25
            rows.append(
                (
                    f"target: {shift} mm raised ≤ 25 fr, {where}",
                    f"worst {worst:.0f} fr, missed {acc.missed} of {acc.runs} ({ok(hit)})",
                )
            )
    for moving in (False, True):
        where = "hand-held" if moving else "still"
        share = 0.5 if moving else 0.8
        for name, direction in targets.DIRECTIONS.items():
            runs = targets.occlusion_runs(config, run, 0.3, moving, seeds, direction)
            quick, n = runs.within(25)
            slow, _ = runs.within(100)
            clear_worst = max(clear_worst, *runs.clear_delays, 0.0)
            early += runs.early_clears
            wrong += runs.wrong_names
            rows.append(
                (
                    f"target: 0.3 mm along {name}, {where}",
                    f"≤ 25 fr {quick}/{n} (≥ {share:.0%}: {ok(quick >= share * n)}), "
                    f"≤ 100 fr {slow}/{n} ({ok(slow == n)}), "
                    f"clear worst {max(runs.clear_delays, default=float('nan')):.0f} fr",
                )
            )
    rows.append(
        (
            "target: clearing ≤ 50 fr, every case above",
            f"worst {clear_worst:.0f} fr ({ok(clear_worst <= 50)}); cleared while covered "
            f"{early} (0.3 mm runs)",
        )
    )
    rows.append(
        (
            "target: no false alarm, no wrong name",
            f"false alarms {false_alarms}, wrong names {wrong} ({ok(false_alarms + wrong == 0)})",
        )
    )
    return rows


def fmt(values: list[float]) -> str:
    if not values:
        return "n/a"
    return f"{np.median(values):.0f} / {np.max(values):.0f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=3, help="seeds per case (default 3)")
    parser.add_argument("--nominal-s", type=float, default=60.0, help="nominal stream length")
    parser.add_argument(
        "--fast-seeds", type=int, default=10, help="60 s fast streams per band (default 10)"
    )
    parser.add_argument(
        "--no-fusion", action="store_true", help="filter.fusion.enabled: false throughout"
    )
    args = parser.parse_args()
    if args.no_fusion:
        BASE_SECTION["fusion"] = {"enabled": False}
    seeds = range(args.seeds)
    t0 = time.perf_counter()
    rows: list[tuple[str, str]] = []

    # Paper dataset: worst cell of the per-cell median MSE (1000 frames a seed, so at
    # least 10 seeds: a median of three is too noisy to compare with 1e-3).
    paper_seeds = range(max(args.seeds, 10))
    for name, section in MODELS.items():
        cells = []
        for seed in paper_seeds:
            sc = paper.generate(seed)
            err = positions(run(build_tracker(config(section, None), "x", [1, 2, 3, 4]), sc))
            cells.append(((err - sc.truth_mm)[BURN_IN:] ** 2).mean(axis=0))
        med = np.median(cells, axis=0)
        rows.append(
            (
                f"paper data MSE, {name}",
                f"worst of 24 cells {med.max():.2e} mm², mean {med.mean():.2e} "
                f"({len(paper_seeds)} seeds)",
            )
        )

    # Hand-held motion: every model.
    motion_runs = [motion.generate(seed, duration_s=args.nominal_s) for seed in seeds]
    for name, section in MODELS.items():
        rms, worst = [], []
        for sc in motion_runs:
            err = positions(run(build_tracker(config(section, None), "x", [1, 2, 3, 4]), sc))
            e = np.linalg.norm(err - sc.truth_mm, axis=2)[BURN_IN:]
            rms.append(float(np.sqrt((e**2).mean())))
            worst.append(float(e.max()))
        rows.append(
            (
                f"motion 3D error, {name}",
                f"RMS {np.median(rms):.3f} mm (worst {max(rms):.3f}), max {max(worst):.2f} mm",
            )
        )

    # False alarms on nominal still and hand-held streams with the default + geometry.
    still_make: Callable[..., Scenario]
    try:
        still_make = generator("static")
    except ImportError:
        print("note: static scenario missing; using a cover-free occlusion stream")
        still_make = occlusion.generate
    hours = 0.0
    occ_alarms = geo_alarms = 0
    for seed in seeds:
        for sc in (
            still_make(seed=seed, duration_s=args.nominal_s),
            motion_runs[seed % len(motion_runs)],
        ):
            results = run(build_tracker(config({}, sc.geometry_mm), "array", [1, 2, 3, 4]), sc)
            a, b = alarms(results)
            occ_alarms += a
            geo_alarms += b
            hours += sc.n_frames / sc.rate_hz / 3600.0
    rows.append(
        (
            "false alarms (still + hand-held)",
            f"occluded {occ_alarms}, geometry {geo_alarms} in {hours * 60:.0f} min "
            + (
                # with no event in T hours, the 95 % upper bound of a Poisson rate is 3 / T
                f"(0.0/h observed, < {3 / hours:.0f}/h at 95 %)"
                if occ_alarms + geo_alarms == 0
                else f"({(occ_alarms + geo_alarms) / hours:.1f}/h observed)"
            ),
        )
    )

    # Occlusion of each fiducial, magnitudes, still and moving, random directions.
    accs: dict[tuple[bool, float], Occlusions] = {}
    for moving in (False, True):
        for shift in (0.3, 0.5, 1.0):
            acc = accs[moving, shift] = Occlusions()
            for fid in (1, 2, 3, 4):
                for seed in seeds:
                    sc = occlusion.generate(seed, fiducial=fid, shift_mm=shift, moving=moving)
                    tracker = build_tracker(config({}, sc.geometry_mm), "array", [1, 2, 3, 4])
                    occlusion_outcome(sc, run(tracker, sc), acc)
            where = "hand-held" if moving else "still"
            rows.append(
                (
                    f"occlusion {shift} mm, {where} ({acc.runs} runs)",
                    f"raise {fmt(acc.raise_delays)} fr, clear {fmt(acc.clear_delays)} fr "
                    f"(median/worst); missed {acc.missed}, wrong name {acc.wrong_names}, "
                    f"spikes out {acc.spike_leaks}, covered RMS "
                    f"{np.sqrt(np.mean(acc.covered_sq)) if acc.covered_sq else float('nan'):.3f}",
                )
            )

    # Covered-fiducial reconstruction per fiducial (0.5 mm, both still and moving).
    covered_held: dict[int, float] = {}
    covered_still: dict[int, float] = {}
    for fid in (1, 2, 3, 4):
        still, held = covered_rms(fid, False, seeds), covered_rms(fid, True, seeds)
        covered_held[fid], covered_still[fid] = held, still
        rows.append(
            (
                f"covered fiducial {fid} RMS (0.5 mm)",
                f"still {still:.3f} mm, hand-held {held:.3f} mm",
            )
        )

    # The same cover on the paper's slowly turning array: "still" to the adaptive model,
    # but fiducial 1 drifts 0.5 mm/s against the others' mean.
    for fid in (1, 2, 3, 4):
        rms, worst = covered_on_paper_trajectory(fid, seeds)
        rows.append(
            (
                f"covered fiducial {fid}, paper trajectory",
                f"RMS {rms:.3f} mm, clear worst {worst:.0f} fr",
            )
        )

    # A fiducial missing for 2 s on a moving array.
    for fid in (1, 2, 3, 4):
        rows.append(
            (f"missing fiducial {fid}, 2 s hand-held", f"RMS {missing_rms(fid, seeds):.3f} mm")
        )

    # What the geometry allows: the best a covered fiducial could be if its step were
    # known, the lever-arm gain, and the same cases on a tetrahedron.
    bounds = {fid: covered_bound_rms(fid, seeds) for fid in (1, 2, 3, 4)}
    rows.append(
        (
            "bound, covered hand-held, step known",
            ", ".join(f"{fid} {bounds[fid]:.3f}" for fid in (1, 2, 3, 4)) + " mm",
        )
    )
    rows.append(("lever-arm gain √tr K, paper array", lever_arm_gains(paper.PAPER_GEOMETRY_MM)))
    rows.append(("lever-arm gain √tr K, tetrahedron", lever_arm_gains(TETRAHEDRON_MM)))
    for fid in (1, 2, 3, 4):
        still = covered_rms(fid, False, seeds, TETRAHEDRON_MM)
        held = covered_rms(fid, True, seeds, TETRAHEDRON_MM)
        missing = missing_rms(fid, seeds, TETRAHEDRON_MM)
        rows.append(
            (
                f"tetrahedron, fiducial {fid} RMS (0.5 mm)",
                f"covered still {still:.3f} mm, hand-held {held:.3f} mm; "
                f"missing 2 s hand-held {missing:.3f} mm",
            )
        )

    rows.extend(
        target_rows(seeds, accs, covered_still, covered_held, bounds, occ_alarms + geo_alarms)
    )

    # Dropout, if the simulator engineer's scenario is there.
    try:
        make_dropout = generator("dropout")
    except ImportError:
        print("note: dropout scenario missing; skipped")
    else:
        rms = []
        for seed in seeds:
            sc = make_dropout(seed=seed)
            results = run(build_tracker(config({}, sc.geometry_mm), "array", [1, 2, 3, 4]), sc)
            truth = sc.truth_mm[sc.frame_sent]
            pos = positions(results)
            ok = np.isfinite(pos).all(axis=2)
            e = np.linalg.norm(np.where(ok[..., None], pos - truth, 0.0), axis=2)[BURN_IN:]
            rms.append(float(np.sqrt((e[ok[BURN_IN:]] ** 2).mean())))
        rows.append(("dropout, default + geometry", f"RMS {np.median(rms):.3f} mm"))

    rows.extend(fast_rows(range(args.fast_seeds)))
    rows.extend(drift_rows(seeds))

    # Step time: the default tracker with geometry against a bare FilterBank, same run.
    sc = motion.generate(0, duration_s=20.0)
    bank = FilterBank(4, PaperNoise(1e-6), (0.0225, 0.0225, 0.0441))
    tracker = build_tracker(config({}, sc.geometry_mm), "array", [1, 2, 3, 4])
    plain = build_tracker(config({}, None), "array", [1, 2, 3, 4])
    timings = {}
    for name, step in (
        ("FilterBank.step", lambda z: bank.step(z, 0.005)),
        ("default, no geometry", lambda z: plain.step(z, 0.005)),
        ("default + geometry", lambda z: tracker.step(z, 0.005)),
    ):
        ns = []
        for z in sc.raw_mm:
            t_start = time.perf_counter_ns()
            step(z)
            ns.append(time.perf_counter_ns() - t_start)
        us = np.array(ns[200:]) / 1e3
        timings[name] = (float(np.median(us)), float(np.percentile(us, 99)))
    # The frames of a cover, when the judge also runs the covered fiducial's estimates.
    for moving in (False, True):
        sc_cover = occlusion.generate(0, fiducial=1, moving=moving, duration_s=4.0)
        _, first, end = sc_cover.events[0]
        covered_tracker = build_tracker(config({}, sc_cover.geometry_mm), "array", [1, 2, 3, 4])
        ns = []
        for k, z in enumerate(sc_cover.raw_mm):
            t_start = time.perf_counter_ns()
            covered_tracker.step(z, 0.005 if k else 1.0)
            ns.append(time.perf_counter_ns() - t_start)
        us = np.array(ns[first + 30 : end]) / 1e3  # from about its raise to the cover's end
        where = "hand-held" if moving else "still"
        timings[f"default + geometry, fiducial 1 covered ({where})"] = (
            float(np.median(us)),
            float(np.percentile(us, 99)),
        )
    base = timings["FilterBank.step"][0]
    for name, (median, p99) in timings.items():
        rows.append(
            (
                f"step time, {name}",
                f"median {median:.0f} µs, p99 {p99:.0f} µs ({median / base:.1f}×)",
            )
        )

    width = max(len(name) for name, _ in rows)
    fusion = "off" if args.no_fusion else "on (where there is geometry)"
    print(f"robustness over {args.seeds} seeds, fusion {fusion} ({time.perf_counter() - t0:.0f} s)")
    for name, value in rows:
        print(f"{name:<{width}}  {value}")


if __name__ == "__main__":
    main()
