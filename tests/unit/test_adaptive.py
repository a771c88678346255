"""The motion-adaptive filter (service/core/adaptive): still precision, moving agility."""

from __future__ import annotations

import numpy as np
import pytest

from kf_clients.sim.scenarios import drift, fast, motion, paper, static
from kf_clients.sim.scenarios.base import Scenario
from kf_service.core import FilterBank, PaperNoise, WhiteJerkNoise
from kf_service.core.adaptive import MotionAdaptiveFilter, SwitchSettings
from kf_service.core.consistency import trimmed_mean_nis

R = (0.0225, 0.0225, 0.0441)


def adaptive() -> MotionAdaptiveFilter:
    return MotionAdaptiveFilter(
        4, PaperNoise(1e-6), WhiteJerkNoise(1e5), R, (1.0, 1.0, 1.0), SwitchSettings()
    )


def test_trimmed_mean_drops_the_largest() -> None:
    assert trimmed_mean_nis(np.array([1.0, 2.0, 3.0, 100.0])) == pytest.approx(2.0)
    assert trimmed_mean_nis(np.array([1.0, np.nan])) == pytest.approx(1.0)
    assert np.isnan(trimmed_mean_nis(np.array([np.nan, np.nan])))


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


# -- issue 14: a fast model past the moving one, drifts, coasting ------------------------


def three_models(n: int = 4) -> MotionAdaptiveFilter:
    return MotionAdaptiveFilter(
        n, PaperNoise(1e-6), WhiteJerkNoise(1e5), R, (1.0, 1.0, 1.0), SwitchSettings(),
        (1.0, 1e4, 1e6), WhiteJerkNoise(1e8),
    )  # fmt: skip


def distance_from_measurements(filt: MotionAdaptiveFilter, sc: Scenario) -> np.ndarray:
    dt = 1.0 / sc.rate_hz
    out = np.array([filt.step(z, dt if k else 1.0).position_mm for k, z in enumerate(sc.raw_mm)])
    start = round(sc.rate_hz)
    err: np.ndarray = np.linalg.norm(out - sc.raw_mm, axis=2)[start:]
    return err


@pytest.mark.parametrize("seed", [0, 1])
def test_the_fast_model_follows_motion_past_the_moving_one(seed: int) -> None:
    sc = fast.generate(seed, duration_s=30.0, dropout_fraction=0.0)
    filt = three_models()
    used_fast = []
    dt = 1.0 / sc.rate_hz
    out = []
    for k, z in enumerate(sc.raw_mm):
        out.append(filt.step(z, dt if k else 1.0).position_mm)
        used_fast.append(filt.fast)
    err = np.linalg.norm(np.array(out) - sc.raw_mm, axis=2)[120:]
    assert np.sqrt((err**2).mean()) < 0.3 and err.max() < 3.0
    assert 0.01 < np.mean(used_fast) < 0.5  # it was the output, for part of the time
    assert not filt.fast or filt.moving
    two = distance_from_measurements(adaptive(), sc)
    assert np.sqrt((two**2).mean()) > 3 * np.sqrt((err**2).mean())  # what it replaces


def test_on_the_paper_data_the_three_models_are_the_paper_filter() -> None:
    sc = paper.generate(2)
    filt = three_models()
    bank = FilterBank(4, PaperNoise(1e-6), R)
    for z in sc.raw_mm:
        np.testing.assert_array_equal(
            filt.step(z, 0.005).position_mm, bank.step(z, 0.005).position_mm
        )
        assert (
            not filt.moving and filt.fast_bank is not None and not filt.fast_bank.initialised.any()
        )


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_slow_drift_is_followed_and_true_stillness_is_not_left(seed: int) -> None:
    # At the real takes' noise (0.02 mm, R configured as 0.15² mm²) a 1–5 mm/s drift is
    # lagged by the paper's Q, yet its NIS stays far below enter_nis; its whiteness does not.
    sc = drift.generate(seed, duration_s=40.0)
    err = distance_from_measurements(three_models(), sc)
    assert np.sqrt((err**2).mean()) < 0.05 and err.max() < 0.15
    nis_alone = MotionAdaptiveFilter(
        4, PaperNoise(1e-6), WhiteJerkNoise(1e5), R, (1.0, 1.0, 1.0),
        SwitchSettings(lag_level=0.99), (1.0, 1e4, 1e6), WhiteJerkNoise(1e8),
    )  # fmt: skip
    old = distance_from_measurements(nis_alone, sc)
    assert np.sqrt((old**2).mean()) > 0.1
    still = static.generate(seed, duration_s=40.0, rate_hz=70.0, noise_std_mm=(0.02,) * 3)
    filt = three_models()
    for z in still.raw_mm:
        filt.step(z, 1.0 / 70.0)
        assert not filt.moving


def test_a_coasting_fiducial_loses_its_motion_in_the_moving_banks() -> None:
    filt = three_models(2)
    settings = filt.settings
    dt = 0.005
    z = np.zeros((2, 3))
    for k in range(400):  # a steady 200 mm/s: the array moves
        z = np.array([[1.0 * k, 0.0, 0.0], [1.0 * k, 100.0, 0.0]])
        filt.step(z, dt)
    assert filt.moving
    v0 = filt.moving_bank.x[1, 0, 1]
    assert v0 == pytest.approx(200.0, rel=0.05)
    frames = 100
    for k in range(frames):  # fiducial 2 hidden for 0.5 s
        z = np.array([[1.0 * (400 + k), 0.0, 0.0], [np.nan] * 3])
        filt.step(z, dt)
    keep = np.exp(-frames * dt / settings.coast_velocity_s)
    # The velocity decays (and the constant acceleration it may have had is gone).
    assert filt.moving_bank.x[1, 0, 1] == pytest.approx(v0 * keep, rel=0.05)
    assert abs(filt.moving_bank.x[1, 0, 2]) < 1.0
    assert filt.moving_bank.x[0, 0, 1] == pytest.approx(200.0, rel=0.05)  # the seen one not


def test_the_fast_bank_starts_holding_every_fiducial_the_moving_bank_holds() -> None:
    # A fiducial not seen when the fast bank starts must not be published as lost once
    # the fast bank is the output.
    sc = fast.generate(1, duration_s=20.0)  # with dropouts
    filt = three_models()
    dt = 1.0 / sc.rate_hz
    fast_frames = 0
    for k, z in enumerate(sc.raw_mm):
        result = filt.step(z, dt if k else 1.0)
        if filt.fast and filt.fast_bank is not None:
            fast_frames += 1
            np.testing.assert_array_equal(filt.fast_bank.initialised, filt.moving_bank.initialised)
            assert np.isfinite(result.position_mm[filt.moving_bank.initialised]).all()
    assert fast_frames > 20
