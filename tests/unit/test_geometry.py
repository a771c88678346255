"""Rigid fit, reconstruction and the deletion test (service/core/geometry, qcp)."""

from __future__ import annotations

import numpy as np
import pytest

from kf_clients.sim.scenarios.paper import PAPER_GEOMETRY_MM
from kf_service.core import geometry, qcp
from kf_service.core.geometry import (
    SMALL_FIT_ROWS,
    DeletionTest,
    RigidFit,
    RigidFitter,
    map_geometry,
)

from .numpy_references import deletion_statistics, leave_one_out_residuals, svd_fit

PAPER = np.array(
    [
        [-180.0, 180.0, 1230.0],
        [170.0, -150.0, 1230.0],
        [50.0, -130.0, 1230.0],
        [70.0, -110.0, 1230.0],
    ]
)
GEOMETRY = PAPER - PAPER.mean(axis=0)


def rigid_fit(g: np.ndarray, p: np.ndarray) -> RigidFit | None:
    """The production fit of ``p`` (M, 3) to the geometry ``g`` (M, 3), every row."""
    return RigidFitter(g).fit(p, np.ones(len(g), dtype=bool))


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
    # What the deletion test linearises: refitting without the shifted fiducial gives
    # its whole shift back.
    rng = np.random.default_rng(3)
    rotation = random_rotation(rng)
    points = GEOMETRY @ rotation.T + 10.0
    shift = np.array([0.4, -0.3, 0.2])
    points[2] += shift
    loo = leave_one_out_residuals(GEOMETRY, points)
    np.testing.assert_allclose(loo[2], shift, atol=1e-9)
    # Clean fiducials see a residual too (the fit of the others includes the shifted
    # one), which is why naming needs the deletion test, not the largest residual.
    assert np.linalg.norm(loo[0]) > 0.05
    # The fitter's fit of the others, placing the left-out row, gives the same.
    fitter = RigidFitter(GEOMETRY)
    fit = fitter.fit(points, np.arange(4) != 2)
    assert fit is not None
    np.testing.assert_allclose(points[2] - fit.place(GEOMETRY[2]), loo[2], atol=1e-12)


def test_deletion_test_names_an_in_plane_shift_and_ties_along_the_normal() -> None:
    test = DeletionTest.build(GEOMETRY, np.ones(4, dtype=bool))
    assert test is not None
    for row in range(4):
        points = GEOMETRY.copy()
        points[row] += np.array([0.3, 0.2, 0.0])  # in the array's plane
        fit = rigid_fit(GEOMETRY, points)
        assert fit is not None
        residual = (points - map_geometry(fit, GEOMETRY)) @ fit.rotation
        d, shift = deletion_statistics(test, residual)
        rows = test.statistic_rows([(x, y, z) for x, y, z in residual.tolist()])
        np.testing.assert_allclose(rows, d, rtol=1e-12, atol=1e-15)
        assert int(np.argmax(d)) == row
        np.testing.assert_allclose(shift[row], [0.3, 0.2, 0.0], atol=2e-3)
    points = GEOMETRY.copy()
    points[1] += np.array([0.0, 0.0, 0.5])  # along the normal of the coplanar array
    fit = rigid_fit(GEOMETRY, points)
    assert fit is not None
    d, _ = deletion_statistics(test, (points - map_geometry(fit, GEOMETRY)) @ fit.rotation)
    # Only one out-of-plane number is checked by a 4-point planar fit: every hypothesis
    # explains it equally well, so geometry cannot name this fiducial. Fiducial 1 keeps
    # only 0.5 % of such a shift and is treated as blind there (BLIND_RTOL).
    np.testing.assert_allclose(d[1:], d[1], rtol=1e-3)
    assert d[1] > 0.01
    assert d[0] < 1e-4


# --- The quaternion (QCP) fast path against the SVD it replaces -------------------------

#: Agreement asked of the fast path with the SVD, on every result (mm or unitless).
AGREE = 1e-10


