"""Re-acquisition helpers (service/core/reacquire): the geometry's vouch, the rigid rate."""

from __future__ import annotations

import numpy as np
import pytest

from kf_clients.sim.scenarios.fast import FAST_GEOMETRY_MM
from kf_clients.sim.scenarios.motion import axis_angle
from kf_clients.sim.scenarios.paper import PAPER_GEOMETRY_MM
from kf_service.core.reacquire import FrameGate, Review, Vouch, review, rigid_rate

R = np.array([0.0225, 0.0225, 0.0441])


def placed(geometry: np.ndarray, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    rotation = axis_angle(axis / np.linalg.norm(axis), rng.uniform(0, np.pi))
    out: np.ndarray = geometry @ rotation.T + rng.normal(size=3) * 300.0
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_rigid_rate_is_exact_for_a_rigid_motion(seed: int) -> None:
    rng = np.random.default_rng(seed)
    points = placed(FAST_GEOMETRY_MM, seed)
    u, omega = rng.normal(size=3) * 500.0, rng.normal(size=3) * 3.0
    centre = points[:3].mean(axis=0)
    rates = u + np.cross(omega, points - centre)  # v(p) = u + ω × (p − c)
    np.testing.assert_allclose(rigid_rate(points[:3], rates[:3], points[3]), rates[3], atol=1e-9)
    # One other point: its own rate. Two: exact for a translation.
    np.testing.assert_array_equal(rigid_rate(points[:1], rates[:1], points[3]), rates[0])
    two = np.tile(u, (2, 1))
    np.testing.assert_allclose(rigid_rate(points[:2], two, points[3]), u, atol=1e-9)


def vouch_case(seed: int) -> tuple[Vouch, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    truth = placed(FAST_GEOMETRY_MM, seed)
    z = truth + rng.normal(size=truth.shape) * np.sqrt(R)
    others = np.array([False, True, True, True])
    return Vouch(FAST_GEOMETRY_MM, R, 30.0), z, others


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_geometry_vouches_for_a_true_return_against_a_runaway_prediction(seed: int) -> None:
    vouch, z, others = vouch_case(seed)
    runaway = z[0] + np.array([150.0, -60.0, 20.0])  # a coasted prediction, far off
    assert vouch.judge(z, 0, others, runaway) is True
    assert vouch.judge(z, 0, others) is True  # no prediction: the measurement agrees


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_geometry_refutes_a_spike_and_cannot_tell_when_both_agree(seed: int) -> None:
    vouch, z, others = vouch_case(seed)
    good = z[0].copy()
    z[0] += np.array([0.0, 3.0, 0.0])  # a partly hidden marker: 3 mm off
    assert vouch.judge(z, 0, others, good) is False
    z[0] = good
    near = good + 0.05  # the prediction agrees with the placement too
    assert vouch.judge(z, 0, others, near) is None


def test_too_few_others_or_a_blind_direction_cannot_refute() -> None:
    vouch, z, _ = vouch_case(4)
    assert vouch.judge(z, 0, np.array([False, True, True, False])) is None
    # The paper's coplanar array: fiducial 1 along the normal keeps 0.5 % of a shift, so
    # the others' fit cannot tell a 2 mm shift there from noise: not refuted.
    truth = placed(PAPER_GEOMETRY_MM, 4)
    normal = np.cross(truth[1] - truth[2], truth[3] - truth[2])
    normal /= np.linalg.norm(normal)
    zp = truth.copy()
    zp[0] += 2.0 * normal
    paper = Vouch(PAPER_GEOMETRY_MM, R, 30.0)
    assert paper.judge(zp, 0, np.array([False, True, True, True])) is True
    assert paper.judge(zp, 0, np.array([False, True, True, True]), truth[0]) is None


def frame_gate(**changes: object) -> FrameGate:
    base: dict[str, object] = {
        "rejected": [False],
        "returning": [True],
        "live": [True],
        "missed": [True],
        "stale": [False],
        "spike_allowed": [True],
        "fast": False,
    }
    base.update(changes)
    return FrameGate(**base)  # type: ignore[arg-type]


def test_review_keeps_a_rejected_fiducial_the_geometry_vouches_for() -> None:
    kept = review(frame_gate(returning=[False], rejected=[True]), lambda row, against: True)
    assert kept.rejected == [False] and kept.restart == [False]
    cannot = frame_gate(returning=[False], rejected=[True])
    assert review(cannot, lambda row, against: None).rejected == [True]
    assert review(cannot._replace(fast=True), lambda row, against: None).rejected == [False]
    assert review(cannot, lambda row, against: False).rejected == [True]


def test_review_restarts_a_missed_return_and_trusts_it_where_vouched() -> None:
    asked: list[tuple[int, bool]] = []

    def vouched(row: int, against: bool) -> bool | None:
        asked.append((row, against))
        return True

    out = review(frame_gate(), vouched)
    assert out == Review([False], [True], [0]) and asked == [(0, True)]
    taken = review(frame_gate(), lambda row, against: None)
    assert taken == Review([False], [True], [])  # nothing can tell: taken, not trusted
    # A stale prediction that happens to be near: only the measurement is asked.
    asked.clear()
    stale = review(frame_gate(missed=[False], stale=[True]), vouched)
    assert stale == Review([False], [True], [0]) and asked == [(0, False)]
    assert review(frame_gate(missed=[False]), vouched) == Review([False], [False], [])


def test_review_rejects_a_refuted_return_only_while_the_gate_may() -> None:
    refuted = review(frame_gate(), lambda row, against: False)
    assert refuted == Review([True], [False], [])
    lasting = review(frame_gate(spike_allowed=[False]), lambda row, against: False)
    assert lasting == Review([False], [True], [])  # taken, untrusted


def test_review_trusts_a_dropped_filters_return_where_its_measurement_agrees() -> None:
    dropped = frame_gate(live=[False])
    assert review(dropped, lambda row, against: True) == Review([False], [False], [0])
    assert review(dropped, lambda row, against: False) == Review([False], [False], [])
