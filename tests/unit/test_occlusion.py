"""Spike gate, windowed tests and hysteresis (service/core/occlusion), frame by frame."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.typing import NDArray

from kf_service.core.occlusion import (
    LatchSettings,
    OcclusionLatch,
    StepTest,
    WindowMean,
    gate_rows,
)

from . import numpy_references as reference

FloatArray = NDArray[np.float64]


def nis_gate(nis: FloatArray, gate: float, over_run: NDArray[np.int64], limit: int) -> FloatArray:
    """``gate_rows`` on arrays, checked against the numpy reference on every call."""
    rows = gate_rows(nis.tolist(), gate, over_run.tolist(), limit)
    assert rows == reference.nis_gate(nis, gate, over_run, limit).tolist()
    return np.array(rows)


def test_gate_rejects_one_spiking_fiducial() -> None:
    nis = np.array([2.0, 400.0, 1.0, 3.0])
    rejected = nis_gate(nis, 30.0, np.zeros(4, dtype=np.int64), 2)
    assert rejected.tolist() == [False, True, False, False]


def test_gate_keeps_everything_when_most_fiducials_jump_together() -> None:
    nis = np.array([200.0, 400.0, 90.0, 3.0])
    assert not nis_gate(nis, 30.0, np.zeros(4, dtype=np.int64), 2).any()


def test_gate_rejects_nothing_with_fewer_than_three_fiducials_seen() -> None:
    # With one or two seen, a fiducial jumping looks like the array turning about the
    # other: there are not two others that agree with their predictions.
    no_runs = np.zeros(4, dtype=np.int64)
    assert not nis_gate(np.array([2.0, 400.0, np.nan, np.nan]), 30.0, no_runs, 2).any()
    assert not nis_gate(np.array([np.nan, 400.0, np.nan, np.nan]), 30.0, no_runs, 2).any()
    assert nis_gate(np.array([2.0, 400.0, 1.0, np.nan]), 30.0, no_runs, 2).tolist() == [
        False, True, False, False,
    ]  # fmt: skip


def test_gate_gives_up_on_a_fiducial_after_max_consecutive_frames_over() -> None:
    nis = np.array([2.0, 400.0, 1.0, np.nan])
    assert nis_gate(nis, 30.0, np.array([0, 1, 0, 0]), 2)[1]
    assert not nis_gate(nis, 30.0, np.array([0, 2, 0, 0]), 2).any()
    assert not nis_gate(nis, 30.0, np.array([0, 7, 0, 0]), 2).any()


def test_gate_is_its_numpy_reference_on_random_frames() -> None:
    rng = np.random.default_rng(9)
    for _ in range(2000):
        n = int(rng.integers(1, 7))
        nis = rng.choice([0.5, 10.0, 29.0, 31.0, 400.0, np.nan, np.inf], size=n)
        runs = rng.integers(0, 4, size=n)
        assert gate_rows(nis.tolist(), 30.0, runs.tolist(), 2) == (
            reference.nis_gate(nis, 30.0, runs, 2).tolist()
        )


def window_mean(w: WindowMean) -> FloatArray:
    return np.array(w.mean_rows())


def test_window_mean_skips_missing_rows_and_forgets_old_frames() -> None:
    w = WindowMean(2, 3)
    for k in range(5):
        frame = [[float(k)] * 3, [np.nan] * 3 if k == 4 else [1.0] * 3]
        w.push_rows(frame)
    np.testing.assert_allclose(window_mean(w)[0], [3.0] * 3)  # frames 2, 3, 4
    assert w.count_rows == [3.0, 2.0]
    w.clear(np.array([True, False]))
    assert np.isnan(window_mean(w)[0]).all()


def test_window_mean_of_an_emptied_row_divides_by_zero_as_numpy_does() -> None:
    # Frames that leave the window are subtracted from the running sum, which can leave
    # a rounding residue: its mean over no frame is ±inf, as numpy's division gives.
    w = WindowMean(1, 2)
    for row in ([0.1, 0.0, -0.1], [0.2, 0.0, -0.2], [np.nan] * 3, [np.nan] * 3):
        w.push_rows([row])
    x, y, z = window_mean(w)[0]
    assert w.count_rows == [0.0]
    assert np.isnan(y) and np.isinf(x) and np.isinf(z) and x == -z


def test_window_mean_is_its_numpy_reference() -> None:
    rng = np.random.default_rng(12)
    w, ref = WindowMean(4, 7), reference.WindowMean(4, 7)
    for k in range(3000):
        frame = rng.normal(size=(4, 3)) * 10.0 ** rng.uniform(-3, 2)
        frame[rng.random(4) < 0.2] = np.nan
        w.push_rows(frame.tolist())
        ref.push(frame)
        if k % 97 == 0:
            rows = rng.random(4) < 0.3
            w.clear(rows)
            ref.clear(rows)
        assert w.count_rows == ref.count.tolist()
        np.testing.assert_allclose(window_mean(w), ref.mean(), rtol=1e-12, atol=1e-12)


R_PAPER = np.array([0.0225, 0.0225, 0.0441])  # the paper's noise, mm² per axis


def _still_stream(
    seed: int, frames: int, step_from: int | None = None, step_mm: FloatArray | None = None
) -> FloatArray:
    """Step statistics of four still fiducials whose filter knows the truth, (frames, 4).

    The truth is 0; fiducial 1 (row 1) is shifted by ``step_mm`` from ``step_from`` on.
    """
    rng = np.random.default_rng(seed)
    test = StepTest(4, 20, R_PAPER)
    zero = np.zeros((4, 3))
    out = np.empty((frames, 4))
    for k in range(frames):
        z = rng.normal(size=(4, 3)) * np.sqrt(R_PAPER)
        if step_from is not None and step_mm is not None and k >= step_from:
            z[1] += step_mm
        test.push(z, zero, zero, zero + 1e-6)
        out[k] = test.statistic_rows(0.005)
    return out


@pytest.mark.parametrize("seed", [0, 1])
def test_step_statistic_is_chi2_3_without_a_step(seed: int) -> None:
    stats = _still_stream(seed, 20_000)[21::21].ravel()  # non-overlapping windows
    # A common displacement within noise is not subtracted, so nothing of a fiducial's
    # own noise is taken out with it: mean 3 (χ², 3 dof; ±0.04 for 3 800 values) ...
    assert 2.85 < float(np.mean(stats)) < 3.15
    # ... and the tail the raise level is read on: 1 % above χ²₃'s 99 % point, 11.34.
    assert 0.006 < float(np.mean(stats > 11.34)) < 0.014


def test_a_0_3_mm_step_along_the_noisiest_axis_has_its_full_noncentrality() -> None:
    # One window entirely inside a 0.3 mm step along z (σ = 0.21 mm): non-centrality
    # λ = W·b²/σ² = 20 · 0.09 / 0.0441 = 40.8, so P(statistic > 30) = 0.86 (χ²₃(λ)).
    # A hard median subtraction would add the median's noise (0.30 σ²/W) to the step's,
    # and the common-drift tests below show what the soft threshold still removes.
    first = 40
    at_full: list[float] = []
    others: list[float] = []
    for seed in range(200):
        stats = _still_stream(seed, first + 20, first, np.array([0.0, 0.0, 0.3]))
        at_full.append(float(stats[first + 19, 1]))
        others.append(float(np.delete(stats[first + 19], 1).max()))
    assert 0.79 < float(np.mean(np.array(at_full) > 30.0)) < 0.93
    # The others stay below the clearing level (the judge names one only while they do).
    assert float(np.mean(np.array(others) < 12.0)) > 0.9


def _after_shifts(shifts_mm: FloatArray, seed: int = 7) -> FloatArray:
    """The statistic 20 frames after the four fiducials moved by ``shifts_mm`` (4, 3)."""
    rng = np.random.default_rng(seed)
    test = StepTest(4, 20, R_PAPER)
    zero = np.zeros((4, 3))
    for k in range(60):
        z = rng.normal(size=(4, 3)) * np.sqrt(R_PAPER)
        if k >= 40:
            z += shifts_mm
        test.push(z, zero, zero, zero + 1e-6)
    return np.array(test.statistic_rows(0.005))


def test_a_moving_array_makes_the_test_abstain() -> None:
    # The whole array jumps: without any removal each statistic would be ≈ 20·16.8 ≈ 340.
    assert np.isnan(_after_shifts(np.tile([0.4, -0.3, 0.5], (4, 1)))).all()
    # A tilt about an axis near fiducials 3 and 4: fiducial 1 moves most, 2 a little,
    # so that removing the common part would leave 1 alone; 2 moving against its own
    # past (raw statistic ≈ 20·0.0625/0.0441 ≈ 28 > MOVED_LEVEL) gives it away.
    tilt = np.array([[0.0, 0.0, 0.5], [0.0, 0.0, 0.25], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    assert np.isnan(_after_shifts(tilt)).all()
    # One fiducial alone: the others did not move, so the test speaks.
    alone = np.zeros((4, 3))
    alone[0, 2] = 0.5
    stats = _after_shifts(alone)
    assert stats[0] > 60.0 and np.delete(stats, 0).max() < 12.0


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
        stats.append(test.statistic_rows(1 / 200))
    stats_arr = np.array(stats)
    assert np.nanmax(stats_arr[21:30]) < 20
    assert stats_arr[49, 2] > 60
    assert np.delete(stats_arr[49], 2).max() < 20


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_step_statistic_is_its_numpy_reference(seed: int) -> None:
    # Filters that lag and follow, unseen rows, a step on one fiducial, a drift of all,
    # moving-array frames (abstentions) and forgotten rows.
    rng = np.random.default_rng(seed)
    test, ref = StepTest(4, 20, R_PAPER), reference.StepTest(4, 20, R_PAPER)
    compared = abstained = 0
    for k in range(1500):
        truth = np.zeros((4, 3)) + 0.002 * k * np.array([1.0, 0.0, 0.0])
        if 600 <= k < 700:
            truth = truth + 0.05 * (k - 600)  # the array moves
        z = truth + rng.normal(size=(4, 3)) * np.sqrt(R_PAPER)
        if k >= 300:
            z[1] += np.array([0.0, 0.3, 0.1])
        z[rng.random(4) < 0.1] = np.nan
        position = truth + rng.normal(size=(4, 3)) * 0.02
        velocity = rng.normal(size=(4, 3)) * 0.5
        std = np.full((4, 3), 0.03) * (1.0 + rng.random((4, 3)))
        test.push(z, position, velocity, std)
        ref.push(z, position, velocity, std)
        if k % 211 == 0:
            rows = rng.random(4) < 0.3
            test.clear(rows)
            ref.clear(rows)
        got, want = np.array(test.statistic_rows(0.005)), ref.statistic(0.005)
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
        compared += int(np.isfinite(want).any())
        abstained += int(np.isnan(want).all())
    assert compared > 500 and abstained > 50  # both branches were compared


def test_latch_raises_after_confirm_frames_and_clears_after_quiet_frames() -> None:
    latch = OcclusionLatch(
        4, LatchSettings(on_level=30, off_level=10, confirm_frames=3, clear_frames=2)
    )
    for _ in range(2):
        assert not latch.update_raise(1, 50.0)
    assert not latch.latched.any()
    assert latch.update_raise(1, 50.0)  # True: latched on this frame
    assert latch.latched.tolist() == [False, True, False, False]
    assert not latch.update_raise(1, 50.0)  # already latched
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


def test_a_candidate_of_the_step_test_alone_needs_step_confirm_frames() -> None:
    # A reach that starts with one fiducial looks like its step for a few frames; a
    # candidate only the step test names must outlast that, one named by geometry not.
    settings = LatchSettings(confirm_frames=3, step_confirm_frames=8)
    by_step, by_geometry = OcclusionLatch(4, settings), OcclusionLatch(4, settings)
    for frame in range(1, 9):
        by_step.update_raise(1, 50.0, by_geometry=False)
        by_geometry.update_raise(1, 50.0, by_geometry=True)
        assert by_geometry.latched[1] == (frame >= 3)
        assert by_step.latched[1] == (frame >= 8)
