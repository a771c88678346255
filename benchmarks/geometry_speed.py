"""Cost of one rigid fit of a few points: the SVD path against the quaternion (QCP) path.

For M = 3, 4, 6 (and 8, 16 to show where the plain-float path stops paying), times in
one run, interleaved batch by batch so that a busy machine slows both alike:

* ``SVD``: ``geometry._kabsch``, what ``RigidFitter.fit`` ran for every fit before;
* ``fitter``: ``RigidFitter.fit`` as the tracker calls it (cache look-up, conversion to
  floats, ``qcp.fit_small``, numpy results), every row selected — for M = 16 it is the
  SVD path, as ``SMALL_FIT_ROWS`` says;
* ``QCP forced``: ``qcp.fit_small`` alone, for any M.

The points are the geometry under a random rotation and a 1.2 m translation with the
tracker's noise (0.15/0.15/0.21 mm); M = 3 and 4 are the paper's (coplanar) array, larger
M random arrays about 100 mm across. Prints the median µs per fit over all batches, and
the SVD's median over the fitter's.

    python benchmarks/geometry_speed.py [--batches 300]
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import numpy as np

from kf_clients.sim.scenarios.paper import PAPER_GEOMETRY_MM
from kf_service.core import geometry, qcp

NOISE_MM = np.array([0.15, 0.15, 0.21])
BATCH = 20


def case(m: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A geometry of ``m`` fiducials (M, 3) mm and its noisy measured points (M, 3) mm."""
    g = PAPER_GEOMETRY_MM[:m] if m <= 4 else rng.normal(size=(m, 3)) * 50.0
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    points = g @ q.T + np.array([10.0, -20.0, 1230.0]) + rng.normal(size=(m, 3)) * NOISE_MM
    return g, points


def per_call_us(work: Callable[[], object]) -> float:
    """µs per call over one batch of ``BATCH`` calls."""
    start = time.perf_counter_ns()
    for _ in range(BATCH):
        work()
    return (time.perf_counter_ns() - start) * 1e-3 / BATCH


def contenders(g: np.ndarray, points: np.ndarray) -> dict[str, Callable[[], object]]:
    """The three ways to fit ``points`` (M, 3) to the geometry ``g`` (M, 3), as thunks."""
    g_mean = g.mean(axis=0)
    g0 = g - g_mean
    small = qcp.SmallGeometry.of(g0, g_mean)
    fitter = geometry.RigidFitter(g)
    every = np.ones(g.shape[0], dtype=bool)
    # A well-conditioned set: the quaternion path answers rather than decline.
    assert qcp.fit_small(small, points.tolist()) is not None
    return {
        "svd": lambda: geometry._kabsch(g0, g_mean, points),
        "fitter": lambda: fitter.fit(points, every),
        "qcp": lambda: qcp.fit_small(small, points.tolist()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", type=int, default=300, help="batches per method")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    print(f"| M | SVD µs | fitter µs | QCP forced µs | SVD / fitter |  ({BATCH} fits a batch)")
    print("|---:|---:|---:|---:|---:|")
    for m in (3, 4, 6, 8, 16):
        methods = contenders(*case(m, rng))
        times: dict[str, list[float]] = {name: [] for name in methods}
        for k in range(args.batches):
            # Alternate the order too, so neither method always runs first after a switch.
            order = list(methods) if k % 2 == 0 else list(reversed(methods))
            for name in order:
                times[name].append(per_call_us(methods[name]))
        med = {name: statistics.median(values) for name, values in times.items()}
        print(
            f"| {m} | {med['svd']:.1f} | {med['fitter']:.1f} | {med['qcp']:.1f} "
            f"| {med['svd'] / med['fitter']:.1f}× |"
        )


if __name__ == "__main__":
    main()