def assert_agrees(fit: RigidFit | None, g: np.ndarray, p: np.ndarray) -> None:
    assert fit is not None
    rotation, translation, residual, fre = svd_fit(g, p)
    np.testing.assert_allclose(fit.rotation, rotation, rtol=0, atol=AGREE)
    np.testing.assert_allclose(fit.translation_mm, translation, rtol=0, atol=AGREE)
    np.testing.assert_allclose(fit.residual_mm, residual, rtol=0, atol=AGREE)
    assert abs(fit.fre_mm - fre) <= AGREE
    assert fit.rotation.shape == (3, 3) and fit.translation_mm.shape == (3,)
    assert fit.residual_mm.shape == (len(g), 3)
    assert np.linalg.det(fit.rotation) == pytest.approx(1.0, abs=1e-12)


def small_fit(g: np.ndarray, p: np.ndarray) -> RigidFit | None:
    """``qcp.fit_small`` alone: None where it declines and the SVD would answer."""
    g_mean = g.mean(axis=0)
    small = qcp.fit_small(qcp.SmallGeometry.of(g - g_mean, g_mean), p.tolist())
    if small is None:
        return None
    table, fre = small
    return RigidFit(table[:3], table[3], fre, table[4:])


def random_case(rng: np.random.Generator, g: np.ndarray) -> np.ndarray:
    """``g`` under a uniformly random rotation, a translation up to a metre or two, and
    noise from 1e-4 mm to 3 mm per axis (so from near-exact fits to very poor ones)."""
    noise = 10.0 ** rng.uniform(-4.0, 0.5)
    translation = rng.normal(size=3) * 1000.0
    return g @ random_rotation(rng).T + translation + rng.normal(size=g.shape) * noise


def test_fast_fit_agrees_with_the_svd_on_the_papers_coplanar_array() -> None:
    rng = np.random.default_rng(11)
    g = PAPER_GEOMETRY_MM
    every = np.ones(4, dtype=bool)
    fitter = RigidFitter(g)
    subsets = [every] + [np.arange(4) != k for k in range(4)]
    for _ in range(150):
        p = random_case(rng, g)
        for mask in subsets:
            # The fast path must answer here (the paper's array is well conditioned),
            # or the comparison below would only test the SVD against itself.
            assert small_fit(g[mask], p[mask]) is not None
            assert_agrees(fitter.fit(p, mask), g[mask], p[mask])
        assert_agrees(rigid_fit(g, p), g, p)


@pytest.mark.parametrize("m", [3, 4, 5, 6, 8])
def test_fast_fit_agrees_with_the_svd_on_random_arrays(m: int) -> None:
    rng = np.random.default_rng(100 + m)
    answered = 0
    for _ in range(200):
        # Arrays from round to flat (a thin third axis) to needle-like, and off their
        # own origin, so that the rotation's error shows in the translation too.
        g = rng.normal(size=(m, 3)) * rng.uniform(5.0, 150.0, size=3) + rng.normal(size=3) * 100
        p = random_case(rng, g)
        answered += small_fit(g, p) is not None
        assert_agrees(RigidFitter(g).fit(p, np.ones(m, dtype=bool)), g, p)
        assert_agrees(rigid_fit(g, p), g, p)
    assert answered > 170  # the SVD fallback is for the ill-posed few


def test_half_turns_and_exact_fits_take_the_other_quaternion_columns() -> None:
    # A rotation by π has a zero scalar part: the first adjugate column vanishes.
    g = PAPER_GEOMETRY_MM
    for axis in (np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]), np.ones(3) / np.sqrt(3)):
        k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        half_turn = np.eye(3) + 2.0 * k @ k  # Rodrigues at θ = π
        p = g @ half_turn.T + np.array([5.0, -3.0, 1200.0])
        fit = small_fit(g, p)
        assert fit is not None
        np.testing.assert_allclose(fit.rotation, half_turn, atol=1e-12)
        assert fit.fre_mm < 1e-9
        assert_agrees(fit, g, p)


