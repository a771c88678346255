"""ArrayTracker frame by frame: gate, occlusion naming, pose, reconstruction, config."""

from __future__ import annotations

import numpy as np
import pytest

from kf_clients.sim.scenarios import motion, occlusion, paper
from kf_service.assembly import build_tracker
from kf_service.config import ArrayConfig, FilterConfig, ServiceConfig
from kf_service.core import FilterBank, PaperNoise
from kf_service.core.tracker import ArrayTracker, FiducialStatus, TrackResult

IDS = [1, 2, 3, 4]
GEOMETRY = paper.PAPER_FIDUCIALS_MM - paper.PAPER_FIDUCIALS_MM.mean(axis=0)


def with_geometry(section: dict[str, object] | None = None) -> ServiceConfig:
    fiducials = {i + 1: (float(x), float(y), float(z)) for i, (x, y, z) in enumerate(GEOMETRY)}
    return ServiceConfig(
        filter=FilterConfig.model_validate(section or {}),
        arrays=(ArrayConfig(name="array", fiducials=fiducials),),  # type: ignore[arg-type]
    )


def run(tracker: ArrayTracker, raw: np.ndarray) -> list[TrackResult]:
    return [tracker.step(z, 0.005 if k else 1.0) for k, z in enumerate(raw)]


def test_paper_model_is_exactly_the_filter_bank() -> None:
    cfg = with_geometry({"model": "paper"})
    tracker = build_tracker(cfg, "array", IDS)
    assert tracker.gate is None and tracker.geometry is None and tracker.adaptive is None
    sc = paper.generate(3)
    bank = FilterBank(4, PaperNoise(1e-6), (0.0225, 0.0225, 0.0441))
    for k, z in enumerate(sc.raw_mm):
        dt = 0.005 if k else 1.0
        np.testing.assert_array_equal(tracker.step(z, dt).position_mm, bank.step(z, dt).position_mm)


def test_default_config_is_adaptive_with_gate_and_geometry() -> None:
    cfg = with_geometry()
    assert cfg.filter.model == "adaptive" and cfg.filter.gate_on and cfg.filter.occlusion_on
    tracker = build_tracker(cfg, "array", IDS)
    assert tracker.adaptive is not None and tracker.gate is not None
    assert tracker.geometry is not None
    np.testing.assert_array_equal(tracker.geometry.geometry_mm, GEOMETRY)
    # An unknown array, or an id the geometry lacks: fiducial by fiducial.
    assert build_tracker(cfg, "other", IDS).geometry is None
    assert build_tracker(cfg, "array", [1, 2, 3, 9]).geometry is None


def test_geometry_rows_follow_the_pipelines_row_order() -> None:
    tracker = build_tracker(with_geometry(), "array", [3, 1, 4, 2])
    assert tracker.geometry is not None
    np.testing.assert_array_equal(tracker.geometry.geometry_mm, GEOMETRY[[2, 0, 3, 1]])


@pytest.mark.parametrize(("fiducial", "seed"), [(2, 1), (3, 2), (4, 1)])
def test_covered_fiducial_is_named_rejected_at_spikes_and_reconstructed(
    fiducial: int, seed: int
) -> None:
    sc = occlusion.generate(seed, fiducial=fiducial, shift_mm=0.5)
    results = run(build_tracker(with_geometry(), "array", IDS), sc.raw_mm)
    _, first, end = sc.events[0]
    row = fiducial - 1
    occ = np.array([r.occluded for r in results])
    assert not np.delete(occ, row, axis=1).any()
    raised = int(np.flatnonzero(occ[first:, row])[0])
    assert raised <= 25
    cleared = int(np.flatnonzero(~occ[end:, row])[0])
    assert cleared <= 50
    assert results[first].status[row] == FiducialStatus.REJECTED
    shift = results[first + 100].occlusion_shift_mm
    assert shift is not None and shift[row] == pytest.approx(0.5, abs=0.2)
    covered = np.array([r.position_mm[row] for r in results[first + raised : end]])
    status = np.array([r.status[row] for r in results[first + raised : end]])
    assert (status == FiducialStatus.RECONSTRUCTED).all()
    err = np.linalg.norm(covered - sc.truth_mm[first + raised : end, row], axis=1)
    # Fiducials 3 and 4 meet the 0.15 mm target; fiducial 2 is reconstructed from a
    # thin triangle (1, 3, 4) that magnifies the others' errors (docs/robustness.md).
    assert np.sqrt((err**2).mean()) < (0.3 if fiducial == 2 else 0.15)
    pose = results[first + 100].pose
    assert pose is not None and not pose.used[row] and pose.used.sum() == 3


