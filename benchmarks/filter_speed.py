"""Time the fiducial filter three ways, in one run: filterpy, a plain 9×9 loop, our bank.

Usage::

    .venv/bin/python benchmarks/filter_speed.py [--sizes 4 16 64 256] [--repeats 11]

For each number of fiducials N, every method filters the same stream of frames
(the paper's parameters: Q = 1e-6·I, R = diag(0.15², 0.15², 0.21²) mm², P0 = I,
200 fps, every fiducial seen) in steady operation: the bank is first run until its
covariance has converged (its frozen-gain path), and the two baselines start from
the bank's state, so all three do the work of a long-running session. The repeats
of the three methods are interleaved, so a slow spell of this shared machine hits
them alike. The table gives the median over repeats of µs per fiducial-update
(one predict and one update of one fiducial) and the speed-up against filterpy: the
median over repeats of the ratio within each repeat, which cancels a slow spell that
spans a repeat's three blocks.

After timing, a copy of the bank taken before the timed run is stepped over exactly
the frames each baseline was timed on, and its positions and covariances are checked
against theirs: the speed is only worth printing if the answers are the same.
"""

from __future__ import annotations

import argparse
import copy
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from filterpy.kalman import KalmanFilter
from numpy.typing import NDArray

from kf_service.core import FilterBank, PaperNoise
from kf_service.core.textbook import H, TextbookFilter, process_noise_9, transition_9

FloatArray = NDArray[np.float64]

DT_S = 1.0 / 200.0
NOISE = PaperNoise(1e-6)
R_MM2 = (0.15**2, 0.15**2, 0.21**2)
P0_DIAG = (1.0, 1.0, 1.0)
NOISE_STD_MM = np.sqrt(R_MM2)
#: Frames that bring the paper's covariance to its steady state (it converges to
#: MERGE_RTOL within about 4000 frames at 200 fps); the run checks it got there.
WARM_UP_FRAMES = 6000
#: Agreement required between the bank and each baseline (relative to the scale).
TOLERANCE = 1e-9
#: Relative alternation of the frame interval for the jittered measurement (within
#: ``DT_JITTER_RTOL``: the bank keeps its frozen gain and moves the state by each interval).
JITTER = 0.05


def frame_stream(n: int, n_frames: int, seed: int) -> FloatArray:
    """Measured positions of ``n`` slowly accelerating fiducials, (n_frames, n, 3), mm."""
    rng = np.random.default_rng(seed)
    start = np.array([0.0, 0.0, 1230.0]) + rng.uniform(-200.0, 200.0, size=(n, 3))
    accel = rng.uniform(-0.1, 0.1, size=(n, 3))  # mm/s², like the paper's array
    t = np.arange(n_frames)[:, None, None] * DT_S
    truth = start + 0.5 * accel * t * t
    measured: FloatArray = truth + rng.normal(size=truth.shape) * NOISE_STD_MM
    return measured


def filterpy_filters(bank: FilterBank) -> list[KalmanFilter]:
    """One filterpy KalmanFilter per fiducial, starting from the bank's state."""
    filters = []
    for i in range(bank.n):
        kf = KalmanFilter(dim_x=9, dim_z=3)
        kf.F = transition_9(DT_S)
        kf.H = H.copy()
        kf.Q = process_noise_9(NOISE, DT_S)
        kf.R = np.diag(R_MM2)
        kf.x = bank.x[i].reshape(9, 1).copy()
        kf.P = bank_covariance_9(bank, i)
        filters.append(kf)
    return filters


def textbook_filters(bank: FilterBank) -> list[TextbookFilter]:
    """One plain 9×9 filter per fiducial, starting from the bank's state."""
    filters = []
    for i in range(bank.n):
        tb = TextbookFilter(NOISE, R_MM2, P0_DIAG)
        tb.x = bank.x[i].reshape(9).copy()
        tb.P = bank_covariance_9(bank, i)
        filters.append(tb)
    return filters


def bank_covariance_9(bank: FilterBank, i: int) -> FloatArray:
    """Fiducial ``i``'s 9×9 covariance, assembled from its group's three axis blocks."""
    p = np.zeros((9, 9))
    for axis, block in enumerate(bank.pg[bank.group[i]]):
        p[3 * axis : 3 * axis + 3, 3 * axis : 3 * axis + 3] = block
    return p


