"""Spike gate, windowed tests and hysteresis (service/core/occlusion), frame by frame."""

from __future__ import annotations

import numpy as np
import pytest

from kf_service.core.occlusion import (
    LatchSettings,
    OcclusionLatch,
    StepTest,
    WindowMean,
    nis_gate,
)


def test_gate_rejects_one_spiking_fiducial() -> None:
    nis = np.array([2.0, 400.0, 1.0, 3.0])
    rejected = nis_gate(nis, 30.0, np.zeros(4, dtype=np.int64), 2)
    assert rejected.tolist() == [False, True, False, False]


def test_gate_keeps_everything_when_most_fiducials_jump_together() -> None:
    nis = np.array([200.0, 400.0, 90.0, 3.0])
    assert not nis_gate(nis, 30.0, np.zeros(4, dtype=np.int64), 2).any()


def test_gate_gives_up_on_a_fiducial_after_max_consecutive_frames_over() -> None:
    nis = np.array([2.0, 400.0, 1.0, np.nan])
    assert nis_gate(nis, 30.0, np.array([0, 1, 0, 0]), 2)[1]
    assert not nis_gate(nis, 30.0, np.array([0, 2, 0, 0]), 2).any()
    assert not nis_gate(nis, 30.0, np.array([0, 7, 0, 0]), 2).any()


def test_window_mean_skips_missing_rows_and_forgets_old_frames() -> None:
    w = WindowMean(2, 3)
    for k in range(5):
        frame = np.array([[float(k)] * 3, [np.nan] * 3 if k == 4 else [1.0] * 3])
        w.push(frame)
    np.testing.assert_allclose(w.mean()[0], [3.0] * 3)  # frames 2, 3, 4
    assert w.count.tolist() == [3.0, 2.0]
    w.clear(np.array([True, False]))
    assert np.isnan(w.mean()[0]).all()


@pytest.mark.parametrize("seed", [0, 1])
def test_step_statistic_is_about_chi2_3_without_a_step(seed: int) -> None:
    rng = np.random.default_rng(seed)
    r = np.array([0.0225, 0.0225, 0.0441])
    test = StepTest(4, 20, r)
    zero = np.zeros((4, 3))
    stats = []
    for k in range(2000):
        test.push(rng.normal(size=(4, 3)) * np.sqrt(r), zero, zero, zero + 1e-6)
        if k >= 21 and k % 21 == 0:  # non-overlapping windows
            stats.append(test.statistic(0.005))
    # The median removal takes some variance out: a little under 3 dof on average.
    assert 2.0 < float(np.mean(stats)) < 3.2


def test_step_test_sees_a_step_on_one_fiducial_and_not_a_common_drift() -> None:
    rng = np.random.default_rng(4)
    r = np.array([0.0225, 0.0225, 0.0441])
    test = StepTest(4, 20, r)
    base = np.zeros((4, 3))
    std = np.full((4, 3), 0.02)
    zero = np.zeros((4, 3))
    stats = []
    for k in range(60):
        drift = np.array([0.01 * k, 0.0, 0.0])  # the whole array creeps: not a step
        truth = base + drift
        z = truth + rng.normal(size=(4, 3)) * np.sqrt(r)
        if k >= 30:
            z[2] += np.array([0.0, 0.4, 0.0])
        # The filter's output: here simply the truth (a perfect still filter).
        test.push(z, truth, zero + np.array([0.01 * 200, 0, 0]), std)
        stats.append(test.statistic(1 / 200))
    stats_arr = np.array(stats)
    assert np.nanmax(stats_arr[21:30]) < 20
    assert stats_arr[49, 2] > 60
    assert np.delete(stats_arr[49], 2).max() < 20


def test_latch_raises_after_confirm_frames_and_clears_after_quiet_frames() -> None:
    latch = OcclusionLatch(
        4, LatchSettings(on_level=30, off_level=10, confirm_frames=3, clear_frames=2)
    )
    for _ in range(2):
        latch.update_raise(1, 50.0)
    assert not latch.latched.any()
    latch.update_raise(1, 50.0)
    assert latch.latched.tolist() == [False, True, False, False]
    latch.update_clear(1, 5.0)
    latch.update_clear(1, 20.0)  # not quiet: the count starts again
    latch.update_clear(1, 5.0)
    assert latch.latched[1]
    latch.update_clear(1, 5.0)
    assert not latch.latched.any()


def test_latch_needs_consecutive_frames_of_the_same_candidate() -> None:
    latch = OcclusionLatch(4, LatchSettings(confirm_frames=3))
    for candidate in (0, 1, 0, 1, 0, 1):
        latch.update_raise(candidate, 100.0)
    assert not latch.latched.any()
