"""Noise calibration: R per axis from a still array, and telling a moving one apart."""

from __future__ import annotations

import numpy as np
import pytest

from kf_clients import analysis
from kf_clients.sim.scenarios import PAPER_NOISE_STD_MM, generator
from kf_clients.sim.scenarios.paper import generate, paper_truth


def still_frames(seed: int, n_frames: int = 1000) -> np.ndarray:
    """The paper's four fiducials held at their start pose, with the paper's noise."""
    truth = np.repeat(paper_truth(1)[:1], n_frames, axis=0)
    rng = np.random.default_rng(seed)
    return truth + rng.normal(size=truth.shape) * np.asarray(PAPER_NOISE_STD_MM)


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4])
def test_recovers_the_simulated_noise_within_5_percent(seed: int) -> None:
    est = analysis.estimate_noise(still_frames(seed))
    assert est.still
    np.testing.assert_allclose(est.std_mm, PAPER_NOISE_STD_MM, rtol=0.05)
    np.testing.assert_allclose(np.sqrt(est.diff_var_mm2), PAPER_NOISE_STD_MM, rtol=0.05)
    assert est.dof.tolist() == [4 * 999] * 3
    assert np.all(est.ci95_mm2[:, 0] < est.var_mm2) and np.all(est.var_mm2 < est.ci95_mm2[:, 1])


def test_interval_covers_the_truth_about_95_percent_of_the_time() -> None:
    true_var = np.square(PAPER_NOISE_STD_MM)
    covered = 0
    trials = 200
    for seed in range(trials):
        est = analysis.estimate_noise(still_frames(seed, n_frames=200))
        covered += int(np.sum((est.ci95_mm2[:, 0] <= true_var) & (true_var <= est.ci95_mm2[:, 1])))
    rate = covered / (3 * trials)
    assert 0.92 <= rate <= 0.98  # binomial sd over 600 draws is about 0.9 %


def test_chi2_quantile_is_close_to_tabulated_values() -> None:
    # Tabulated chi-square quantiles (e.g. any statistics handbook).
    assert analysis.chi2_quantile(1.959963984540054, 100) == pytest.approx(129.561, rel=1e-3)
    assert analysis.chi2_quantile(-1.959963984540054, 100) == pytest.approx(74.222, rel=1e-3)


def test_missing_samples_are_ignored() -> None:
    frames = still_frames(7)
    frames[::3, 1] = np.nan  # fiducial 2 unseen one frame in three
    est = analysis.estimate_noise(frames)
    assert est.dof[0] == 3 * 999 + (1000 - 334 - 1)
    np.testing.assert_allclose(est.std_mm, PAPER_NOISE_STD_MM, rtol=0.05)


def test_the_moving_paper_array_is_not_still_and_the_drift_blind_estimate_holds() -> None:
    scenario = generate(seed=5)  # translates by about 1.25 mm in 5 s and rotates
    est = analysis.estimate_noise(scenario.raw_mm)
    assert not est.still
    assert np.all(est.drift_mm > est.drift_limit_mm)
    np.testing.assert_allclose(np.sqrt(est.recommended_r_mm2), PAPER_NOISE_STD_MM, rtol=0.05)


def test_a_slow_drift_of_half_a_noise_sigma_still_counts_as_still() -> None:
    frames = still_frames(8)
    frames[:, :, 0] += np.linspace(0.0, 0.5 * PAPER_NOISE_STD_MM[0], 1000)[:, None]
    assert analysis.estimate_noise(frames).still


def test_too_few_samples_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="too few"):
        analysis.estimate_noise(still_frames(0, n_frames=5))


@pytest.mark.parametrize("seed", [0, 1])
def test_recovers_the_static_scenarios_noise(seed: int) -> None:
    scenario = generator("static")(seed=seed, duration_s=10.0)
    est = analysis.estimate_noise(scenario.raw_mm)
    assert est.still
    np.testing.assert_allclose(est.std_mm, PAPER_NOISE_STD_MM, rtol=0.05)


def test_recovers_an_overridden_noise() -> None:
    noise = (0.05, 0.08, 0.3)
    est = analysis.estimate_noise(
        generator("static")(seed=4, duration_s=10.0, noise_std_mm=noise).raw_mm
    )
    np.testing.assert_allclose(est.std_mm, noise, rtol=0.05)