@dataclass
class Method:
    """One implementation under test; ``run(first, count)`` filters that many frames."""

    name: str
    run: Callable[[int, int], None]
    per_repeat: int
    position: int
    times_us: list[float] = field(default_factory=list)

    def timed_block(self) -> None:
        start = time.perf_counter()
        self.run(self.position, self.per_repeat)
        elapsed = time.perf_counter() - start
        self.position += self.per_repeat
        self.times_us.append(elapsed * 1e6 / self.per_repeat)


Runner = Callable[[int, int], None]


@dataclass
class Baselines:
    """The baseline filters, kept to check the bank against after timing."""

    filterpy: list[KalmanFilter]
    textbook: list[TextbookFilter]


def runners(bank: FilterBank, frames: FloatArray) -> tuple[dict[str, Runner], Baselines]:
    """``run(first, count)`` per method, each filtering ``frames[first:first+count]``.

    The baselines start from ``bank``'s state; the bank itself is stepped in place. A
    copy of it (``bank, jittered dt``) is stepped with a frame interval that alternates
    by ``JITTER`` (5 %, 250 µs), as a software-stamped tracker's would: it keeps the
    frozen gain and first moves the state by the difference. Another copy
    (``bank, one missing``) has its first fiducial missing on every frame: two
    covariance groups, one updating with its frozen gain and one coasting, each its
    own product (a fiducial hidden by a hand for a while).
    """
    fp, tb = filterpy_filters(bank), textbook_filters(bank)
    jittered = copy.deepcopy(bank)
    one_missing = copy.deepcopy(bank)

    def run_filterpy(first: int, count: int) -> None:
        for k in range(first, first + count):
            z = frames[k]
            for i, f in enumerate(fp):
                f.predict()
                f.update(z[i])

    def run_textbook(first: int, count: int) -> None:
        for k in range(first, first + count):
            z = frames[k]
            for i, f in enumerate(tb):
                f.step(z[i], DT_S)

    def run_bank(first: int, count: int) -> None:
        step = bank.step
        for k in range(first, first + count):
            step(frames[k], DT_S)

    def run_jittered(first: int, count: int) -> None:
        step = jittered.step
        for k in range(first, first + count):
            step(frames[k], DT_S * (1.0 + JITTER * (k % 2)))
        if jittered._steady is None:
            raise RuntimeError("the jittered bank lost its frozen gain: it was meant to keep it")

    def run_one_missing(first: int, count: int) -> None:
        step = one_missing.step
        for k in range(first, first + count):
            z = frames[k].copy()
            z[0] = np.nan
            step(z, DT_S)

    methods: dict[str, Runner] = {
        "filterpy": run_filterpy,
        "numpy 9×9": run_textbook,
        "bank": run_bank,
        "bank, jittered dt": run_jittered,
        "bank, one missing": run_one_missing,
    }
    return methods, Baselines(fp, tb)


def bench_size(
    n: int, repeats: int, target_s: float, seed: int
) -> tuple[dict[str, list[float]], float]:
    """µs per frame of ``n`` fiducials per method and repeat, and the worst relative
    disagreement of the bank with the baselines on the timed frames."""
    warm_up = frame_stream(n, WARM_UP_FRAMES, seed)
    bank = FilterBank(n, NOISE, R_MM2, P0_DIAG)
    for k in range(WARM_UP_FRAMES):
        bank.step(warm_up[k], DT_S)
    if bank._steady is None:
        raise RuntimeError(f"N={n}: the bank did not reach its steady state in warm-up")
    snapshot = copy.deepcopy(bank)

    # Probe the cost of a frame per method (on copies) to size the timed blocks.
    probes, _ = runners(copy.deepcopy(snapshot), warm_up)
    counts = {}
    for name, run in probes.items():
        start = time.perf_counter()
        run(WARM_UP_FRAMES - 5, 5)
        counts[name] = max(1, round(target_s * 5 / (time.perf_counter() - start)))
    # The stream continues the warm-up's trajectory (same seed, same truth).
    frames = frame_stream(n, WARM_UP_FRAMES + repeats * max(counts.values()), seed)

    # The real run: every method from the converged state, on the same frames.
    bank = copy.deepcopy(snapshot)
    runs, baselines = runners(bank, frames)
    methods = [Method(name, run, counts[name], WARM_UP_FRAMES) for name, run in runs.items()]
    for _ in range(repeats):
        for method in methods:
            method.timed_block()
    if bank._steady is None:
        raise RuntimeError(f"N={n}: the bank left its steady state during the timed run")

    worst = _check_agreement(snapshot, frames, methods[0].position, methods[1].position, baselines)
    return {m.name: m.times_us for m in methods}, worst


