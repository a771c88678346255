"""Rigid fit, leave-one-out, reconstruction and the deletion test (service/core/geometry)."""

from __future__ import annotations

import numpy as np
import pytest

from kf_service.core.geometry import (
    DeletionTest,
    RigidFitter,
    leave_one_out_residuals,
    map_geometry,
    rigid_fit,
)

PAPER = np.array(
    [
        [-180.0, 180.0, 1230.0],
        [170.0, -150.0, 1230.0],
        [50.0, -130.0, 1230.0],
        [70.0, -110.0, 1230.0],
    ]
)
GEOMETRY = PAPER - PAPER.mean(axis=0)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_fit_recovers_a_known_pose(seed: int) -> None:
    rng = np.random.default_rng(seed)
    rotation, translation = random_rotation(rng), rng.normal(size=3) * 100
    points = GEOMETRY @ rotation.T + translation
    fit = rigid_fit(GEOMETRY, points)
    assert fit is not None
    np.testing.assert_allclose(fit.rotation, rotation, atol=1e-12)
    np.testing.assert_allclose(fit.translation_mm, translation, atol=1e-9)
    assert fit.fre_mm < 1e-9
    np.testing.assert_allclose(map_geometry(fit, GEOMETRY), points, atol=1e-9)


def test_fre_is_the_rms_residual_of_noisy_points() -> None:
    rng = np.random.default_rng(5)
    points = GEOMETRY + rng.normal(size=GEOMETRY.shape) * 0.2
    fit = rigid_fit(GEOMETRY, points)
    assert fit is not None
    residual = points - map_geometry(fit, GEOMETRY)
    assert fit.fre_mm == pytest.approx(np.sqrt((residual**2).sum() / 4))
    assert 0.05 < fit.fre_mm < 0.4


def test_a_mirrored_array_is_fitted_by_a_rotation_never_a_reflection() -> None:
    mirrored = GEOMETRY * np.array([1.0, 1.0, -1.0]) + np.array([0.0, 0.0, 5.0])
    # Make it non-planar so that the reflection is not also a rotation.
    geometry = GEOMETRY.copy()
    geometry[0, 2] += 30.0
    mirrored = geometry * np.array([-1.0, 1.0, 1.0])
    fit = rigid_fit(geometry, mirrored)
    assert fit is not None
    assert np.linalg.det(fit.rotation) == pytest.approx(1.0)
    np.testing.assert_allclose(fit.rotation @ fit.rotation.T, np.eye(3), atol=1e-12)
    assert fit.fre_mm > 1.0  # a reflection cannot be fitted exactly


def test_collinear_or_too_few_points_give_no_fit() -> None:
    line = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [2.0, 2.0, 2.0], [5.0, 5.0, 5.0]])
    assert rigid_fit(line, line + 1.0) is None
    assert rigid_fit(GEOMETRY[:2], GEOMETRY[:2]) is None
    fitter = RigidFitter(np.vstack([line, [[0.0, 1.0, 0.0]]]))
    mask = np.array([True, True, True, True, False])
    assert fitter.fit(fitter.geometry_mm, mask) is None
    assert fitter.fit(fitter.geometry_mm, np.ones(5, dtype=bool)) is not None


def test_fitter_matches_the_plain_fit_on_every_subset() -> None:
    rng = np.random.default_rng(7)
    points = GEOMETRY @ random_rotation(rng).T + rng.normal(size=(4, 3)) * 0.3
    fitter = RigidFitter(GEOMETRY)
    for mask in ([1, 1, 1, 1], [0, 1, 1, 1], [1, 0, 1, 1], [1, 1, 0, 1]):
        m = np.array(mask, dtype=bool)
        a, b = fitter.fit(points, m), rigid_fit(GEOMETRY[m], points[m])
        assert a is not None and b is not None
        np.testing.assert_allclose(a.rotation, b.rotation, atol=1e-12)
        assert a.fre_mm == pytest.approx(b.fre_mm)


def test_leave_one_out_gives_the_full_shift_of_the_moved_fiducial() -> None:
    rng = np.random.default_rng(3)
    rotation = random_rotation(rng)
    points = GEOMETRY @ rotation.T + 10.0
    shift = np.array([0.4, -0.3, 0.2])
    points[2] += shift
    loo = leave_one_out_residuals(GEOMETRY, points, np.ones(4, dtype=bool))
    np.testing.assert_allclose(loo[2], shift, atol=1e-9)
    # Clean fiducials see a residual too (the fit of the others includes the shifted
    # one), which is why naming needs the deletion test, not the largest residual.
    assert np.linalg.norm(loo[0]) > 0.05


def test_deletion_test_names_an_in_plane_shift_and_ties_along_the_normal() -> None:
    test = DeletionTest.build(GEOMETRY, np.ones(4, dtype=bool))
    assert test is not None
    for row in range(4):
        points = GEOMETRY.copy()
        points[row] += np.array([0.3, 0.2, 0.0])  # in the array's plane
        fit = rigid_fit(GEOMETRY, points)
        assert fit is not None
        residual = (points - map_geometry(fit, GEOMETRY)) @ fit.rotation
        d, shift = test.statistics(residual)
        assert int(np.argmax(d)) == row
        np.testing.assert_allclose(shift[row], [0.3, 0.2, 0.0], atol=2e-3)
    points = GEOMETRY.copy()
    points[1] += np.array([0.0, 0.0, 0.5])  # along the normal of the coplanar array
    fit = rigid_fit(GEOMETRY, points)
    assert fit is not None
    d, _ = test.statistics((points - map_geometry(fit, GEOMETRY)) @ fit.rotation)
    # Only one out-of-plane number is checked by a 4-point planar fit: every hypothesis
    # explains it equally well, so geometry cannot name this fiducial. Fiducial 1 keeps
    # only 0.5 % of such a shift and is treated as blind there (BLIND_RTOL).
    np.testing.assert_allclose(d[1:], d[1], rtol=1e-3)
    assert d[1] > 0.01
    assert d[0] < 1e-4
