"""Estimates of a covered fiducial: lever-arm gain, still anchor, step estimate, fusion."""

from __future__ import annotations

import numpy as np
import pytest

from kf_clients.sim.scenarios.paper import PAPER_GEOMETRY_MM
from kf_service.core.covered import StepEstimate, StillAnchor, fuse, reconstruction_gain
from kf_service.core.geometry import rigid_fit_masked


def others_of(row: int, n: int = 4) -> np.ndarray:
    mask = np.ones(n, dtype=bool)
    mask[row] = False
    return mask


@pytest.mark.parametrize("row", [0, 1, 2, 3])
def test_reconstruction_gain_predicts_the_rigid_fits_error(row: int) -> None:
    # Monte Carlo: reconstruct `row` from the others' noisy positions with the real fit,
    # and compare the error covariance with σ²·K (σ = 0.01 mm keeps it linear).
    rng = np.random.default_rng(7)
    rotation, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    rotation *= np.sign(np.linalg.det(rotation))
    truth = PAPER_GEOMETRY_MM @ rotation.T + np.array([10.0, -5.0, 1200.0])
    sigma = 0.01
    others = others_of(row)
    errors = []
    for _ in range(4000):
        noisy = truth + rng.normal(scale=sigma, size=truth.shape)
        fit = rigid_fit_masked(PAPER_GEOMETRY_MM, noisy, others)
        assert fit is not None
        errors.append(fit.rotation @ PAPER_GEOMETRY_MM[row] + fit.translation_mm - truth[row])
    measured = np.cov(np.array(errors).T) / sigma**2
    predicted = rotation @ reconstruction_gain(PAPER_GEOMETRY_MM, others, row) @ rotation.T
    assert np.trace(measured) == pytest.approx(np.trace(predicted), rel=0.1)
    # The largest direction of error is the predicted one.
    w, v = np.linalg.eigh(predicted)
    assert float(v[:, -1] @ measured @ v[:, -1]) == pytest.approx(w[-1], rel=0.1)


def test_reconstruction_gain_shows_fiducial_1s_lever_arm() -> None:
    traces = [np.trace(reconstruction_gain(PAPER_GEOMETRY_MM, others_of(r), r)) for r in range(4)]
    # ~14× per axis for fiducial 1 (docs/robustness.md), about 1× for fiducial 4.
    assert 150.0 < traces[0] < 250.0
    assert traces[3] < 1.5
    assert traces == sorted(traces, reverse=True)


def test_still_anchor_carries_the_reference_by_the_common_displacement() -> None:
    anchor = StillAnchor(4, history=10)
    base = PAPER_GEOMETRY_MM + 1000.0
    assert not anchor.start(0, others_of(0))  # no history yet
    for k in range(15):
        frame = base + 0.01 * k  # a slow common drift
        frame[0] += 0.5 if k >= 8 else 0.0  # the covered fiducial's filter moves off
        anchor.push(frame)
    assert anchor.start(0, others_of(0))
    # The reference is the oldest frame kept (k = 5), before the cover.
    now = base + 0.2
    estimate = anchor.estimate(0, now, others_of(0))
    assert estimate is not None
    np.testing.assert_allclose(estimate, base[0] + 0.2, atol=1e-12)
    # Only fiducials present at the reference carry it; without any, no estimate.
    assert anchor.estimate(0, now, np.zeros(4, dtype=bool)) is None
    assert anchor.estimate(1, now, others_of(1)) is None  # never anchored
    anchor.stop(0)
    assert anchor.estimate(0, now, others_of(0)) is None


def test_still_anchor_skips_frames_without_a_position() -> None:
    anchor = StillAnchor(4, history=6)
    base = PAPER_GEOMETRY_MM + 1000.0
    for k in range(6):
        frame = base.copy()
        if k < 3:
            frame[2] = np.nan  # fiducial 2 had no filter yet
        anchor.push(frame + 0.1 * k)
    assert anchor.start(2, others_of(2))
    estimate = anchor.estimate(2, base + 1.0, others_of(2))
    assert estimate is not None
    np.testing.assert_allclose(estimate, base[2] + 1.0, atol=1e-12)


def test_step_estimate_is_the_information_weighted_mean() -> None:
    step = StepEstimate()
    assert step.value() is None
    precise, vague = np.diag([0.01, 0.01, 0.01]), np.diag([1.0, 1.0, 100.0])
    step.add(np.array([0.5, 0.0, 0.0]), precise)
    step.add(np.array([1.5, 1.0, 3.0]), vague)
    known = step.value()
    assert known is not None
    b, cov = known
    expected_x = (0.5 / 0.01 + 1.5 / 1.0) / (1 / 0.01 + 1 / 1.0)
    assert b[0] == pytest.approx(expected_x)
    assert b[2] == pytest.approx((3.0 / 100.0) / (1 / 0.01 + 1 / 100.0))
    np.testing.assert_allclose(np.diag(cov), 1.0 / (1 / np.diag(precise) + 1 / np.diag(vague)))


def test_fuse_weights_by_covariance_per_direction() -> None:
    a, b = np.zeros(3), np.ones(3)
    np.testing.assert_allclose(fuse(a, np.eye(3), b, np.eye(3)), 0.5 * b)
    # a is precise along x only, b along z only: each wins its own direction.
    a_cov, b_cov = np.diag([1e-6, 1.0, 1.0]), np.diag([1.0, 1.0, 1e-6])
    np.testing.assert_allclose(fuse(a, a_cov, b, b_cov), [0.0, 0.5, 1.0], atol=1e-5)