def test_missing_fiducial_is_reconstructed_with_finite_values() -> None:
    sc = occlusion.generate(0, fiducial=4, hidden=True)
    tracker = build_tracker(with_geometry(), "array", IDS)
    _, first, end = sc.events[0]
    for k, z in enumerate(sc.raw_mm):
        result = tracker.step(z, 0.005 if k else 1.0)
        if k == first + 60:
            tracker.reset(np.array([False, False, False, True]))  # the pipeline's "lost"
        if first + 3 <= k < end:
            assert result.status[3] == FiducialStatus.RECONSTRUCTED
            assert np.isfinite(result.position_mm[3]).all()
            assert np.isfinite(result.velocity_mm_s[3]).all()
            assert np.isfinite(result.std_mm[3]).all()
            assert np.linalg.norm(result.position_mm[3] - sc.truth_mm[k, 3]) < 0.3


def test_pose_needs_three_trusted_fiducials() -> None:
    tracker = build_tracker(with_geometry(), "array", IDS)
    raw = np.broadcast_to(paper.PAPER_FIDUCIALS_MM, (60, 4, 3)).copy()
    raw[:, 2:] = np.nan
    assert all(r.pose is None for r in run(tracker, raw))


@pytest.mark.parametrize("seed", [0, 1])
def test_no_false_alarm_on_a_hand_held_stream(seed: int) -> None:
    sc = motion.generate(seed, duration_s=20.0)
    results = run(build_tracker(with_geometry(), "array", IDS), sc.raw_mm)
    assert not any(r.occluded is not None and r.occluded.any() for r in results)
    assert not any(r.geometry_alarm for r in results)
    assert all(r.pose is not None for r in results[30:])


def test_geometry_alarm_when_the_array_is_bent() -> None:
    tracker = build_tracker(with_geometry(), "array", IDS)
    raw = np.broadcast_to(paper.PAPER_FIDUCIALS_MM, (200, 4, 3)).copy()
    raw[100:, 0] += np.array([3.0, 0.0, 0.0])  # far beyond fre_max_mm = 0.5
    results = run(tracker, raw)
    assert not any(r.geometry_alarm for r in results[:100])
    # Either the fiducial is named (and the rest fits) or the fit stays bad: here the
    # deletion test names fiducial 1, so the trusted fit is clean again.
    assert results[-1].occluded is not None and results[-1].occluded[0]
    assert results[-1].pose is not None and results[-1].pose.fre_mm < 0.1


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_hostile_frames_never_crash_and_published_rows_are_finite(seed: int) -> None:
    rng = np.random.default_rng(seed)
    for n_ids in (3, 4):
        ids = IDS[:n_ids]
        tracker = build_tracker(with_geometry(), "array", ids)
        sc = motion.generate(seed, duration_s=4.0)
        for k in range(sc.n_frames):
            z = sc.raw_mm[k, :n_ids].copy()
            z[rng.random(n_ids) < 0.2] = np.nan  # fiducials missing at random
            if rng.random() < 0.02:
                z[:] = np.nan  # a frame with nothing seen
            if rng.random() < 0.01:
                z[rng.integers(n_ids)] += rng.normal(size=3) * 50.0  # a wild outlier
            if rng.random() < 0.01:
                tracker.reset(rng.random(n_ids) < 0.5)
            dt = float(rng.choice([0.005, 0.005, 0.010, 0.0049, 0.05]))
            result = tracker.step(z, dt)
            shown = result.status != FiducialStatus.LOST
            assert np.isfinite(result.position_mm[shown]).all()
            assert np.isfinite(result.velocity_mm_s[shown]).all()
            assert np.isfinite(result.std_mm[shown]).all()
            if result.pose is not None:
                assert np.isfinite(result.pose.rotation).all()
                assert result.pose.used.sum() >= 3


