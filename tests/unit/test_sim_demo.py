"""The demo's own parts: what it collects from the bus and the table it prints."""

from __future__ import annotations

import re

import numpy as np

from kf_clients.sim.demo import Collector, paper_table, rms_3d_mm
from kf_clients.sim.scenarios import paper
from kf_clients.sim.scenarios.paper import PAPER_TABLE
from kf_service.wire import Alert, FilteredFiducial, FilteredFrame, encode


def _filtered(seq: int, xyz: list[tuple[float, float, float] | None]) -> bytes:
    fiducials = [
        FilteredFiducial(id=i + 1, xyz=p, vel=None, std=None, status="tracking" if p else "lost")
        for i, p in enumerate(xyz)
    ]
    return encode(FilteredFrame(seq=seq, t_ns=seq, t_pub_ns=seq, fiducials=fiducials))


def test_collector_decodes_positions_by_seq_and_counts_what_does_not_decode() -> None:
    scenario = paper.generate(seed=0, n_frames=10)
    collector = Collector(scenario)
    collector.on_filtered(
        "kf/filtered/sim/array0", _filtered(3, [(1.0, 2.0, 3.0), None, None, (4.0, 5.0, 6.0)])
    )
    collector.on_filtered("kf/filtered/sim/array0", b"not json")
    collector.on_filtered("kf/filtered/sim/array0", _filtered(99, [None] * 4))  # beyond the run
    collector.on_alert(
        "kf/alerts/sim/array0/2",
        encode(Alert(seq=4, t_ns=0, kind="missing", active=True, fiducial=2)),
    )
    collector.on_alert("kf/alerts/sim/array0", b"{}")
    assert collector.received == 3
    assert collector.alerts == []  # nothing is decoded on the callback's thread
    collector.decode_new()
    assert collector.undecodable == 2
    assert collector.filtered_mm[3, 0].tolist() == [1.0, 2.0, 3.0]
    assert collector.filtered_mm[3, 3].tolist() == [4.0, 5.0, 6.0]
    assert np.isnan(collector.filtered_mm[3, 1:3]).all()
    assert np.isnan(collector.filtered_mm[:3]).all()
    assert collector.alerts == ["missing raised fiducial 2 at seq 4"]
    collector.decode_new()  # nothing new: nothing counted twice
    assert collector.undecodable == 2
    assert len(collector.alerts) == 1


def test_collector_lists_edges_not_the_repetitions_of_an_active_alert() -> None:
    collector = Collector(paper.generate(seed=0, n_frames=10))
    for seq, repeat in ((4, False), (6, True), (8, True)):
        alert = Alert(seq=seq, t_ns=0, kind="overload", active=True, repeat=repeat)
        collector.on_alert("kf/alerts/sim/array0", encode(alert))
    collector.decode_new()
    assert collector.alerts == ["overload raised at seq 4"]


def test_rms_3d_ignores_rows_with_nan() -> None:
    error = np.array([[[3.0, 4.0, 0.0], [np.nan, 0.0, 0.0]], [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]])
    assert rms_3d_mm(error) == np.sqrt(25.0 / 3)
    assert np.isnan(rms_3d_mm(np.full((2, 1, 3), np.nan)))


def test_paper_table_uses_frames_after_burn_in_that_came_back() -> None:
    scenario = paper.generate(seed=4, n_frames=300)
    rng = np.random.default_rng(4)
    # A "filter" whose error is known: truth + N(0, 0.01²) on every axis.
    filtered = scenario.truth_mm + rng.normal(size=scenario.truth_mm.shape) * 0.01
    filtered[150:160] = np.nan  # frames that never came back
    filtered[:100] = 1e6  # burn-in: must not count
    text = paper_table(scenario, filtered)
    rows = [line for line in text.splitlines() if line.startswith("fiducial")]
    assert len(rows) == 12
    assert "over 190 frames after the 100-frame burn-in" in text
    first = re.findall(r"[-+0-9.e]+", rows[0].split(",", 1)[1])
    raw_mse, kf_mse, ratio, paper_raw, paper_kf = (float(x) for x in first[:5])
    used = np.r_[100:150, 160:300]
    expected_raw = ((scenario.raw_mm[used, 0, 0] - scenario.truth_mm[used, 0, 0]) ** 2).mean()
    assert raw_mse == float(f"{expected_raw:.2e}")
    assert 0.5e-4 < kf_mse < 2e-4
    assert abs(ratio - raw_mse / kf_mse) <= 0.02 * ratio  # the printed MSEs are rounded
    assert (paper_raw, paper_kf) == PAPER_TABLE[(1, "X")][:2]


def test_paper_values_are_table_1_of_the_paper() -> None:
    assert len(PAPER_TABLE) == 12
    raw = np.array([v[0] for v in PAPER_TABLE.values()])
    kf = np.array([v[1] for v in PAPER_TABLE.values()])
    assert raw.min() >= 2.0e-2 and raw.max() <= 4.5e-2
    assert kf.min() >= 2.3e-4 and kf.max() <= 9.5e-4
    assert PAPER_TABLE[(2, "Z")][:2] == (4.28e-2, 9.46e-4)