def _check_agreement(
    snapshot: FilterBank, frames: FloatArray, fp_end: int, tb_end: int, baselines: Baselines
) -> float:
    """Replay the baselines' frames through a copy of the bank; compare states and P.

    Returns the worst relative disagreement; raises if it exceeds ``TOLERANCE``. States
    are compared per kind (p, v, a), each on its own scale, covariances on theirs.
    """
    worst = 0.0
    for end, states, covariances, name in (
        (fp_end, [f.x for f in baselines.filterpy], [f.P for f in baselines.filterpy], "filterpy"),
        (tb_end, [f.x for f in baselines.textbook], [f.P for f in baselines.textbook], "numpy"),
    ):
        bank = copy.deepcopy(snapshot)
        for k in range(WARM_UP_FRAMES, end):
            bank.step(frames[k], DT_S)
        for i in range(bank.n):
            # axis × [p, v, a], for the bank and the reference alike
            x_ref, x_bank = np.asarray(states[i]).reshape(3, 3), bank.x[i]
            scale = np.maximum(1.0, np.abs(x_ref).max(axis=0))
            x_err = float((np.abs(x_bank - x_ref).max(axis=0) / scale).max())
            p_ref = np.asarray(covariances[i])
            p_err = float(np.abs(bank_covariance_9(bank, i) - p_ref).max() / np.abs(p_ref).max())
            if not (x_err <= TOLERANCE and p_err <= TOLERANCE):
                raise AssertionError(
                    f"bank disagrees with {name} on fiducial {i}: "
                    f"state {x_err:.1e}, covariance {p_err:.1e} (relative)"
                )
            worst = max(worst, x_err, p_err)
    return worst


def describe_machine() -> str:
    """Python, numpy and the BLAS it calls, and the environment that steers BLAS."""
    blas = "unknown BLAS"
    try:
        config = np.show_config(mode="dicts")  # numpy >= 1.25
        info = config["Build Dependencies"]["blas"]
        blas = f"{info.get('name')} {info.get('version')}"
    except (TypeError, KeyError):
        pass
    env = {k: os.environ[k] for k in sorted(os.environ) if k.startswith(("OPENBLAS", "OMP_"))}
    return (
        f"Python {platform.python_version()}, numpy {np.__version__}, {blas}, "
        f"{os.cpu_count()} CPUs, BLAS environment {env or '{}'}"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[4, 16, 64, 256])
    parser.add_argument("--repeats", type=int, default=11, help="timed blocks per method")
    parser.add_argument("--target-ms", type=float, default=20.0, help="length of one block")
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error("--repeats must be at least 1")

    print(describe_machine())
    print(
        f"{args.repeats} interleaved repeats of ~{args.target_ms:g} ms per method: median "
        "times, and median of the per-repeat ratios\n"
    )
    print(
        "| N | filterpy µs/fid | numpy 9×9 µs/fid | bank µs/fid | bank µs/frame "
        "| numpy 9×9 vs filterpy | bank vs filterpy | bank, jittered dt µs/frame "
        "| jittered vs filterpy | bank, one missing µs/frame | one missing vs filterpy |"
    )
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    worst = 0.0
    for n in args.sizes:
        times, disagreement = bench_size(n, args.repeats, args.target_ms / 1e3, args.seed)
        worst = max(worst, disagreement)
        fp, tb, bank, jit, general = (statistics.median(t) for t in times.values())
        tb_ratio, bank_ratio, jit_ratio, general_ratio = (
            statistics.median(f / t for f, t in zip(times["filterpy"], times[name], strict=True))
            for name in ("numpy 9×9", "bank", "bank, jittered dt", "bank, one missing")
        )
        print(
            f"| {n} | {fp / n:.2f} | {tb / n:.2f} | {bank / n:.3f} | {bank:.2f} "
            f"| {tb_ratio:.2f}× | {bank_ratio:.0f}× | {jit:.1f} | {jit_ratio:.0f}× "
            f"| {general:.1f} | {general_ratio:.0f}× |",
            flush=True,
        )
    print(
        f"\nbank vs filterpy and the numpy 9×9 loop on the timed frames: worst relative "
        f"disagreement {worst:.1e} in state and covariance (required <= {TOLERANCE:g})"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
