"""What compiled code would save on the two banks' step: numba against numpy, in one run.

The service's usual frame puts each of its two banks through one (4, 18) × (18, 18)
product and a row-wise dot for the NIS (``FilterBank._product``). This times that work
as numpy calls and as one numba function, back to back and paced as the daemon sees
it (one frame every 5 ms, the process asleep in between), and prints medians and
ratios. numba is not a dependency of kf-service: this script is how the decision not
to take it was measured (docs/benchmarks.md).

    pip install numba && python benchmarks/compiled_step.py
"""

from __future__ import annotations

import statistics
import sys
import time
from collections.abc import Callable

import numpy as np

try:
    import numba
except ImportError:
    sys.exit("this benchmark needs numba (pip install numba); kf-service itself does not")

N_FIDUCIALS, WIDTH = 4, 18
#: Back to back, and one call every 5 ms (200 fps) with the process asleep in between.
MODES = (("back to back", 0.0), ("paced", 0.005))


@numba.njit(cache=False)
def _two_banks(w1, g1, w2, g2, z, out1, out2, nis):  # type: ignore[no-untyped-def]
    n = w1.shape[0]
    for bank in range(2):
        w = w1 if bank == 0 else w2
        g = g1 if bank == 0 else g2
        out = out1 if bank == 0 else out2
        for i in range(n):
            w[i, 9], w[i, 10], w[i, 11] = z[i, 0], z[i, 1], z[i, 2]
            for j in range(WIDTH):
                total = 0.0
                for k in range(WIDTH):
                    total += w[i, k] * g[k, j]
                out[i, j] = total
            nis[bank, i] = (
                out[i, 12] * out[i, 15] + out[i, 13] * out[i, 16] + out[i, 14] * out[i, 17]
            )


def main() -> None:
    rng = np.random.default_rng(0)
    w1, g1 = rng.normal(size=(N_FIDUCIALS, WIDTH)), rng.normal(size=(WIDTH, WIDTH))
    w2, g2 = w1.copy(), g1.copy()
    z = rng.normal(size=(N_FIDUCIALS, 3))
    out1, out2 = np.empty_like(w1), np.empty_like(w2)
    nis = np.empty((2, N_FIDUCIALS))

    def compiled() -> None:
        _two_banks(w1, g1, w2, g2, z, out1, out2, nis)

    def with_numpy() -> None:
        for w, g in ((w1, g1), (w2, g2)):
            w[:, 9:12] = z
            out = w.dot(g)
            np.vecdot(out[:, 12:15], out[:, 15:])

    compiled()  # the JIT compiles on the first call
    rows: dict[str, dict[str, float]] = {}
    for name, work in (("numpy", with_numpy), ("numba", compiled)):
        rows[name] = {mode: _median_us(work, pause) for mode, pause in MODES}
    print("| two banks' products + NIS, N = 4 | back to back median µs | paced median µs |")
    print("|---|---:|---:|")
    for name, by_mode in rows.items():
        print(f"| {name} | {by_mode['back to back']:.1f} | {by_mode['paced']:.1f} |")
    for mode in ("back to back", "paced"):
        print(f"numpy / numba, {mode}: {rows['numpy'][mode] / rows['numba'][mode]:.1f}×")


def _median_us(work: Callable[[], None], pause_s: float, calls: int = 2000) -> float:
    times = []
    for _ in range(calls):
        if pause_s:
            time.sleep(pause_s)
        start = time.perf_counter_ns()
        work()
        times.append((time.perf_counter_ns() - start) * 1e-3)
    return statistics.median(times)


if __name__ == "__main__":
    main()
