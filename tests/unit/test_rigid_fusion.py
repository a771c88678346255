"""The rigid fusion: the array's filtered pose published beside each fiducial's own.

Pure numpy (the core and the simulator's scenarios): the pose filter on a still array
is the paper's filters projected onto the geometry; the fused estimate beats the own
filters still and hand-held; a dropped fiducial is placed by the pose; the own
estimates are exactly what the tracker publishes without the fusion.
"""

from __future__ import annotations

import numpy as np
import pytest

from kf_clients.sim.publish import raw_frame
from kf_clients.sim.scenarios import motion, occlusion, paper
from kf_service.assembly import build_tracker
from kf_service.config import ArrayConfig, FilterConfig, ServiceConfig
from kf_service.core import FilterBank, PaperNoise
from kf_service.core.geometry import RigidFitter
from kf_service.core.rigid_fusion import LOST_FRAMES, PoseModels, RigidFusion
from kf_service.core.settings import FusionSettings
from kf_service.core.tracker import ArrayTracker, TrackResult
from kf_service.pipeline import ArrayPipeline

IDS = [1, 2, 3, 4]
R_ISO = (0.0225, 0.0225, 0.0225)
BURN_IN = paper.BURN_IN_FRAMES
#: A chain that never leaves the still model: the pose filter alone.
STILL_ONLY = FusionSettings(to_moving=1e-300, floor=1e-300)


def config(geometry_mm: np.ndarray, fusion: bool) -> ServiceConfig:
    fiducials = {i + 1: tuple(map(float, row)) for i, row in enumerate(geometry_mm)}
    section = FilterConfig.model_validate({"fusion": {"enabled": fusion}})
    return ServiceConfig(filter=section, arrays=(ArrayConfig(name="a", fiducials=fiducials),))  # type: ignore[arg-type]


def run(tracker: ArrayTracker, raw_mm: np.ndarray, dt_s: float) -> list[TrackResult]:
    return [tracker.step(z, dt_s if k else 1.0) for k, z in enumerate(raw_mm)]


def rms_3d(estimate_mm: np.ndarray, truth_mm: np.ndarray) -> float:
    e = np.linalg.norm(estimate_mm - truth_mm, axis=2)[BURN_IN:]
    return float(np.sqrt((e**2).mean()))


def test_still_pose_filter_is_the_paper_filters_projected_onto_the_geometry() -> None:
    # One linear model shared by every coordinate: fitting then filtering is filtering
    # then fitting, up to the fit's second order in the rotation (~1e-4 mm here).
    sc = paper.generate(3)
    bank = FilterBank(4, PaperNoise(1e-6), R_ISO, (1.0, 1.0, 1.0))
    fusion = RigidFusion(sc.geometry_mm, PoseModels.of(PaperNoise(1e-6), 4, STILL_ONLY), R_ISO)
    fitter, rows = RigidFitter(sc.geometry_mm), np.ones(4, dtype=bool)
    fused, projected = [], []
    for k, z in enumerate(sc.raw_mm):
        own = bank.step(z, 0.005).position_mm
        step = fusion.step(z, rows, 0.005 if k else 1.0)
        assert step is not None
        fit = fitter.fit(own, rows)
        assert fit is not None
        fused.append(step.position_mm)
        projected.append(sc.geometry_mm @ fit.rotation.T + fit.translation_mm)
    gap = np.abs(np.array(fused) - np.array(projected))[BURN_IN:].max()
    error = rms_3d(np.array(projected), sc.truth_mm)
    assert gap < 0.02 * error


@pytest.mark.parametrize("seed", [0, 1])
def test_fused_error_is_below_the_own_filters_on_the_paper_data(seed: int) -> None:
    sc = paper.generate(seed)
    own = run(build_tracker(config(sc.geometry_mm, False), "a", IDS), sc.raw_mm, 0.005)
    fused = run(build_tracker(config(sc.geometry_mm, True), "a", IDS), sc.raw_mm, 0.005)
    assert all(r.fused for r in fused[BURN_IN:])  # once the judge trusts the filters
    own_rms = rms_3d(np.array([r.position_mm for r in own]), sc.truth_mm)
    fused_rms = rms_3d(np.array([r.position_mm for r in fused]), sc.truth_mm)
    assert fused_rms < 0.9 * own_rms


def test_fused_error_is_below_the_own_filters_hand_held() -> None:
    sc = motion.generate(0, duration_s=20.0)
    own = run(build_tracker(config(sc.geometry_mm, False), "a", IDS), sc.raw_mm, 0.005)
    fused = run(build_tracker(config(sc.geometry_mm, True), "a", IDS), sc.raw_mm, 0.005)
    own_rms = rms_3d(np.array([r.position_mm for r in own]), sc.truth_mm)
    fused_rms = rms_3d(np.array([r.position_mm for r in fused]), sc.truth_mm)
    assert fused_rms < 0.9 * own_rms
    # It moves: the chain gives the moving model most of the weight some of the time.
    moving = np.array([r.moving_probability for r in fused])
    assert np.nanmax(moving) > 0.5 and np.nanmin(moving) < 0.5


def test_own_estimates_are_what_the_tracker_publishes_without_the_fusion() -> None:
    sc = occlusion.generate(1, fiducial=2, shift_mm=0.5)
    own = run(build_tracker(config(sc.geometry_mm, False), "a", IDS), sc.raw_mm, 0.005)
    fused = run(build_tracker(config(sc.geometry_mm, True), "a", IDS), sc.raw_mm, 0.005)
    for a, b in zip(own, fused, strict=True):
        assert a.own_position_mm is None and b.own_position_mm is not None
        np.testing.assert_array_equal(b.own_position_mm, a.position_mm)
        np.testing.assert_array_equal(b.own_std_mm, a.std_mm)
        # The occlusion tests run on the own estimates: the same verdicts.
        np.testing.assert_array_equal(b.occluded, a.occluded)
        np.testing.assert_array_equal(b.status, a.status)
        # A covered fiducial keeps its own estimate.
        assert b.occluded is not None
        np.testing.assert_array_equal(b.position_mm[b.occluded], a.position_mm[a.occluded])
    assert any(r.occluded is not None and r.occluded.any() for r in fused)
    assert any(not np.array_equal(r.position_mm, r.own_position_mm) for r in fused)


