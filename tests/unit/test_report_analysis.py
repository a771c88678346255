"""The report's numeric functions against answers worked out independently here."""

from __future__ import annotations

import math

import numpy as np
import pytest

from kf_clients import analysis
from kf_clients.analysis import AlertEvent


def test_match_by_seq_pairs_common_seqs_in_order() -> None:
    a = np.array([0, 1, 2, 5, 7, 9], dtype=np.int64)
    b = np.array([1, 2, 3, 7, 9, 10], dtype=np.int64)
    ia, ib = analysis.match_by_seq(a, b)
    assert a[ia].tolist() == [1, 2, 7, 9]
    assert b[ib].tolist() == [1, 2, 7, 9]


@pytest.mark.parametrize("seed", [3, 11])
def test_error_table_matches_a_plain_loop(seed: int) -> None:
    rng = np.random.default_rng(seed)
    t, n = 50, 2
    truth = rng.normal(size=(t, n, 3)) * 10
    raw = truth + rng.normal(size=(t, n, 3)) * 0.2
    filtered = truth + 0.05 + rng.normal(size=(t, n, 3)) * 0.02  # biased on purpose
    raw[4, 1] = np.nan  # a fiducial not seen
    filtered[9, 0, 2] = np.nan  # a lost one
    table = analysis.error_table(raw, filtered, truth)
    for i in range(n):
        for axis in range(3):
            used = [
                k
                for k in range(t)
                if not (math.isnan(raw[k, i, axis]) or math.isnan(filtered[k, i, axis]))
            ]
            raw_err = [raw[k, i, axis] - truth[k, i, axis] for k in used]
            filt_err = [filtered[k, i, axis] - truth[k, i, axis] for k in used]
            raw_mse = sum(e * e for e in raw_err) / len(used)
            filt_mse = sum(e * e for e in filt_err) / len(used)
            mean = sum(filt_err) / len(used)
            filt_var = sum((e - mean) ** 2 for e in filt_err) / len(used)
            cell = table[i][axis]
            assert cell.n == len(used)
            assert cell.raw_mse == pytest.approx(raw_mse, rel=1e-12)
            assert cell.filtered_mse == pytest.approx(filt_mse, rel=1e-12)
            assert cell.filtered_error_var == pytest.approx(filt_var, rel=1e-12)
            assert cell.ratio == pytest.approx(raw_mse / filt_mse, rel=1e-12)
            # The bias shows: MSE exceeds the variance by about the squared bias.
            assert cell.filtered_mse - cell.filtered_error_var == pytest.approx(
                mean * mean, rel=1e-9
            )
    assert table[1][0].n == t - 1 and table[0][2].n == t - 1


def test_error_table_of_a_missing_stream_is_nan() -> None:
    truth = np.zeros((5, 1, 3))
    table = analysis.error_table(np.full((5, 1, 3), np.nan), truth + 1.0, truth)
    assert math.isnan(table[0][0].raw_mse) and table[0][0].n == 0


def test_percentiles_of_1_to_100() -> None:
    p = analysis.percentiles(np.arange(1, 101, dtype=np.float64))
    # numpy's default (linear) percentile of 1..100: rank q/100·99 from 1.
    assert p == pytest.approx({"n": 100, "p50": 50.5, "p90": 90.1, "p99": 99.01, "max": 100.0})
    assert analysis.percentiles(np.array([], dtype=np.float64))["n"] == 0


def test_seq_gaps_and_unanswered() -> None:
    seq = np.array([0, 1, 2, 5, 6, 9, 10], dtype=np.int64)
    assert analysis.seq_gaps(seq) == [(3, 4), (7, 8)]
    assert analysis.seq_gaps(np.array([4], dtype=np.int64)) == []
    filtered = np.array([0, 2, 5, 6, 10], dtype=np.int64)
    assert analysis.unanswered(seq, filtered).tolist() == [1, 9]


def test_alert_episodes_pair_raise_and_clear_per_kind_and_fiducial() -> None:
    ns = 5_000_000  # one frame at 200 fps
    events = [
        AlertEvent("missing", 2, 10, 10 * ns, True),
        AlertEvent("stale", None, 12, 12 * ns, True, "critical"),
        AlertEvent("missing", 3, 13, 13 * ns, True),
        AlertEvent("missing", 2, 14, 14 * ns, True),  # a repeated raise: same episode
        AlertEvent("missing", 2, 30, 30 * ns, False),
        AlertEvent("stale", None, 40, 40 * ns, False),
        AlertEvent("lost", 1, 5, 5 * ns, False),  # raised before the recording began
    ]
    episodes = analysis.alert_episodes(events)
    summary = [
        (e.kind, e.fiducial, e.raised_seq, e.cleared_seq, e.duration_frames) for e in episodes
    ]
    assert summary == [
        ("lost", 1, None, 5, None),
        ("missing", 2, 10, 30, 20),
        ("stale", None, 12, 40, 28),
        ("missing", 3, 13, None, None),  # still active at the end
    ]
    assert episodes[1].duration_s == pytest.approx(0.1)
    assert episodes[2].severity == "critical"