def covered_span(results: list[TrackResult], row: int, first: int, end: int) -> tuple[int, int]:
    """Frames from the cover's start to its raise, and from its end to its clearing."""
    occ = np.array([r.occluded for r in results])
    assert not np.delete(occ, row, axis=1).any()
    raised = int(np.flatnonzero(occ[first:end, row])[0])
    cleared = int(np.flatnonzero(~occ[end:, row])[0])
    return raised, cleared


@pytest.mark.parametrize("seed", [0, 3])
def test_covered_fiducial_1_on_a_still_array_keeps_its_pre_cover_position(seed: int) -> None:
    # Rebuilt from the thin triangle 2-3-4 it would carry ~14× their error (about 0.5 mm
    # RMS); anchored to its own filtered position from before the cover, it meets 0.15.
    sc = occlusion.generate(seed, fiducial=1, shift_mm=0.5)
    results = run(build_tracker(with_geometry(), "array", IDS), sc.raw_mm)
    _, first, end = sc.events[0]
    raised, cleared = covered_span(results, 0, first, end)
    assert raised <= 25
    # The clearing test is the measurement against the anchor, not against the pose.
    assert cleared <= 50
    covered = np.array([r.position_mm[0] for r in results[first + raised : end]])
    assert all(r.status[0] == FiducialStatus.RECONSTRUCTED for r in results[first + raised : end])
    err = np.linalg.norm(covered - sc.truth_mm[first + raised : end, 0], axis=1)
    assert np.sqrt((err**2).mean()) < 0.1
    # Its restarted filter is untrusted for a while: still anchored, so no jump to the pose.
    after = np.array([r.position_mm[0] for r in results[end + cleared : end + cleared + 20]])
    err_after = np.linalg.norm(after - sc.truth_mm[end + cleared : end + cleared + 20, 0], axis=1)
    assert err_after.max() < 0.3
    shift = results[end - 1].occlusion_shift_mm
    assert shift is not None and shift[0] == pytest.approx(0.5, abs=0.1)


@pytest.mark.parametrize("seed", [0, 1])
def test_covered_fiducial_on_a_hand_held_array_is_its_own_filter_minus_the_step(
    seed: int,
) -> None:
    # Fiducial 2, rebuilt from the thin triangle 1-3-4 alone, is about 0.27 mm RMS off on
    # these streams; its own shifted filter minus the step estimated over the cover,
    # fused with the reconstruction, meets 0.15 mm.
    sc = occlusion.generate(seed, fiducial=2, shift_mm=0.5, moving=True)
    results = run(build_tracker(with_geometry(), "array", IDS), sc.raw_mm)
    _, first, end = sc.events[0]
    raised, cleared = covered_span(results, 1, first, end)
    assert raised <= 25 and cleared <= 50
    covered = np.array([r.position_mm[1] for r in results[first + raised : end]])
    err = np.linalg.norm(covered - sc.truth_mm[first + raised : end, 1], axis=1)
    assert np.sqrt((err**2).mean()) < 0.15
    assert np.isfinite(covered).all()


#: A regular tetrahedron of circumradius 200 mm: no fiducial has a long lever arm over
#: the other three (reconstruction gain √tr K = 1.9 for each, 14 for the paper's fiducial 1).
TETRAHEDRON_MM = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]]) * 200.0 / np.sqrt(3)


