"""The clearing of a latched fiducial: ``clearing.CoverStep`` and the cases it fixed."""

from __future__ import annotations

import numpy as np
import pytest

from kf_clients.sim.scenarios import occlusion
from kf_service.assembly import build_tracker
from kf_service.config import ArrayConfig, FilterConfig, ServiceConfig
from kf_service.core.clearing import CoverStep
from kf_service.core.settings import LatchSettings


def test_cover_step_mean_waits_out_the_lag() -> None:
    cover = CoverStep(lag=5)
    for _ in range(5 + CoverStep.MIN_FRAMES - 1):
        cover.push(np.array([1.0, 2.0, 3.0]))
    assert cover.value() is None  # one frame short of MIN_FRAMES joined
    cover.push(np.array([1.0, 2.0, 3.0]))
    value = cover.value()
    assert value is not None
    np.testing.assert_allclose(value, [1.0, 2.0, 3.0])
    # The last ``lag`` frames have not joined: a jump shows only after them.
    for _ in range(5):
        cover.push(np.zeros(3))
    np.testing.assert_allclose(cover.value(), [1.0, 2.0, 3.0])  # type: ignore[arg-type]
    cover.push(np.full(3, np.nan))  # unseen: skipped when it joins
    cover.push(np.zeros(3))
    assert not np.allclose(cover.value(), [1.0, 2.0, 3.0])  # type: ignore[arg-type]


def test_geometric_clearing_only_for_a_cover_the_deletion_test_saw() -> None:
    latch = LatchSettings()
    blind = CoverStep(lag=2)
    for _ in range(30):
        level = blind.geometric(3.0, latch)  # a step along the normal: χ²₃ noise
    assert level is None
    seen = CoverStep(lag=2)
    for _ in range(30):
        seen.geometric(25.0, latch)
    # Quiet (below off_level) only far below the cover's median level.
    assert seen.geometric(2.0, latch) == 2.0
    assert seen.geometric(10.0, latch) == latch.off_level
    seen.start()
    assert seen.geometric(2.0, latch) is None


def test_a_cover_that_lasts_keeps_its_first_levels_only() -> None:
    """Minutes under a drop of blood: the median is of the cover's first MAX_FRAMES
    levels, not a sort of every frame since on every frame."""
    latch = LatchSettings()
    cover = CoverStep(lag=2)
    for _ in range(CoverStep.MAX_FRAMES + 2):
        cover.geometric(25.0, latch)
    for _ in range(3 * CoverStep.MAX_FRAMES):
        cover.geometric(1.0, latch)  # later levels change nothing
    assert cover.geometric(5.0, latch) == 5.0  # quiet: below a quarter of 25
    assert len(cover._levels) == CoverStep.MAX_FRAMES


def _clear_delay(seed: int, fid: int, shift_mm: float, moving: bool) -> float:
    sc = occlusion.generate(seed, fiducial=fid, shift_mm=shift_mm, moving=moving)
    fiducials = {i + 1: tuple(map(float, row)) for i, row in enumerate(sc.geometry_mm)}
    cfg = ServiceConfig(
        filter=FilterConfig(),
        arrays=(ArrayConfig(name="array", fiducials=fiducials),),  # type: ignore[arg-type]
    )
    tracker = build_tracker(cfg, "array", [1, 2, 3, 4])
    occ = np.array(
        [tracker.step(z, 0.005 if k else 1.0).occluded for k, z in enumerate(sc.raw_mm)]
    )[:, fid - 1]
    _, first, end = sc.events[0]
    raised = np.flatnonzero(occ[first:end])
    assert raised.size, "the cover was not raised"
    assert occ[first + raised[0] : end].all(), "cleared while still covered"
    cleared = np.flatnonzero(~occ[end:])
    return float(cleared[0]) if cleared.size else float("inf")


@pytest.mark.parametrize(
    ("seed", "fid", "shift_mm", "moving", "before"),
    [
        (1, 1, 0.5, False, 75),  # anchored, the anchor 0.13 mm off: level hovered at 10
        (2, 1, 0.3, True, 122),  # step test's raise, uncovered while moving
    ],
)
def test_covers_that_cleared_late_clear_within_50_frames(
    seed: int, fid: int, shift_mm: float, moving: bool, before: int
) -> None:
    assert _clear_delay(seed, fid, shift_mm, moving) <= 50 < before


@pytest.mark.parametrize(("seed", "fid", "shift_mm"), [(4, 1, 0.5), (3, 1, 0.3)])
def test_a_weakly_seen_cover_raised_by_geometry_is_not_held(
    seed: int, fid: int, shift_mm: float
) -> None:
    # Its lagged median level is below 2/3·on_level: its own level clears it, as before
    # (a version of the rule held these latched to the stream's end).
    sc = occlusion.generate(seed, fiducial=fid, shift_mm=shift_mm, moving=True)
    fiducials = {i + 1: tuple(map(float, row)) for i, row in enumerate(sc.geometry_mm)}
    cfg = ServiceConfig(
        filter=FilterConfig(),
        arrays=(ArrayConfig(name="array", fiducials=fiducials),),  # type: ignore[arg-type]
    )
    tracker = build_tracker(cfg, "array", [1, 2, 3, 4])
    occ = np.array(
        [tracker.step(z, 0.005 if k else 1.0).occluded for k, z in enumerate(sc.raw_mm)]
    )[:, fid - 1]
    _, first, end = sc.events[0]
    assert occ[first:end].any()
    assert not occ[end + 50 :].any()
