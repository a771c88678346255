"""Static and dropout scenarios: reproducible by seed, the noise asked for, spans as recorded."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from kf_clients.sim.scenarios import PAPER_NOISE_STD_MM, dropout, generator, static
from kf_clients.sim.scenarios.paper import BURN_IN_FRAMES, PAPER_FIDUCIALS_MM, paper_truth

SEEDS = [0, 1, 7, 2024]


@pytest.mark.parametrize("name", ["static", "dropout"])
@pytest.mark.parametrize("seed", SEEDS, ids=[f"seed{s}" for s in SEEDS])
def test_same_seed_same_bits_other_seed_other_noise(name: str, seed: int) -> None:
    generate = generator(name)
    a, b = generate(seed=seed, duration_s=3.0), generate(seed=seed, duration_s=3.0)
    assert a.raw_mm.tobytes() == b.raw_mm.tobytes()
    assert a.truth_mm.tobytes() == b.truth_mm.tobytes()
    assert np.array_equal(a.frame_sent, b.frame_sent)
    assert a.events == b.events
    other = generate(seed=seed + 1, duration_s=3.0)
    assert not np.array_equal(np.nan_to_num(a.raw_mm), np.nan_to_num(other.raw_mm))


@pytest.mark.parametrize(
    "noise_std_mm", [PAPER_NOISE_STD_MM, (0.3, 0.05, 0.1)], ids=["paper-noise", "override"]
)
def test_static_noise_std_is_recovered(noise_std_mm: tuple[float, float, float]) -> None:
    scenario = static.generate(seed=11, duration_s=60.0, noise_std_mm=noise_std_mm)
    assert scenario.raw_mm.shape == (12000, 4, 3)
    error = (scenario.raw_mm - scenario.truth_mm).reshape(-1, 3)
    # 48,000 samples per axis: the sample std is within ~0.3 % of the truth (1 σ).
    np.testing.assert_allclose(error.std(axis=0), noise_std_mm, rtol=0.02)
    np.testing.assert_allclose(error.mean(axis=0), 0.0, atol=0.01)


def test_static_array_is_the_papers_start_pose_and_never_moves() -> None:
    scenario = static.generate(seed=0, duration_s=1.0, rate_hz=100.0)
    assert scenario.n_frames == 100
    assert scenario.rate_hz == 100.0
    assert np.array_equal(scenario.truth_mm, np.broadcast_to(PAPER_FIDUCIALS_MM, (100, 4, 3)))
    assert scenario.frame_sent.all()
    assert not np.isnan(scenario.raw_mm).any()
    assert scenario.fiducial_ids.tolist() == [1, 2, 3, 4]
    np.testing.assert_allclose(scenario.geometry_mm.mean(axis=0), 0.0, atol=1e-12)


@pytest.mark.parametrize("seed", SEEDS, ids=[f"seed{s}" for s in SEEDS])
def test_dropout_spans_are_exactly_what_events_record(seed: int) -> None:
    scenario = dropout.generate(seed=seed, duration_s=10.0)
    n = scenario.n_frames
    assert n == 2000
    expected_missing = np.zeros((n, 4), dtype=bool)
    expected_sent = np.ones(n, dtype=bool)
    kinds = {"short": 0, "long": 0, "gap": 0}
    for label, first, end in scenario.events:
        length = end - first
        if label == "gap":
            assert 1 <= length <= 20
            expected_sent[first:end] = False
            kinds["gap"] += 1
        else:
            kind, fid = label.split(":")
            assert kind == "missing"
            expected_missing[first:end, int(fid) - 1] = True
            if length <= 5:
                kinds["short"] += 1
            else:
                assert length >= 60 and 100 <= length <= 400  # 0.5–2 s at 200 fps
                kinds["long"] += 1
    assert np.array_equal(np.isnan(scenario.raw_mm).any(axis=2), expected_missing)
    assert np.array_equal(scenario.frame_sent, expected_sent)
    assert kinds == {"short": 8, "long": 2, "gap": 4}
    assert not np.isnan(scenario.truth_mm).any()


@pytest.mark.parametrize("seed", SEEDS, ids=[f"seed{s}" for s in SEEDS])
def test_dropout_events_are_apart_and_never_two_at_once(seed: int) -> None:
    scenario = dropout.generate(seed=seed, duration_s=30.0)
    spans = sorted((first, end) for _, first, end in scenario.events)
    assert spans[0][0] >= BURN_IN_FRAMES
    for (_, end), (first, _) in itertools.pairwise(spans):
        assert first - end >= dropout.SPACING_FRAMES
    assert spans[-1][1] <= scenario.n_frames
    assert (np.isnan(scenario.raw_mm).any(axis=2).sum(axis=1) <= 1).all()


def test_dropout_follows_the_paper_trajectory_with_the_noise_asked_for() -> None:
    scenario = dropout.generate(seed=5, duration_s=10.0, noise_std_mm=(0.1, 0.2, 0.3))
    assert np.array_equal(scenario.truth_mm, paper_truth(2000, 200.0))
    error = (scenario.raw_mm - scenario.truth_mm).reshape(-1, 3)
    error = error[~np.isnan(error).any(axis=1)]
    np.testing.assert_allclose(error.std(axis=0), (0.1, 0.2, 0.3), rtol=0.05)


def test_short_dropout_stream_keeps_only_the_events_that_fit() -> None:
    scenario = dropout.generate(seed=3, duration_s=1.0)
    assert scenario.n_frames == 200
    for _, first, end in scenario.events:
        assert BURN_IN_FRAMES <= first < end <= 200 - dropout.SPACING_FRAMES
