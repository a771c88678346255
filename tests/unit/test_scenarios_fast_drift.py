"""The fast and drift scenarios: documented bounds, dropouts as recorded, noise, seeds."""

from __future__ import annotations

import numpy as np
import pytest

from kf_clients.sim.scenarios import NAMES, drift, fast, generator


def speeds_and_accels(truth_mm: np.ndarray, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    dt = 1.0 / rate_hz
    speed = np.linalg.norm(np.diff(truth_mm, axis=0) / dt, axis=2)
    accel = np.linalg.norm(np.diff(truth_mm, 2, axis=0) / dt**2, axis=2)
    return speed, accel


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fast_stays_within_its_speed_and_acceleration_bounds(seed: int) -> None:
    sc = fast.generate(seed, duration_s=60.0)
    assert sc.rate_hz == 120.0 and sc.n_frames == 7200
    speed, accel = speeds_and_accels(sc.truth_mm, sc.rate_hz)
    assert speed.max() <= fast.MAX_SPEED_MM_S
    assert accel.max() <= fast.MAX_ACCEL_MM_S2
    # It is a fast stream: swings past 1.5 m/s and 10 m/s², and true pauses.
    assert speed.max() > 1500.0 and accel.max() > 10_000.0
    assert (speed.max(axis=1) < 1e-9).mean() > 0.05


def test_motion_past_the_model_keeps_its_own_bounds() -> None:
    sc = fast.generate(3, duration_s=30.0, rate_hz=70.0, max_speed_mm_s=5000.0,
                       max_accel_mm_s2=1e5)  # fmt: skip
    speed, accel = speeds_and_accels(sc.truth_mm, sc.rate_hz)
    assert speed.max() <= 5000.0 and accel.max() <= 1e5
    assert speed.max() > 3000.0 and accel.max() > 30_000.0


def test_fast_is_rigid_with_its_noise_and_reproducible() -> None:
    a = fast.generate(4, duration_s=20.0)
    b = fast.generate(4, duration_s=20.0)
    assert a.raw_mm.tobytes() == b.raw_mm.tobytes() and a.events == b.events
    other = fast.generate(5, duration_s=20.0)
    assert not np.array_equal(np.nan_to_num(a.raw_mm), np.nan_to_num(other.raw_mm))
    g = a.geometry_mm
    np.testing.assert_allclose(g.mean(axis=0), 0.0, atol=1e-12)
    for i, j in ((0, 1), (0, 3), (1, 2), (2, 3)):
        distances = np.linalg.norm(a.truth_mm[:, i] - a.truth_mm[:, j], axis=1)
        np.testing.assert_allclose(distances, np.linalg.norm(g[i] - g[j]), rtol=1e-9)
    error = (a.raw_mm - a.truth_mm).reshape(-1, 3)
    error = error[np.isfinite(error).all(axis=1)]
    np.testing.assert_allclose(error.std(axis=0), fast.NOISE_STD_MM, rtol=0.05)


@pytest.mark.parametrize("seed", [0, 7])
def test_fast_dropouts_are_exactly_the_recorded_spells(seed: int) -> None:
    sc = fast.generate(seed, duration_s=120.0)
    missing = np.isnan(sc.raw_mm).any(axis=2)
    assert np.array_equal(missing, np.isnan(sc.raw_mm).all(axis=2))
    expected = np.zeros_like(missing)
    longest = 0
    for label, first, end in sc.events:
        kind, fid = label.split(":")
        assert kind == "missing" and end - first >= 1
        assert not expected[first:end, int(fid) - 1].any()  # spells never overlap
        expected[first:end, int(fid) - 1] = True
        longest = max(longest, end - first)
    assert np.array_equal(missing, expected)
    assert longest <= round(fast.MAX_GAP_S * sc.rate_hz)
    assert longest > 0.33 * sc.rate_hz  # some gaps outlast the service's `lost`
    lead_in = round(fast.LEAD_IN_S * sc.rate_hz)
    assert not missing[:lead_in].any()
    share = missing[lead_in:].mean(axis=0)
    assert (np.abs(share - fast.DROPOUT_FRACTION) < 0.12).all(), share
    assert abs(share.mean() - fast.DROPOUT_FRACTION) < 0.06
    assert sc.frame_sent.all() and np.isfinite(sc.truth_mm).all()


def test_fast_without_dropouts_and_with_another_geometry() -> None:
    g = np.array([[1.0, 0, 0], [-1, 0, 0], [0, 1, 0], [0, 0, 1]]) * 50.0
    sc = fast.generate(0, duration_s=5.0, dropout_fraction=0.0, geometry_mm=g)
    assert np.isfinite(sc.raw_mm).all() and sc.events == []
    np.testing.assert_array_equal(sc.geometry_mm, g)
    with pytest.raises(ValueError, match="dropout_fraction"):
        fast.generate(0, dropout_fraction=1.0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_drift_is_slow_and_still_between_drifts(seed: int) -> None:
    sc = drift.generate(seed, duration_s=60.0)
    assert sc.rate_hz == 70.0
    speed, accel = speeds_and_accels(sc.truth_mm, sc.rate_hz)
    assert speed.max() <= drift.SPEED_MM_S[1] and speed.max() > 0.5 * drift.SPEED_MM_S[1]
    assert accel.max() < 20.0
    drifting = np.zeros(sc.n_frames, dtype=bool)
    for label, first, end in sc.events:
        assert label == "drift"
        drifting[first:end] = True
        assert speed[first : end - 1].max() > drift.SPEED_MM_S[0] * 0.5
    # Outside the drifts the array is exactly still.
    still = ~drifting[1:] & ~drifting[:-1]
    assert still.mean() > 0.1
    assert speed[still].max() == 0.0


def test_drift_peaks_at_the_speed_asked_for_with_its_noise() -> None:
    sc = drift.generate(2, duration_s=60.0, speed_mm_s=(3.0, 3.0))
    speed, _ = speeds_and_accels(sc.truth_mm, sc.rate_hz)
    for _, first, end in sc.events:
        if end - first > 2 * sc.rate_hz:  # a drift that ran its course
            # The centre carries at least 70 % of the peak, the turn the rest.
            assert 0.7 * 3.0 < speed[first : end - 1].max() <= 3.0
    error = (sc.raw_mm - sc.truth_mm).reshape(-1, 3)
    np.testing.assert_allclose(error.std(axis=0), drift.NOISE_STD_MM, rtol=0.03)
    again = drift.generate(2, duration_s=60.0, speed_mm_s=(3.0, 3.0))
    assert again.raw_mm.tobytes() == sc.raw_mm.tobytes()


def test_registry_feeds_both_to_kf_sim() -> None:
    assert "fast" in NAMES and "drift" in NAMES
    assert generator("fast") is fast.generate and generator("drift") is drift.generate