def test_mirrored_noisy_sets_get_the_best_proper_rotation() -> None:
    rng = np.random.default_rng(21)
    for m in (4, 5, 6):
        for _ in range(100):
            g = rng.normal(size=(m, 3)) * 50.0
            mirror = np.diag([1.0, 1.0, -1.0])
            p = g @ mirror @ random_rotation(rng).T + rng.normal(size=(m, 3)) * 0.2
            fit = RigidFitter(g).fit(p, np.ones(m, dtype=bool))
            assert_agrees(fit, g, p)


def test_the_fast_path_declines_where_the_rotation_is_ill_determined() -> None:
    # A reflection with H's two smallest singular values equal: the best proper rotation
    # is not unique (λ₁ = λ₂ = s₁: a half turn about any axis in the y-z plane will do).
    g = np.vstack([np.eye(3) * [40.0, 20.0, 20.0], -np.eye(3) * [40.0, 20.0, 20.0]])
    mirrored = g * np.array([1.0, 1.0, -1.0])
    assert small_fit(g, mirrored) is None
    # Nearly so: still declined (the gap is below QCP_GAP_RTOL of the scale).
    assert small_fit(g, mirrored + np.array([0.0, 1e-3, 0.0]) * g[:, [2]]) is None
    # Measured points on one line (a geometry that is not): the roll is undetermined.
    line = np.outer(np.arange(4.0), [1.0, 2.0, 3.0])
    assert small_fit(PAPER_GEOMETRY_MM, line) is None
    # All points measured at one spot.
    assert small_fit(PAPER_GEOMETRY_MM, np.zeros((4, 3))) is None
    # There the fitter gives exactly what the SVD gives, as before.
    fitter = RigidFitter(PAPER_GEOMETRY_MM)
    fit = fitter.fit(line, np.ones(4, dtype=bool))
    g0 = PAPER_GEOMETRY_MM - PAPER_GEOMETRY_MM.mean(axis=0)
    ref = geometry._kabsch(g0, PAPER_GEOMETRY_MM.mean(axis=0), line)
    assert fit is not None
    np.testing.assert_array_equal(fit.rotation, ref.rotation)
    np.testing.assert_array_equal(fit.residual_mm, ref.residual_mm)
    assert np.linalg.det(fit.rotation) == pytest.approx(1.0)


def test_non_finite_points_fail_as_the_svd_does() -> None:
    points = PAPER_GEOMETRY_MM.copy()
    points[1, 0] = np.nan
    assert small_fit(PAPER_GEOMETRY_MM, points) is None
    with pytest.raises(np.linalg.LinAlgError):
        rigid_fit(PAPER_GEOMETRY_MM, points)


def test_large_sets_are_fitted_by_the_svd() -> None:
    rng = np.random.default_rng(31)
    m = SMALL_FIT_ROWS + 4
    g = rng.normal(size=(m, 3)) * 50.0
    p = random_case(rng, g)
    fit = RigidFitter(g).fit(p, np.ones(m, dtype=bool))
    g_mean = g.mean(axis=0)
    ref = geometry._kabsch(g - g_mean, g_mean, p)
    assert fit is not None
    np.testing.assert_array_equal(fit.rotation, ref.rotation)
    assert_agrees(fit, g, p)


def test_fits_are_fresh_arrays_that_later_fits_leave_alone() -> None:
    # The results are views into one buffer per fit: a caller keeping a pose (a
    # published frame) must not see it change with the next frame's fit.
    rng = np.random.default_rng(41)
    fitter = RigidFitter(PAPER_GEOMETRY_MM)
    every = np.ones(4, dtype=bool)
    first = fitter.fit(random_case(rng, PAPER_GEOMETRY_MM), every)
    assert first is not None
    kept = (first.rotation.copy(), first.translation_mm.copy(), first.residual_mm.copy())
    fitter.fit(random_case(rng, PAPER_GEOMETRY_MM), every)
    np.testing.assert_array_equal(first.rotation, kept[0])
    np.testing.assert_array_equal(first.translation_mm, kept[1])
    np.testing.assert_array_equal(first.residual_mm, kept[2])
