"""Issue 15 through the real daemon: a hand-held array's fused pose, its own filters beside.

The ``motion`` scenario (hand-held, 200 fps, the paper's noise) is published frame by
frame to a real ``kf-service`` whose YAML lists the array's geometry; the published
positions (the fused pose's) and ``FilteredFrame.own`` (each fiducial's own filter) are
judged against the scenario's truth.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from kf_clients.sim.scenarios import motion

from .conftest import RunningService
from .test_service_robust import geometry_yaml, replay

pytestmark = pytest.mark.integration

#: Frames left out at the start (the filters settle, the judge trusts them).
BURN_IN_FRAMES = 100


def test_a_hand_held_array_is_published_fused_with_its_own_filters_beside(
    start_kf_service: Callable[..., RunningService],
) -> None:
    scenario = motion.generate(0, duration_s=20.0)
    service = start_kf_service(geometry_yaml(scenario))
    got = replay(service, scenario)
    fused, own, truth = [], [], []
    for seq, frame in sorted(got.filtered.items()):
        if seq < BURN_IN_FRAMES or frame.own is None:
            continue
        fused.append([f.xyz for f in frame.fiducials])
        own.append([o.xyz for o in frame.own])
        truth.append(scenario.truth_mm[seq])
    assert len(fused) > 0.95 * (len(got.filtered) - BURN_IN_FRAMES)  # fused on nearly every frame
    error = np.linalg.norm(np.array(fused, dtype=float) - np.array(truth), axis=2)
    own_error = np.linalg.norm(np.array(own, dtype=float) - np.array(truth), axis=2)
    rms, own_rms = float(np.sqrt((error**2).mean())), float(np.sqrt((own_error**2).mean()))
    # the targets (benchmarks/rigid_fusion.py: ~0.097 mm on this stream)
    assert rms <= 0.10, rms
    assert error.max() <= 1.0, error.max()
    assert rms < 0.85 * own_rms, (rms, own_rms)
