"""ArrayTracker on fast motion with gaps (issue 14): returns, vouching, seeding, coasting."""

from __future__ import annotations

import numpy as np
import pytest

from kf_clients.sim.scenarios import fast
from kf_clients.sim.scenarios.base import Scenario
from kf_service.assembly import build_tracker
from kf_service.config import ArrayConfig, FilterConfig, ServiceConfig
from kf_service.core.tracker import ArrayTracker, FiducialStatus, TrackResult

IDS = [1, 2, 3, 4]
LOST_AFTER = 40  # the pipeline's alerts.lost_after_frames


def tracker(section: dict[str, object] | None = None, geometry: bool = True) -> ArrayTracker:
    arrays: tuple[ArrayConfig, ...] = ()
    if geometry:
        fiducials = {i + 1: tuple(map(float, g)) for i, g in enumerate(fast.FAST_GEOMETRY_MM)}
        arrays = (ArrayConfig(name="array", fiducials=fiducials),)  # type: ignore[arg-type]
    cfg = ServiceConfig(filter=FilterConfig.model_validate(section or {}), arrays=arrays)
    return build_tracker(cfg, "array", IDS)


def run(tr: ArrayTracker, raw: np.ndarray, rate_hz: float) -> list[TrackResult]:
    """Every frame through ``tr``, with the pipeline's lost rule (reset after 40 absent)."""
    absent = np.zeros(raw.shape[1], dtype=int)
    out = []
    for k, z in enumerate(raw):
        seen = np.isfinite(z).all(axis=1)
        absent = np.where(seen, 0, absent + 1)
        if (absent == LOST_AFTER + 1).any():
            tr.reset(absent == LOST_AFTER + 1)
        out.append(tr.step(z, 1.0 / rate_hz if k else 1.0))
    return out


def swing(seed: int = 0) -> tuple[Scenario, int]:
    """A fast stream without dropouts and the frame of its fastest moment after 2 s."""
    sc = fast.generate(seed, duration_s=20.0, dropout_fraction=0.0)
    speed = np.linalg.norm(np.gradient(sc.truth_mm, 1.0 / sc.rate_hz, axis=0), axis=2)
    k = 240 + int(np.argmax(speed[240:-300].max(axis=1)))
    return sc, k


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_return_after_a_gap_is_a_return_not_a_spike(seed: int) -> None:
    sc, k = swing(seed)
    raw = sc.raw_mm.copy()
    first, end, row = k - 15, k, 1  # hidden for 15 frames up to the fastest moment
    raw[first:end, row] = np.nan
    results = run(tracker(), raw, sc.rate_hz)
    back = results[end]
    assert back.status[row] != FiducialStatus.REJECTED
    assert np.linalg.norm(back.position_mm[row] - raw[end, row]) < 0.2
    assert back.pose is not None and back.pose.used[row]  # the geometry vouched: trusted
    after = [np.linalg.norm(r.position_mm[row] - raw[end + j, row]) for j, r in
             enumerate(results[end : end + 10])]  # fmt: skip
    assert max(after) < 2.0


@pytest.mark.parametrize("seed", [0, 1])
def test_without_geometry_a_return_is_taken_too(seed: int) -> None:
    sc, k = swing(seed)
    raw = sc.raw_mm.copy()
    raw[k - 15 : k, 2] = np.nan
    back = run(tracker(geometry=False), raw, sc.rate_hz)[k]
    assert back.status[2] == FiducialStatus.INIT  # restarted at its measurement
    assert np.linalg.norm(back.position_mm[2] - raw[k, 2]) < 0.2


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_spike_on_a_return_is_refuted_by_the_geometry(seed: int) -> None:
    sc, k = swing(seed)
    raw = sc.raw_mm.copy()
    raw[k - 15 : k, 3] = np.nan
    raw[k, 3] += np.array([0.0, 3.0, 0.0])  # the marker comes back partly hidden
    results = run(tracker(), raw, sc.rate_hz)
    # Not taken (rejected, published from the others' pose), then taken on the next frame.
    assert results[k].status[3] in (FiducialStatus.REJECTED, FiducialStatus.RECONSTRUCTED)
    assert np.linalg.norm(results[k].position_mm[3] - sc.truth_mm[k, 3]) < 1.0
    assert results[k + 1].status[3] != FiducialStatus.REJECTED
    assert np.linalg.norm(results[k + 1].position_mm[3] - sc.truth_mm[k + 1, 3]) < 0.5