def test_a_dropped_fiducial_is_placed_by_the_pose() -> None:
    sc = paper.generate(2)
    raw = sc.raw_mm.copy()
    raw[400:600, 0] = np.nan  # fiducial 1 unseen for 1 s
    results = run(build_tracker(config(sc.geometry_mm, True), "a", IDS), raw, 0.005)
    position = np.array([r.position_mm for r in results])
    own = np.array([r.own_position_mm for r in results])
    assert np.isfinite(position).all()
    assert all(r.fused for r in results[400:600])
    gap = slice(420, 600)  # the judge's reconstruction has settled
    fused_err = np.linalg.norm(position[gap, 0] - sc.truth_mm[gap, 0], axis=1)
    own_err = np.linalg.norm(own[gap, 0] - sc.truth_mm[gap, 0], axis=1)
    assert np.sqrt((fused_err**2).mean()) < np.sqrt((own_err**2).mean())


def test_the_pose_coasts_on_two_fiducials_and_is_dropped_after_lost_frames() -> None:
    sc = paper.generate(4)
    fusion = RigidFusion(
        sc.geometry_mm, PoseModels.of(PaperNoise(1e-6), 4, FusionSettings()), R_ISO
    )
    every, two = np.ones(4, dtype=bool), np.array([True, True, False, False])
    for k in range(200):
        assert fusion.step(sc.raw_mm[k], every, 0.005 if k else 1.0) is not None
    for k in range(200, 200 + LOST_FRAMES):
        coasting = fusion.step(sc.raw_mm[k], two, 0.005)
        assert coasting is not None and np.isfinite(coasting.position_mm).all()
        assert np.abs(coasting.position_mm - sc.truth_mm[k]).max() < 0.2
    assert fusion.step(sc.raw_mm[200 + LOST_FRAMES], two, 0.005) is None
    assert not fusion.started
    # Three fiducials start it again, at their fit.
    again = fusion.step(sc.raw_mm[300], np.array([True, True, True, False]), 0.005)
    assert again is not None and np.abs(again.position_mm - sc.truth_mm[300]).max() < 1.0


def test_three_collinear_fiducials_left_seen_coast_the_pose_rather_than_raise() -> None:
    """A valid array may have three fiducials on a line: with the fourth unseen they
    leave the turn about that line unmeasured (the information singular)."""
    geometry = np.array([[0.0, 0.0, 0.0], [50.0, 0.0, 0.0], [100.0, 0.0, 0.0], [30.0, 60.0, 0.0]])
    tracker = build_tracker(config(geometry, True), "a", IDS)
    for seed in range(4):
        rng = np.random.default_rng(seed)
        raw = geometry + np.array([0.0, 0.0, 1200.0]) + rng.normal(0.0, 0.15, (300, 4, 3))
        raw[150:250, 3] = np.nan  # the fiducial off the line unseen for 0.5 s
        results = run(tracker, raw, 0.005)  # before the fix: ValueError on most frames
        position = np.array([r.position_mm[:3] for r in results])
        assert np.isfinite(position).all()
        truth = geometry[:3] + np.array([0.0, 0.0, 1200.0])
        assert np.abs(position[150:250] - truth).max() < 1.0


def test_paper_model_and_arrays_without_geometry_have_no_fusion() -> None:
    sc = paper.generate(0)
    paper_cfg = config(sc.geometry_mm, True).model_copy(
        update={"filter": FilterConfig(model="paper")}
    )
    assert build_tracker(paper_cfg, "a", IDS).fusion is None
    assert build_tracker(config(sc.geometry_mm, True), "other", IDS).fusion is None
    assert build_tracker(config(sc.geometry_mm, False), "a", IDS).fusion is None
    result = build_tracker(config(sc.geometry_mm, True), "other", IDS).step(sc.raw_mm[0], 1.0)
    assert result.own_position_mm is None and not result.fused


def test_the_pipeline_publishes_the_fused_positions_and_the_own_beside_them() -> None:
    sc = paper.generate(5, n_frames=300)
    cfg = config(sc.geometry_mm, True)
    pipeline = ArrayPipeline(
        "t", "a", cfg, lambda rows: build_tracker(cfg, "a", rows), fixed_ids=IDS
    )
    tracker = build_tracker(cfg, "a", IDS)
    frames = []
    for k in range(sc.n_frames):
        t_ns = 1_765_700_000_000_000_000 + k * 5_000_000
        outcome = pipeline.on_frame(raw_frame(k, t_ns, IDS, sc.raw_mm[k]), k * 5_000_000)
        expected = tracker.step(sc.raw_mm[k], 0.005 if k else 1.0)
        assert outcome.filtered is not None
        frames.append((outcome.filtered, expected))
    fused_frames = [(f, r) for f, r in frames if f.own is not None]
    assert len(fused_frames) > 200
    for frame, result in fused_frames:
        assert result.fused and result.own_position_mm is not None
        xyz = np.array([f.xyz for f in frame.fiducials])
        own = np.array([o.xyz for o in frame.own or ()])
        np.testing.assert_array_equal(xyz, result.position_mm)
        np.testing.assert_array_equal(own, result.own_position_mm)
    assert all(f.own is None for f, r in frames if not r.fused)
