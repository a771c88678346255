"""Python and C calls per ``ArrayTracker.step``, the core now against an earlier commit.

A count, not a time: it does not depend on the machine's load, and each call on a
frame of four fiducials costs about as much as the arithmetic it does. The earlier
core is unpacked as ``core_ab.py`` does (``git archive REV service/core``); both are
built from the same settings (``core_ab.tracker``) and stepped on the same frames
(the streams of ``core_ab.py``, 20 s each); ``sys.setprofile`` counts the calls of
each step after the first second. Prints the median and mean per frame of Python
function calls and of C calls (numpy's included), before and now.

    python benchmarks/core_calls.py 24163c2
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
from pathlib import Path
from types import FrameType, ModuleType
from typing import Any

from core_ab import shared_cache, tracker, unpack  # benchmarks/, beside this script

from kf_clients.sim.scenarios import fast, motion, paper
from kf_clients.sim.scenarios.base import Scenario
from kf_service import core as core_now


def calls_per_frame(
    core: ModuleType, scenario: Scenario, with_geometry: bool, cache: Any
) -> tuple[list[int], list[int]]:
    """Python and C calls of each step of a fresh tracker over ``scenario`` (after 1 s);
    ``cache`` is the run's ``FilterCache`` for a core that takes one."""
    step = tracker(core, scenario, with_geometry, cache).step
    dt = 1.0 / scenario.rate_hz
    counts = {"call": 0, "c_call": 0}

    def profile(frame: FrameType, event: str, arg: Any) -> None:
        if event in counts:
            counts[event] += 1

    python, native = [], []
    for k, z in enumerate(scenario.raw_mm):
        counts["call"] = counts["c_call"] = 0
        sys.setprofile(profile)
        step(z, dt if k else 1.0)
        sys.setprofile(None)
        python.append(counts["call"] - 1)  # the step itself
        native.append(counts["c_call"] - 1)  # setprofile(None)
    skip = round(scenario.rate_hz)
    return python[skip:], native[skip:]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("rev", help="the earlier commit")
    parser.add_argument("--duration", type=float, default=20.0, help="seconds per stream")
    args = parser.parse_args()
    streams = {
        "still (paper array, 200 fps)": paper.generate(0, n_frames=round(args.duration * 200)),
        "fast (120 fps, dropouts)": fast.generate(0, duration_s=args.duration),
        "hand-held (200 fps)": motion.generate(0, duration_s=args.duration),
    }
    with tempfile.TemporaryDirectory() as tmp:
        before = unpack(args.rev, Path(tmp))
        caches = {id(before): shared_cache(before), id(core_now): shared_cache(core_now)}
        print(
            "| stream | geometry | Python calls before: median (mean) | now | "
            "C calls before: median (mean) | now |"
        )
        print("|---|---|---:|---:|---:|---:|")
        for name, scenario in streams.items():
            for with_geometry in (False, True):
                cells = []
                for kind in (0, 1):
                    for core in (before, core_now):
                        cache = caches[id(core)]
                        counts = calls_per_frame(core, scenario, with_geometry, cache)[kind]
                        cells.append(
                            f"{statistics.median(counts):.0f} ({statistics.fmean(counts):.0f})"
                        )
                print(
                    f"| {name} | {'yes' if with_geometry else 'no'} | " + " | ".join(cells) + " |",
                    flush=True,
                )


if __name__ == "__main__":
    main()