def test_occlusion_scenario_takes_another_geometry_and_keeps_its_default() -> None:
    default = occlusion.generate(2, fiducial=3, moving=True)
    explicit = occlusion.generate(2, fiducial=3, moving=True, geometry_mm=GEOMETRY)
    np.testing.assert_array_equal(default.raw_mm, explicit.raw_mm)
    tetra = occlusion.generate(2, fiducial=3, moving=True, geometry_mm=TETRAHEDRON_MM)
    np.testing.assert_array_equal(tetra.geometry_mm, TETRAHEDRON_MM)
    # Rigid: every frame's pairwise distances are the geometry's.
    d = np.linalg.norm(tetra.truth_mm[:, :, None] - tetra.truth_mm[:, None, :], axis=3)
    d0 = np.linalg.norm(TETRAHEDRON_MM[:, None] - TETRAHEDRON_MM[None, :], axis=2)
    np.testing.assert_allclose(d, np.broadcast_to(d0, d.shape), atol=1e-9)


def test_fiducial_1_of_a_tetrahedral_array_meets_the_target_hand_held() -> None:
    fiducials = {i + 1: tuple(map(float, row)) for i, row in enumerate(TETRAHEDRON_MM)}
    cfg = ServiceConfig(arrays=(ArrayConfig(name="array", fiducials=fiducials),))  # type: ignore[arg-type]
    sc = occlusion.generate(0, fiducial=1, shift_mm=0.5, moving=True, geometry_mm=TETRAHEDRON_MM)
    results = run(build_tracker(cfg, "array", IDS), sc.raw_mm)
    _, first, end = sc.events[0]
    raised, _ = covered_span(results, 0, first, end)
    covered = np.array([r.position_mm[0] for r in results[first + raised : end]])
    err = np.linalg.norm(covered - sc.truth_mm[first + raised : end, 0], axis=1)
    assert np.sqrt((err**2).mean()) < 0.15


@pytest.mark.parametrize("model", ["adaptive", "white_jerk"])
def test_the_usual_frame_shortcut_gives_what_predicting_and_gating_gives(model: str) -> None:
    # The usual frame takes the filter's proposed step when its innovations pass the
    # gate. A twin tracker without that shortcut (it always predicts, gates, steps)
    # must publish the same bits on a hand-held stream with jittered intervals,
    # spikes the gate rejects and a fiducial that goes missing, from the start
    # (gain not frozen) to the end (frozen).
    cfg = ServiceConfig(filter=FilterConfig.model_validate({"model": model}))
    fast, slow = build_tracker(cfg, "array", IDS), build_tracker(cfg, "array", IDS)
    assert fast.gate is not None
    slow._usual_step = lambda z_mm, dt_s: None  # type: ignore[method-assign]
    rng = np.random.default_rng(4)
    raw = motion.generate(seed=4, duration_s=12.0).raw_mm.copy()
    # A rejected spike splits the banks' covariance groups until they merge again
    # (~150 frames), off the shortcut: a few, so that both paths get their share.
    raw[[300, 900, 2000], rng.integers(0, 4, 3)] += 5.0
    raw[1500:1530, 2] = np.nan
    dts = 0.005 + rng.uniform(-20e-6, 20e-6, len(raw))
    taken = 0
    usual = fast._usual_step

    def counted(z_mm: np.ndarray, dt_s: float) -> object:
        nonlocal taken
        result = usual(z_mm, dt_s)
        taken += result is not None
        return result

    fast._usual_step = counted  # type: ignore[method-assign,assignment]
    rejected = 0
    for k, z in enumerate(raw):
        dt = float(dts[k]) if k else 1.0
        a, b = fast.step(z, dt), slow.step(z, dt)
        for name in ("position_mm", "velocity_mm_s", "std_mm", "nis", "status"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
        rejected += int((a.status == FiducialStatus.REJECTED).sum())
    assert rejected >= 3  # the spikes were gated out, on the slow path
    assert len(raw) // 2 < taken < len(raw) - 300  # and most other frames took the shortcut
