"""The motion-adaptive filter (service/core/adaptive): still precision, moving agility."""

from __future__ import annotations

import numpy as np
import pytest

from kf_clients.sim.scenarios import motion, paper
from kf_service.core import FilterBank, PaperNoise, WhiteJerkNoise
from kf_service.core.adaptive import MotionAdaptiveFilter, SwitchSettings, predict, trimmed_mean_nis

R = (0.0225, 0.0225, 0.0441)


def adaptive() -> MotionAdaptiveFilter:
    return MotionAdaptiveFilter(
        4, PaperNoise(1e-6), WhiteJerkNoise(1e5), R, (1.0, 1.0, 1.0), SwitchSettings()
    )


def test_trimmed_mean_drops_the_largest() -> None:
    assert trimmed_mean_nis(np.array([1.0, 2.0, 3.0, 100.0])) == pytest.approx(2.0)
    assert trimmed_mean_nis(np.array([1.0, np.nan])) == pytest.approx(1.0)
    assert np.isnan(trimmed_mean_nis(np.array([np.nan, np.nan])))


def test_predict_matches_the_next_step_innovation() -> None:
    rng = np.random.default_rng(0)
    bank = FilterBank(3, WhiteJerkNoise(1e4), R)
    for _ in range(10):
        bank.step(rng.normal(size=(3, 3)), 0.005)
    z = rng.normal(size=(3, 3))
    prior = predict(bank, 0.005)
    result = bank.step(z, 0.005)
    np.testing.assert_allclose(z - prior.position_mm, result.innovation_mm, atol=1e-12)
    np.testing.assert_allclose(prior.var_mm2, result.innovation_var_mm2, rtol=1e-12)


@pytest.mark.parametrize("seed", [0, 1])
def test_on_the_paper_data_it_is_the_paper_filter(seed: int) -> None:
    sc = paper.generate(seed)
    filt = adaptive()
    bank = FilterBank(4, PaperNoise(1e-6), R)
    for z in sc.raw_mm:
        a = filt.step(z, 0.005)
        b = bank.step(z, 0.005)
        assert not filt.moving
        np.testing.assert_array_equal(a.position_mm, b.position_mm)


@pytest.mark.parametrize("seed", [0, 1])
def test_hand_held_error_is_that_of_the_moving_model(seed: int) -> None:
    sc = motion.generate(seed, duration_s=20.0)
    filt = adaptive()
    out = np.array([filt.step(z, 0.005).position_mm for z in sc.raw_mm])
    err = np.linalg.norm(out - sc.truth_mm, axis=2)[100:]
    assert np.sqrt((err**2).mean()) < 0.2
    assert err.max() < 1.0


def test_switches_to_moving_when_the_array_starts_and_back_when_it_stops() -> None:
    filt = adaptive()
    rng = np.random.default_rng(2)
    base = paper.PAPER_FIDUCIALS_MM
    modes = []
    for k in range(1200):
        t = k * 0.005
        # still 2 s, a 1 s constant-acceleration reach to 50 mm/s and stop, then still
        x = 0.0 if t < 2 else 25.0 * min(t - 2, 1.0) ** 2 * (3 - 2 * min(t - 2, 1.0))
        z = base + np.array([x, 0.0, 0.0]) + rng.normal(size=(4, 3)) * np.sqrt(R)
        filt.step(z, 0.005)
        modes.append(filt.moving)
    assert not any(modes[:400])
    assert any(modes[400:600])
    assert not any(modes[-100:])
