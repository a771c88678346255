"""``onset.step_in_motion``: the step on a moving fiducial's own track."""

from __future__ import annotations

import numpy as np
import pytest

from kf_service.core.onset import step_in_motion

R = np.array([0.0225, 0.0225, 0.0441])


def _track(
    seed: int, step_mm: np.ndarray, onset: int, n: int = 80
) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.005
    # A reach: tens of mm/s, curving (a cubic the fit can follow).
    curve = np.outer(t, [40.0, -25.0, 10.0]) + np.outer(t**2, [300.0, 150.0, -80.0])
    curve += np.outer(t**3, [-900.0, 400.0, 200.0])
    z = curve + rng.normal(size=(n, 3)) * np.sqrt(R)
    z[onset:] += step_mm
    z[onset - 1] = np.nan  # the placement spike, gated
    return z, t


@pytest.mark.parametrize("seed", range(5))
def test_a_step_on_a_curving_track_is_found_within_its_variance(seed: int) -> None:
    step = np.array([0.3, -0.2, 0.25])
    z, t = _track(seed, step, onset=55)
    found = step_in_motion(z, t, R)
    assert found is not None
    b, var = found
    assert (np.abs(b - step) < 4.0 * np.sqrt(var)).all()
    assert (np.sqrt(var) < 0.15).all()  # a useful prior, not a shrug


def test_no_step_no_estimate_and_too_short_a_span() -> None:
    z, t = _track(0, np.zeros(3), onset=55)
    assert step_in_motion(z, t, R) is None
    z, t = _track(0, np.array([1.0, 0.0, 0.0]), onset=15, n=22)
    assert step_in_motion(z, t, R) is None
