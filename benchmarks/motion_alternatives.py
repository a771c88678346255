"""The alternatives measured for issue 14, each beside the shipped default, in one run.

A. **The motion model past the moving one** (no dropouts, no gate, no geometry: the
   models alone), on ``fast`` (0.03 mm noise), motion past the model (5 m/s, 100 m/s²,
   70 fps) and the hand-held ``motion`` stream (the paper's noise: there the distance
   from the truth is what a model's extra bandwidth costs):

   * the moving model alone (white jerk 1e5, the plain filter of the issue);
   * the fast model alone (white jerk 1e8);
   * adaptive process noise: one white-jerk filter whose ``q`` is 1e5 times
     ``clip((ε̄/3)², 1, 1000)``, ``ε̄`` its own smoothed trimmed-mean NIS (weight 0.3):
     the covariance follows the inconsistency (``AdaptiveQ`` below);
   * still and moving banks (the two-model filter before issue 14);
   * still, moving and fast banks (the default).

B. **Coasting and re-acquisition** in the full service (gate, geometry, the pipeline's
   ``lost`` rule) on ``fast``: the default; coasting at constant acceleration (no decay)
   and at constant velocity (the acceleration dropped at once); no review of returns
   (``gate.reacquire: false``: a return is judged by its coasted prediction, as before);
   the review without the array's geometry; and no fast model.

C. **The drift detector** on ``drift`` (1–5 mm/s, 0.02 mm noise) and on the paper's
   dataset: the whiteness test (default) against the NIS alone (``lag_level`` 0.99) and
   the NIS alone with ``enter_nis`` lowered to 3.

    python benchmarks/motion_alternatives.py            # 3 seeds (about 4 minutes)
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Callable

import numpy as np
from motion_bands import Bands, after_gap_truth, after_gap_worst, alarm_raises, plain, track
from robustness import config, positions, run

from kf_clients.sim.scenarios import drift, fast, motion, paper
from kf_clients.sim.scenarios.base import Scenario
from kf_service.assembly import build_tracker
from kf_service.config import AdaptiveConfig
from kf_service.core import FilterBank, PaperNoise, WhiteJerkNoise, transition_block
from kf_service.core.adaptive import MotionAdaptiveFilter, SwitchSettings
from kf_service.core.consistency import trimmed_mean_nis

R_MM2 = (0.0225, 0.0225, 0.0441)
MOVING_P0 = AdaptiveConfig().moving_p0_diag


class AdaptiveQ:
    """One white-jerk filter per fiducial whose ``q`` follows its own inconsistency.

    ``q_k = q0 · clip((ε̄/3)², 1, λ_max)`` with ``ε̄`` the EWMA (weight ``smoothing``) of
    the trimmed-mean NIS of its own innovations; every fiducial seen on every frame
    (one shared covariance, so the state update is vectorised).
    """

    def __init__(self, n: int, q0: float, r_mm2: tuple[float, float, float]) -> None:
        self.q0, self.lam_max, self.smoothing = q0, 1e3, 0.3
        self.r = np.asarray(r_mm2)
        self.x = np.zeros((n, 3, 3))
        self.p = np.broadcast_to(np.diag(MOVING_P0), (3, 3, 3)).copy()
        self.stat = math.nan
        self.started = False

    def step(self, z: np.ndarray, dt: float) -> np.ndarray:
        if not self.started:
            self.x[:, :, 0] = z
            self.started = True
            return z.copy()
        lam = 1.0 if not math.isfinite(self.stat) else min(max((self.stat / 3) ** 2, 1), 1e3)
        a = transition_block(dt)
        q = WhiteJerkNoise(self.q0 * lam).q_block(dt)
        self.x = self.x @ a.T  # x⁻ = A x, per fiducial and axis
        p = a @ self.p @ a.T + q  # P⁻ = A P Aᵀ + Q
        s = p[:, 0, 0] + self.r  # S per axis
        k = p[:, :, 0] / s[:, None]  # K per axis
        y = z - self.x[:, :, 0]
        self.x += k[None] * y[:, :, None]
        self.p = p - k[:, :, None] * p[:, None, 0, :]
        frame = trimmed_mean_nis((y * y / s).sum(axis=1))
        self.stat = (
            frame
            if not math.isfinite(self.stat)
            else self.stat + self.smoothing * (frame - self.stat)
        )
        return self.x[:, :, 0].copy()


def model_runner(name: str) -> Callable[[Scenario], np.ndarray]:
    """Positions (T, N, 3) of one model of part A over a scenario."""

    def run_model(sc: Scenario) -> np.ndarray:
        n, dt = sc.raw_mm.shape[1], 1.0 / sc.rate_hz
        if name == "moving model alone (1e5)":
            return plain(sc)
        if name == "fast model alone (1e8)":
            bank = FilterBank(n, WhiteJerkNoise(1e8), R_MM2, MOVING_P0)
            step = bank.step
        elif name == "adaptive process noise":
            step = AdaptiveQ(n, 1e5, R_MM2).step  # type: ignore[assignment]
        else:
            fast_noise = WhiteJerkNoise(1e8) if name.startswith("still, moving and fast") else None
            filt = MotionAdaptiveFilter(
                n, PaperNoise(1e-6), WhiteJerkNoise(1e5), R_MM2, (1.0, 1.0, 1.0),
                SwitchSettings(), MOVING_P0, fast_noise,
            )  # fmt: skip
            step = filt.step  # type: ignore[assignment]
        out = []
        for k, z in enumerate(sc.raw_mm):
            result = step(z, dt if k else 1.0)
            out.append(result if isinstance(result, np.ndarray) else result.position_mm)
        return np.array(out)

    return run_model


MODELS = (
    "moving model alone (1e5)",
    "fast model alone (1e8)",
    "adaptive process noise",
    "still and moving banks",
    "still, moving and fast banks (default)",
)


def part_a(seeds: range) -> None:
    print("\nA. the motion model (no dropouts, no gate, no geometry)\n")
    print(
        "| model | fast: worst band RMS / max from the measurements, mm | past the model: RMS"
        " / max, mm | hand-held (paper noise): RMS from the truth, mm | µs / frame |"
    )
    print("|---|---:|---:|---:|---:|")
    streams = {
        "fast": [fast.generate(s, dropout_fraction=0.0) for s in seeds],
        "past": [
            fast.generate(s, rate_hz=70.0, max_speed_mm_s=5000.0, max_accel_mm_s2=1e5,
                          dropout_fraction=0.0)
            for s in seeds
        ],
        "hand": [motion.generate(s, duration_s=60.0) for s in seeds],
    }  # fmt: skip
    for name in MODELS:
        runner = model_runner(name)
        cells = []
        elapsed = frames = 0.0
        for kind in ("fast", "past"):
            bands = Bands()
            for sc in streams[kind]:
                start = time.perf_counter()
                bands.add(sc, runner(sc))
                elapsed += time.perf_counter() - start
                frames += sc.n_frames
            overall = bands.overall()
            worst = max(b.meas_rms for b in bands.bands if b.meas_n)
            if kind == "fast":
                cells.append(f"{worst:.3f} / {overall.meas_max:.2f}")
            else:
                cells.append(f"{overall.meas_rms:.3f} / {overall.meas_max:.2f}")
        sq = []
        for sc in streams["hand"]:
            e = np.linalg.norm(runner(sc) - sc.truth_mm, axis=2)[100:]
            sq.append(float((e**2).mean()))
        cells.append(f"{math.sqrt(float(np.mean(sq))):.3f}")
        print(f"| {name} | {' | '.join(cells)} | {elapsed / frames * 1e6:.0f} |", flush=True)


SERVICE_VARIANTS: dict[str, tuple[dict[str, object], bool]] = {
    "default": ({}, True),
    "coasting at constant acceleration": (
        {"adaptive": {"coast_velocity_s": 1e9, "coast_accel_s": 1e9}},
        True,
    ),
    "coasting at constant velocity": (
        {"adaptive": {"coast_velocity_s": 1e9, "coast_accel_s": 1e-9}},
        True,
    ),
    "returns judged by their prediction (no review)": ({"gate": {"reacquire": False}}, True),
    "review without the array's geometry": ({}, False),
    "no fast model": ({"adaptive": {"fast_q_jerk_mm2_s5": None}}, True),
}


def part_b(seeds: range) -> None:
    print("\nB. coasting and re-acquisition: the service on fast (gaps, lost rule)\n")
    print("| variant | worst band RMS from the measurements, mm | max, mm | worst after a gap, "
          "mm | while not seen: RMS from the truth, mm | false alarms |")  # fmt: skip
    print("|---|---:|---:|---:|---:|---:|")
    streams = [fast.generate(s) for s in seeds]
    print("| plain filter | " + _band_cells([(sc, plain(sc), None) for sc in streams]) + " |")
    for name, (section, geometry) in SERVICE_VARIANTS.items():
        done = []
        for sc in streams:
            cfg = config(section, sc.geometry_mm if geometry else None)
            out, results = track(build_tracker(cfg, "array", [1, 2, 3, 4]), sc)
            done.append((sc, out, results))
        print(f"| {name} | {_band_cells(done)} |", flush=True)


SPIKE_VARIANTS: dict[str, tuple[dict[str, object], bool]] = {
    "review through the geometry (default)": ({}, True),
    "review without the array's geometry": ({}, False),
    "returns judged by their prediction (no review)": ({"gate": {"reacquire": False}}, True),
}


def part_b_spikes(seeds: range) -> None:
    print("\nB'. returns with a 3 mm spike on half of them (a partly hidden marker)\n")
    print("| variant | first 5 frames after a return: RMS / max from the truth, mm |")
    print("|---|---:|")
    streams = [fast.generate(s, return_spike_mm=3.0) for s in seeds]
    rows: list[tuple[str, list[np.ndarray]]] = [("plain filter", [plain(sc) for sc in streams])]
    for name, (section, geometry) in SPIKE_VARIANTS.items():
        outs = []
        for sc in streams:
            cfg = config(section, sc.geometry_mm if geometry else None)
            outs.append(track(build_tracker(cfg, "array", [1, 2, 3, 4]), sc)[0])
        rows.append((name, outs))
    for name, outs in rows:
        total, count, worst = 0.0, 0, 0.0
        for sc, out in zip(streams, outs, strict=True):
            t, c, w = after_gap_truth(sc, out)
            total, count, worst = total + t, count + c, max(worst, w)
        print(f"| {name} | {math.sqrt(total / count):.3f} / {worst:.2f} |", flush=True)


def _band_cells(done: list[tuple[Scenario, np.ndarray, object]]) -> str:
    bands = Bands()
    gap = 0.0
    occluded = geometry = 0
    for sc, out, results in done:
        bands.add(sc, out)
        gap = max(gap, after_gap_worst(sc, out))
        if isinstance(results, list):
            a, b = alarm_raises(results)
            occluded, geometry = occluded + a, geometry + b
    overall = bands.overall()
    worst = max(b.meas_rms for b in bands.bands if b.meas_n)
    alarms = f"occluded {occluded}, geometry {geometry}" if done[0][2] is not None else "—"
    return f"{worst:.3f} | {overall.meas_max:.2f} | {gap:.2f} | {overall.unseen_rms:.1f} | {alarms}"


DRIFT_VARIANTS: dict[str, dict[str, object]] = {
    "whiteness and NIS (default)": {},
    "NIS alone (lag_level 0.99)": {"adaptive": {"lag_level": 0.99}},
    "NIS alone, enter_nis 3": {"adaptive": {"lag_level": 0.99, "enter_nis": 3.0}},
}


def part_c(seeds: range) -> None:
    print("\nC. the drift detector\n")
    print("| variant | drift: RMS / max from the measurements, mm | paper data: worst cell, "
          "mm² |")  # fmt: skip
    print("|---|---:|---:|")
    drifts = [drift.generate(s) for s in seeds]
    papers = [paper.generate(s) for s in range(max(len(seeds), 10))]
    for name, section in DRIFT_VARIANTS.items():
        errors = []
        for sc in drifts:
            out, _ = track(
                build_tracker(config(section, sc.geometry_mm), "array", [1, 2, 3, 4]), sc
            )
            errors.append(np.linalg.norm(out - sc.raw_mm, axis=2)[round(sc.rate_hz) :].ravel())
        e = np.concatenate(errors)
        cells = []
        for sc in papers:
            err = positions(run(build_tracker(config(section, None), "x", [1, 2, 3, 4]), sc))
            cells.append(((err - sc.truth_mm)[paper.BURN_IN_FRAMES :] ** 2).mean(axis=0))
        worst = float(np.median(cells, axis=0).max())
        print(
            f"| {name} | {np.sqrt((e**2).mean()):.3f} / {e.max():.3f} | {worst:.2e} |", flush=True
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--parts", default="abc", help="which parts to run (default abc)")
    args = parser.parse_args()
    seeds = range(args.seeds)
    start = time.perf_counter()
    if "a" in args.parts:
        part_a(seeds)
    if "b" in args.parts:
        part_b(seeds)
        part_b_spikes(seeds)
    if "c" in args.parts:
        part_c(seeds)
    print(f"\n({args.seeds} seeds, {time.perf_counter() - start:.0f} s)")


if __name__ == "__main__":
    main()