@pytest.mark.parametrize("seed", [0, 1])
def test_a_fiducial_the_pipeline_dropped_restarts_with_the_arrays_motion(seed: int) -> None:
    sc, k = swing(seed)
    raw = sc.raw_mm.copy()
    raw[k - LOST_AFTER - 2 : k, 0] = np.nan  # long enough for the pipeline's lost
    tr = tracker(geometry=False)
    run(tr, raw[: k + 1], sc.rate_hz)
    assert tr.adaptive is not None and tr.adaptive.moving
    velocity = tr.adaptive.moving_bank.x[0, :, 1]
    true_v = (sc.truth_mm[k + 1, 0] - sc.truth_mm[k - 1, 0]) * sc.rate_hz / 2
    # Not v = 0: the others' rigid motion, to within their filters' own lag.
    assert np.linalg.norm(true_v) > 500.0
    assert np.linalg.norm(velocity - true_v) < 0.2 * np.linalg.norm(true_v)


def test_coasting_without_a_pose_does_not_run_away() -> None:
    sc = fast.generate(2, duration_s=20.0, dropout_fraction=0.0)
    accel = np.linalg.norm(np.diff(sc.truth_mm, 2, axis=0), axis=2).max(axis=1) * sc.rate_hz**2
    k = 240 + int(np.argmax(accel[240:-300]))  # the hardest acceleration
    raw = sc.raw_mm.copy()
    raw[k : k + 30, 1] = np.nan  # a quarter of a second unseen, no pose (no geometry)
    drift: dict[str, float] = {}
    for name, section in (
        ("default", {}),
        ("constant acceleration", {"adaptive": {"coast_velocity_s": 1e9, "coast_accel_s": 1e9}}),
    ):
        results = run(tracker(section, geometry=False), raw[: k + 30], sc.rate_hz)
        assert all(r.status[1] == FiducialStatus.COASTING for r in results[k : k + 30])
        last = results[k - 1]
        moved = np.linalg.norm(results[k + 29].position_mm[1] - last.position_mm[1])
        speed = float(np.linalg.norm(last.velocity_mm_s[1]))
        drift[name] = moved - speed * 0.25  # beyond a constant-velocity coast
    # The default coasts no further than its velocity alone would carry it; a constant
    # acceleration carried for 0.25 s at tens of m/s² runs away by far more.
    assert drift["default"] < 5.0
    assert drift["constant acceleration"] > 10.0 + drift["default"]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_fast_stream_without_spikes_is_hardly_ever_gated(seed: int) -> None:
    # Where the geometry vouches for a measurement that misses its prediction, it is the
    # array turning faster than the filter, not a spike; what is left are reach onsets
    # where the others' fit is no more precise than the prediction (a frame or two).
    sc = fast.generate(seed, duration_s=20.0, dropout_fraction=0.0)
    results = run(tracker(), sc.raw_mm, sc.rate_hz)
    rejected = np.array([r.status == FiducialStatus.REJECTED for r in results])
    old = run(tracker({"gate": {"reacquire": False}}), sc.raw_mm, sc.rate_hz)
    rejected_before = np.array([r.status == FiducialStatus.REJECTED for r in old])
    assert rejected.sum() <= 6 and rejected.sum() <= rejected_before.sum()
    for k, row in np.argwhere(rejected):
        assert np.linalg.norm(results[k].position_mm[row] - sc.raw_mm[k, row]) < 3.0
    assert any(r.moving for r in results)


@pytest.mark.parametrize("seed", [3])
def test_the_fast_scenario_meets_the_issue_targets(seed: int) -> None:
    # Issue 14: within 0.3 mm RMS of the measurements below 50 mm/s, 1.0 mm in every
    # faster band, no frame over 10 mm; no false occluded or geometry alarm.
    sc = fast.generate(seed, duration_s=60.0)
    results = run(tracker(), sc.raw_mm, sc.rate_hz)
    positions = np.array([r.position_mm for r in results])[60:]
    speed = np.linalg.norm(np.gradient(sc.truth_mm, 1.0 / sc.rate_hz, axis=0), axis=2)[60:]
    error = np.linalg.norm(positions - sc.raw_mm[60:], axis=2)
    seen = np.isfinite(error)
    assert error[seen].max() < 10.0
    for low, high, target in ((0, 50, 0.3), (50, 500, 1.0), (500, 1500, 1.0), (1500, 1e9, 1.0)):
        band = seen & (speed >= low) & (speed < high)
        assert band.sum() > 100
        assert np.sqrt((error[band] ** 2).mean()) < target, (low, high)
    assert not any(r.geometry_alarm for r in results)
    assert not any(r.occluded is not None and r.occluded.any() for r in results)
