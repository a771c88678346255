"""Estimates of a covered fiducial: lever-arm gain, still anchor, step estimate, fusion."""

from __future__ import annotations

import numpy as np
import pytest

from kf_clients.sim.scenarios.paper import PAPER_GEOMETRY_MM
from kf_service.core.covered import StepEstimate, StillAnchor, fuse, inv3, reconstruction_gain
from kf_service.core.geometry import RigidFitter
from kf_service.core.settings import GeometrySettings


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
        fit = RigidFitter(PAPER_GEOMETRY_MM).fit(noisy, others)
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


#: The drift regression's lag: the default clearing window.
LAG = GeometrySettings.clear_window
R_MM2 = np.array([0.0225, 0.0225, 0.0441])


def still_stream(
    rng: np.random.Generator, frames: int, onset: int, step: np.ndarray, drift_mm: float
) -> tuple[np.ndarray, np.ndarray]:
    """Truth (T, 4, 3) of a drifting still array and measurements with fiducial 1 shifted
    by ``step`` from ``onset`` on; the "filtered" positions are the truth itself."""
    base = PAPER_GEOMETRY_MM + 1000.0
    truth = base + drift_mm * np.arange(frames)[:, None, None]
    z = truth + rng.normal(size=truth.shape) * np.sqrt(R_MM2)
    z[onset:, 0] += step
    return truth, z


def test_still_anchor_finds_the_onset_and_carries_the_position() -> None:
    rng = np.random.default_rng(3)
    step = np.array([0.0, 0.0, 0.5])  # along the normal: what the pose cannot see
    truth, z = still_stream(rng, 80, onset=60, step=step, drift_mm=0.002)
    anchor = StillAnchor(4, R_MM2, LAG, history=80)
    assert not anchor.start(0, others_of(0), 80)  # no history yet
    std = np.full((4, 3), 1.0)  # the filter at the first frame barely counts
    for k in range(80):
        filtered = truth[k].copy()
        filtered[0] = z[k, 0]  # fiducial 1's own filter follows its shifted measurement
        anchor.push(z[k], filtered, std, np.zeros((4, 3)), 0.005)
    assert anchor.start(0, others_of(0), 80)
    seed = anchor.anchors[0]
    # 60 frames before the onset: the anchor is their mean (σ/√60 per axis), carried to
    # the last of them.
    assert np.all(np.abs(seed.position_mm - truth[59, 0]) < 4 * np.sqrt(R_MM2 / 60))
    assert np.all(np.abs(seed.step_mm - step) < 4 * np.sqrt(seed.step_var_mm2))
    # Carried by the others' mean displacement since the span's first frame.
    now = truth[-1] + 0.3
    estimate = anchor.estimate(0, now, others_of(0))
    assert estimate is not None
    # No drift learnt from these 20 covered frames: they are still held back.
    np.testing.assert_allclose(estimate, seed.position_mm + (now[1] - truth[59, 1]), atol=1e-9)
    assert anchor.estimate(0, now, np.zeros(4, dtype=bool)) is None
    assert anchor.estimate(1, now, others_of(1)) is None  # never anchored
    anchor.stop(0)
    assert anchor.estimate(0, now, others_of(0)) is None


def test_still_anchor_weighs_a_precise_filter_before_the_onset() -> None:
    rng = np.random.default_rng(4)
    truth, z = still_stream(rng, 60, onset=40, step=np.array([0.4, 0.0, 0.0]), drift_mm=0.0)
    anchor = StillAnchor(4, R_MM2, LAG, history=60)
    for k in range(60):
        std = np.full((4, 3), 1e-4 if 30 <= k < 50 else 1.0)  # converged around the onset
        anchor.push(z[k], truth[k], std, np.zeros((4, 3)), 0.005)
    assert anchor.start(0, others_of(0), 60)
    # The reference is the last frame before the onset, whose precise filter wins.
    np.testing.assert_allclose(anchor.anchors[0].position_mm, truth[39, 0], atol=1e-3)


def test_still_anchor_refuses_a_span_without_a_step_or_too_short() -> None:
    rng = np.random.default_rng(5)
    truth, z = still_stream(rng, 80, onset=0, step=np.array([0.5, 0.0, 0.0]), drift_mm=0.0)
    anchor = StillAnchor(4, R_MM2, LAG, history=80)
    for k in range(80):
        anchor.push(z[k], truth[k], np.full((4, 3), 0.05), np.zeros((4, 3)), 0.005)
    # The cover predates the span: no change point, so no anchor on the shifted point.
    assert not anchor.start(0, others_of(0), 80)
    assert not anchor.start(0, others_of(0), 6)
    assert not anchor.anchors


def test_still_anchor_learns_a_slow_drift_of_the_covered_fiducial() -> None:
    # The array turns slowly: fiducial 1 moves at 0.3 mm/s against the others, which do
    # not move. Its shifted measurements show the drift; the anchor follows it.
    rng = np.random.default_rng(6)
    dt, frames, onset = 0.005, 600, 60
    truth, z = still_stream(rng, frames, onset=onset, step=np.array([0.5, 0.0, 0.0]), drift_mm=0.0)
    drift = np.array([0.0, 0.0, 0.3])  # mm/s, along the normal
    moved = drift * dt * np.arange(frames)[:, None]
    truth[:, 0] += moved
    z[:, 0] += moved
    anchor = StillAnchor(4, R_MM2, LAG, history=80)
    errors = []
    for k in range(frames):
        anchor.push(z[k], truth[k], np.full((4, 3), 0.02), np.zeros((4, 3)), dt)
        if k == 79:
            assert anchor.start(0, others_of(0), 80)
        if k >= 80:
            estimate = anchor.estimate(0, truth[k], others_of(0), z[k, 0])
            assert estimate is not None
            errors.append(estimate - truth[k, 0])
    # Without the drift the error would reach 0.3 mm/s · 2.7 s ≈ 0.8 mm.
    assert np.abs(np.array(errors[-100:])[:, 2]).max() < 0.1


def test_step_estimate_is_the_information_weighted_mean() -> None:
    step = StepEstimate()
    assert step.value() is None
    precise, vague = np.diag([0.01, 0.01, 0.01]), np.diag([1.0, 1.0, 100.0])
    step.add(np.array([0.5, 0.0, 0.0]), np.linalg.inv(precise))
    step.add(np.array([1.5, 1.0, 3.0]), np.linalg.inv(vague))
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


def test_inv3_is_the_inverse() -> None:
    rng = np.random.default_rng(11)
    for _ in range(20):
        m = rng.normal(size=(3, 3)) + 3.0 * np.eye(3)
        np.testing.assert_allclose(inv3(m) @ m, np.eye(3), atol=1e-12)
