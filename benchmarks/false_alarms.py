"""False ``occluded`` and ``geometry`` alarms over long nominal streams, pure tracker.

The robustness benchmark's 6 minutes of nominal data cannot show a rate below ~10 per
hour; this runs longer still and hand-held streams (``clients/sim/scenarios`` static and
motion, the paper's array) through ``ArrayTracker`` with the shipped default and with
``step_confirm_frames`` set back to ``confirm_frames`` (3), and counts alarm raises.

    python benchmarks/false_alarms.py                       # 3 × 10 min of each kind
    python benchmarks/false_alarms.py --minutes 2 --seeds 1 # a smoke check
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from robustness import config  # benchmarks/, beside this script

from kf_clients.sim.scenarios import motion, static
from kf_service.assembly import build_tracker

VARIANTS: dict[str, dict[str, object]] = {
    "default": {},
    "step_confirm_frames 3": {"occlusion": {"step_confirm_frames": 3}},
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=10.0, help="minutes per stream")
    parser.add_argument("--seeds", type=int, nargs="+", default=[100, 101, 102])
    args = parser.parse_args()
    totals: dict[tuple[str, str], list[int]] = {}
    for kind, generate in (("still", static.generate), ("hand-held", motion.generate)):
        for seed in args.seeds:
            scenario = generate(seed=seed, duration_s=60.0 * args.minutes)
            for variant, section in VARIANTS.items():
                start = time.perf_counter()
                cfg = config(section, scenario.geometry_mm)
                tracker = build_tracker(cfg, "array", [1, 2, 3, 4])
                occluded_before = np.zeros(4, dtype=bool)
                geometry_before = False
                occluded = geometry = 0
                for k in range(scenario.n_frames):
                    result = tracker.step(scenario.raw_mm[k], 1.0 / scenario.rate_hz)
                    assert result.occluded is not None
                    occluded += int((result.occluded & ~occluded_before).sum())
                    geometry += int(result.geometry_alarm and not geometry_before)
                    occluded_before, geometry_before = result.occluded, result.geometry_alarm
                total = totals.setdefault((kind, variant), [0, 0])
                total[0] += occluded
                total[1] += geometry
                print(f"{kind:9s} seed {seed} {args.minutes:g} min, {variant:22s}: "
                      f"occluded {occluded}, geometry {geometry} "
                      f"({time.perf_counter() - start:.0f} s)", flush=True)  # fmt: skip
    minutes = args.minutes * len(args.seeds)
    print()
    for (kind, variant), (occluded, geometry) in totals.items():
        print(f"{kind:9s} {minutes:g} min, {variant:22s}: occluded {occluded}, geometry {geometry}")


if __name__ == "__main__":
    main()
