"""Array-wide consistency statistics (service/core/consistency): trimmed NIS, whiteness."""

from __future__ import annotations

import math

import numpy as np
import pytest

from kf_service.core.consistency import Whiteness, trimmed_mean_nis

R = np.array([0.0225, 0.0225, 0.0441])


def run(w: Whiteness, innovations: np.ndarray) -> float:
    out = math.nan
    for y in innovations:
        out = w.update(y)
    return out


def test_trimmed_mean_drops_the_largest() -> None:
    assert trimmed_mean_nis(np.array([1.0, 2.0, 3.0, 100.0])) == pytest.approx(2.0)
    assert math.isnan(trimmed_mean_nis(np.array([np.nan] * 4)))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_white_innovations_have_no_autocorrelation(seed: int) -> None:
    rng = np.random.default_rng(seed)
    rho = run(Whiteness(4, 0.1, R), rng.normal(size=(2000, 4, 3)) * np.sqrt(R))
    assert abs(rho) < 0.2


@pytest.mark.parametrize("scale", [1e-2, 1.0, 1e2], ids=["small", "unit", "large"])
def test_a_persistent_bias_is_seen_whatever_the_noise_scale(scale: float) -> None:
    # ρ ≈ b² / (b² + σ²): the statistic does not depend on how the noise compares with R.
    rng = np.random.default_rng(5)
    sigma, bias = 0.02 * scale, 0.03 * scale
    y = rng.normal(size=(3000, 4, 3)) * sigma + bias
    rho = run(Whiteness(4, 0.1, R), y)
    assert rho == pytest.approx(bias**2 / (bias**2 + sigma**2), abs=0.12)
    assert rho > 0.5


def test_one_biased_fiducial_does_not_answer_for_the_array() -> None:
    rng = np.random.default_rng(6)
    y = rng.normal(size=(2000, 4, 3)) * 0.02
    y[:, 2] += 0.5  # one fiducial shifted (covered): its innovations are far from white
    w = Whiteness(4, 0.1, R)
    assert run(w, y) < 0.2
    y[:, 1] += 0.5  # a second one too: the median is now two biased of four
    assert run(Whiteness(4, 0.1, R), y) > 0.5


def test_gaps_break_the_pairs_and_reset_forgets() -> None:
    w = Whiteness(3, 0.1, R, min_pairs=10)
    y = np.full((40, 3, 3), 0.1)
    y[::2, 0] = np.nan  # row 0 never has two updated frames in a row
    rho = run(w, y)
    assert rho == pytest.approx(1.0)  # rows 1 and 2 (constant): fully correlated
    assert w._pairs[0] == 0
    w.reset()
    assert math.isnan(w.update(np.full((3, 3), 0.1)))
    w.forget([1])
    assert w._pairs[1] == 0
