"""The tracker's step now against the core at an earlier commit, in one run.

``git archive REV service/core`` is unpacked into a temporary folder as the package
``kf_core_before`` (the core is pure and imports only itself, numpy and the standard
library), and ``ArrayTracker.step`` of both cores is timed on the same frames, in
turn, a few times over: the operating-room default (still, moving and, now, fast
models; the gate) without and with the array's geometry, on

* the paper's still array at 200 fps (the usual frame: every fiducial seen);
* the ``fast`` scenario at 120 fps (25 % of the fiducials missing, fast swings);
* the ``motion`` scenario at 200 fps (hand-held).

Prints median and p99 in µs per frame and the ratio now / before (medians over the
repeats). Both cores are built from the same settings: the dataclass defaults of each
(which are the configuration defaults of each commit), the fast model at the current
default ``fast_q_jerk_mm2_s5``. A core that takes a ``FilterCache`` gets one for the
whole run, as a core with a module-global registry of start paths has one.

    python benchmarks/core_ab.py e703786         # against the core before issue 14
    python benchmarks/core_ab.py fcfb8f5         # against the core before the fusion

With geometry, a core that has the rigid fusion runs it (its default since issue 15).
"""

from __future__ import annotations

import argparse
import importlib
import inspect
import io
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path
from types import ModuleType
from typing import Any

from kf_clients.sim.scenarios import fast, motion, paper
from kf_clients.sim.scenarios.base import Scenario
from kf_service import core as core_now
from kf_service.config import AdaptiveConfig

HERE = Path(__file__).resolve().parent
R_MM2 = (0.0225, 0.0225, 0.0441)


def unpack(rev: str, into: Path) -> ModuleType:
    """``service/core`` at ``rev``, imported as ``kf_core_before`` from ``into``."""
    archive = subprocess.run(
        ["git", "-C", str(HERE.parent), "archive", rev, "service/core"],
        check=True,
        capture_output=True,
    ).stdout
    with tarfile.open(fileobj=io.BytesIO(archive)) as tar:
        tar.extractall(into, filter="data")
    (into / "service" / "core").rename(into / "kf_core_before")
    sys.path.insert(0, str(into))
    return importlib.import_module("kf_core_before")


def tracker(core: ModuleType, scenario: Scenario, with_geometry: bool, cache: Any = None) -> Any:
    """The default tracker of ``core`` for ``scenario`` (the arguments it knows);
    ``cache``: the ``FilterCache`` to share, for a core that takes one."""
    noise = importlib.import_module(core.__name__ + ".noise")
    tracking = importlib.import_module(core.__name__ + ".tracker")
    adaptive = importlib.import_module(core.__name__ + ".adaptive")
    options: dict[str, Any] = {
        "moving_noise": noise.WhiteJerkNoise(1e5),
        "switch": adaptive.SwitchSettings(),
        "gate": tracking.GateSettings(),
    }
    accepted = inspect.signature(tracking.ArrayTracker).parameters
    fast_q = AdaptiveConfig().fast_q_jerk_mm2_s5
    if "fast_noise" in accepted and fast_q is not None:
        options["fast_noise"] = noise.WhiteJerkNoise(fast_q)
    if with_geometry:
        options["geometry"] = tracking.GeometrySettings(geometry_mm=scenario.geometry_mm)
        if "fusion" in accepted:  # the rigid fusion, on by default with geometry (issue 15)
            fusion = importlib.import_module(core.__name__ + ".rigid_fusion")
            settings = importlib.import_module(core.__name__ + ".settings")
            options["fusion"] = fusion.PoseModels.of(
                noise.PaperNoise(1e-6), scenario.raw_mm.shape[1], settings.FusionSettings()
            )
    if "cache" in accepted and cache is not None:
        options["cache"] = cache
    n = scenario.raw_mm.shape[1]
    return tracking.ArrayTracker(n, noise.PaperNoise(1e-6), R_MM2, (1.0, 1.0, 1.0), **options)


def shared_cache(core: ModuleType) -> Any:
    """One ``FilterCache`` of ``core`` for a whole run, or None for a core without."""
    return core.FilterCache() if hasattr(core, "FilterCache") else None


def times_us(
    core: ModuleType, scenario: Scenario, with_geometry: bool, cache: Any = None
) -> list[float]:
    """Per-frame step times of a fresh tracker over ``scenario`` (after 1 s), µs."""
    step = tracker(core, scenario, with_geometry, cache).step
    dt = 1.0 / scenario.rate_hz
    out = []
    for k, z in enumerate(scenario.raw_mm):
        start = time.perf_counter_ns()
        step(z, dt if k else 1.0)
        out.append((time.perf_counter_ns() - start) * 1e-3)
    return out[round(scenario.rate_hz) :]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("rev", help="the earlier commit, e.g. e703786")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--duration", type=float, default=20.0, help="seconds per stream")
    args = parser.parse_args()
    streams = {
        "still (paper array, 200 fps)": paper.generate(0, n_frames=round(args.duration * 200)),
        "fast (120 fps, dropouts)": fast.generate(0, duration_s=args.duration),
        "hand-held (200 fps)": motion.generate(0, duration_s=args.duration),
    }
    with tempfile.TemporaryDirectory() as tmp:
        before = unpack(args.rev, Path(tmp))
        caches = {"before": shared_cache(before), "now": shared_cache(core_now)}
        print("| stream | geometry | before median / p99 µs | now median / p99 µs | now / before |")
        print("|---|---|---:|---:|---:|")
        for name, scenario in streams.items():
            for with_geometry in (False, True):
                runs: dict[str, list[tuple[float, float]]] = {"before": [], "now": []}
                for _ in range(args.repeats):
                    for label, core in (("before", before), ("now", core_now)):
                        us = sorted(times_us(core, scenario, with_geometry, caches[label]))
                        runs[label].append((statistics.median(us), us[int(0.99 * len(us))]))
                b50 = statistics.median(m for m, _ in runs["before"])
                b99 = statistics.median(p for _, p in runs["before"])
                n50 = statistics.median(m for m, _ in runs["now"])
                n99 = statistics.median(p for _, p in runs["now"])
                print(
                    f"| {name} | {'yes' if with_geometry else 'no'} | {b50:.0f} / {b99:.0f} "
                    f"| {n50:.0f} / {n99:.0f} | {n50 / b50:.2f}× |",
                    flush=True,
                )


if __name__ == "__main__":
    main()
