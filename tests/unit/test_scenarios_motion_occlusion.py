"""The motion and occlusion scenarios: documented bounds, events, reproducibility."""

from __future__ import annotations

import numpy as np
import pytest

from kf_clients.sim.scenarios import generator, motion, occlusion


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_motion_stays_within_its_speed_and_acceleration_bounds(seed: int) -> None:
    sc = motion.generate(seed, duration_s=30.0)
    dt = 1.0 / sc.rate_hz
    speed = np.linalg.norm(np.diff(sc.truth_mm, axis=0) / dt, axis=2)
    accel = np.linalg.norm(np.diff(sc.truth_mm, 2, axis=0) / dt**2, axis=2)
    assert speed.max() <= motion.MAX_SPEED_MM_S
    assert accel.max() <= motion.MAX_ACCEL_MM_S2
    assert speed.max() > 0.6 * motion.MAX_SPEED_MM_S  # it is a real hand-held stream
    assert (speed < 1e-9).mean() > 0.2  # with pauses


def test_motion_is_rigid_and_reproducible() -> None:
    a, b = motion.generate(4, duration_s=5.0), motion.generate(4, duration_s=5.0)
    np.testing.assert_array_equal(a.raw_mm, b.raw_mm)
    distances = np.linalg.norm(a.truth_mm[:, 0] - a.truth_mm[:, 3], axis=1)
    np.testing.assert_allclose(distances, np.linalg.norm(a.geometry_mm[0] - a.geometry_mm[3]))
    assert generator("motion") is motion.generate


@pytest.mark.parametrize("moving", [False, True])
def test_occlusion_shifts_one_fiducial_with_spikes_at_both_ends(moving: bool) -> None:
    sc = occlusion.generate(3, fiducial=2, shift_mm=0.5, moving=moving, noise_std_mm=(0, 0, 0))
    label, first, end = sc.events[0]
    assert label == "occluded:2" and (first, end) == (400, 800)
    offset = sc.raw_mm - sc.truth_mm
    np.testing.assert_allclose(np.linalg.norm(offset[first + 1 : end, 1], axis=1), 0.5)
    assert np.linalg.norm(offset[first, 1]) > 3.0
    assert np.linalg.norm(offset[end, 1]) > 3.0
    np.testing.assert_allclose(np.delete(offset, 1, axis=1), 0.0)
    assert (offset[:first] == 0).all() and (offset[end + 1 :] == 0).all()


def test_occlusion_hidden_and_direction_options() -> None:
    sc = occlusion.generate(0, fiducial=4, hidden=True)
    label, first, end = sc.events[0]
    assert label == "missing:4"
    assert np.isnan(sc.raw_mm[first:end, 3]).all() and np.isfinite(sc.raw_mm[:first]).all()
    sc = occlusion.generate(
        0, direction=(0.0, 0.0, 2.0), shift_mm=1.0, spike_mm=0.0, noise_std_mm=(0, 0, 0)
    )
    np.testing.assert_allclose(sc.raw_mm[500, 0] - sc.truth_mm[500, 0], [0.0, 0.0, 1.0])
    with pytest.raises(ValueError, match="fiducial"):
        occlusion.generate(0, fiducial=7)
