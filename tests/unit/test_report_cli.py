"""kf-report on real recording files: numbers, text layout, JSON, plots, noise snippet."""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import numpy as np
import pytest
import yaml

from kf_clients import recording, report
from kf_clients.recording import RowBuilder
from kf_clients.sim.scenarios import PAPER_NOISE_STD_MM
from kf_clients.sim.scenarios.paper import generate
from kf_service.core.kalman import FilterBank
from kf_service.core.noise import PaperNoise
from kf_service.wire import (
    Alert,
    FilteredFiducial,
    FilteredFrame,
    RawFiducial,
    RawFrame,
    encode,
)

T0 = 1_700_000_000_000_000_000
FRAME_NS = 5_000_000


def _xyz(p: np.ndarray) -> tuple[float, float, float] | None:
    return None if np.isnan(p[0]) else (float(p[0]), float(p[1]), float(p[2]))


def make_recording(path: Path, seed: int, n_frames: int = 400, still: bool = False) -> None:
    """The paper scenario through the paper's filter, as kf-record would have stored it.

    Raw seq 7 gets no filtered answer (a rejection) and raw seq 50..52 are never sent.
    """
    scenario = generate(seed=seed, n_frames=n_frames)
    truth_mm, raw_mm = scenario.truth_mm, scenario.raw_mm
    if still:
        rng = np.random.default_rng(seed)
        truth_mm = np.repeat(truth_mm[:1], n_frames, axis=0)
        raw_mm = truth_mm + rng.normal(size=truth_mm.shape) * np.asarray(PAPER_NOISE_STD_MM)
    bank = FilterBank(4, PaperNoise(1e-6), (0.0225, 0.0225, 0.0441))
    ids = [int(i) for i in scenario.fiducial_ids]
    messages = []
    for k in range(n_frames):
        if 50 <= k <= 52:
            continue
        t_ns = T0 + k * FRAME_NS
        for stream, values in (("raw", raw_mm[k]), ("truth", truth_mm[k])):
            frame = RawFrame(
                k, t_ns, [RawFiducial(i, _xyz(p)) for i, p in zip(ids, values, strict=True)]
            )
            messages.append((stream, f"kf/{stream}/sim/a0", encode(frame), t_ns + 100_000))
        step = bank.step(raw_mm[k], FRAME_NS / 1e9)
        if k == 7:
            continue
        fids = [
            FilteredFiducial(i, _xyz(p), _xyz(v), _xyz(s), "tracking")
            for i, p, v, s in zip(
                ids, step.position_mm, step.velocity_mm_s, step.std_mm, strict=True
            )
        ]
        filtered = FilteredFrame(k, t_ns, t_ns + 200_000 + 1000 * (k % 10), fids)
        messages.append(("filtered", "kf/filtered/sim/a0", encode(filtered), t_ns + 300_000))
    for seq, active in ((200, True), (230, False), (300, True)):
        alert = Alert(seq, T0 + seq * FRAME_NS, "missing", active, fiducial=3)
        messages.append(("alerts", "kf/alerts/sim/a0/3", encode(alert), T0 + seq * FRAME_NS))
    conn = recording.open_for_writing(path)
    recording.write_rows(conn, RowBuilder.for_connection(conn, "kf").build(messages))
    conn.close()


def run_json(capsys: pytest.CaptureFixture[str], *args: str) -> dict:
    assert report.main([*args, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


@pytest.mark.parametrize("seed", [21])
def test_json_report_matches_sql_and_numpy(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], seed: int
) -> None:
    db = tmp_path / "r.db"
    make_recording(db, seed)
    doc = run_json(capsys, str(db), "--burn-in", "100")
    (arr,) = doc["arrays"]
    assert (arr["tracker"], arr["array"]) == ("sim", "a0")
    assert arr["frames"] == {"raw": 397, "truth": 397, "filtered": 396, "alerts": 3}
    assert arr["rejections"] == {"count": 1, "first_seqs": [7]}
    assert arr["seq_gaps"] == {"missing": 3, "gaps": [[50, 52]], "gap_count": 1}
    assert arr["alerts"]["raised"] == 2 and arr["alerts"]["active_at_end"] == 1
    assert arr["alerts"]["episodes"][0]["duration_frames"] == 30
    lat = arr["latency_us"]
    answered = [k for k in range(400) if k != 7 and not 50 <= k <= 52]
    publish_us = [200 + k % 10 for k in answered]  # as make_recording stamps them
    assert lat["filtered_publish"]["p50"] == pytest.approx(np.percentile(publish_us, 50))
    assert lat["filtered_publish"]["p99"] == pytest.approx(np.percentile(publish_us, 99))
    assert lat["filtered_publish"]["max"] == 209.0
    assert lat["recv_raw"]["p99"] == pytest.approx(100.0)

    # Independently: join the per-fiducial rows in SQL, average with numpy.
    conn = sqlite3.connect(db)
    rows = np.array(
        conn.execute(
            "SELECT t.id, r.x - t.x, r.y - t.y, r.z - t.z, f.x - t.x, f.y - t.y, f.z - t.z "
            "FROM fiducials t JOIN fiducials r ON r.seq = t.seq AND r.id = t.id "
            "JOIN fiducials f ON f.seq = t.seq AND f.id = t.id "
            "WHERE t.stream='truth' AND r.stream='raw' AND f.stream='filtered' AND t.seq >= 100"
        ).fetchall()
    )
    conn.close()
    table = arr["paper_table"]
    assert table["frames_matched"] == 300  # seqs 100..399: the gap and rejection are earlier
    for entry in table["fiducials"]:
        mine = rows[rows[:, 0] == entry["id"]]
        for a, ax in enumerate("xyz"):
            cell = entry[ax]
            assert cell["n"] == mine.shape[0]
            assert cell["raw_mse"] == pytest.approx(np.mean(mine[:, 1 + a] ** 2), rel=1e-9)
            assert cell["filtered_mse"] == pytest.approx(np.mean(mine[:, 4 + a] ** 2), rel=1e-9)
            assert cell["filtered_error_var"] == pytest.approx(np.var(mine[:, 4 + a]), rel=1e-9)
            assert 10 < cell["ratio"] < 500  # the filter helps, by the paper's order of magnitude


def test_text_report_puts_the_summary_first(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    db = tmp_path / "r.db"
    make_recording(db, 3)
    assert report.main([str(db)]) == 0
    out = capsys.readouterr().out
    assert out.index("Summary") < out.index("paper table") < out.index("latency (µs)")
    assert "sim/a0" in out.splitlines()[4]
    assert "missing   fiducial 3   raised seq 200, cleared seq 230" in out
    assert "raised seq 300, cleared still active" in out


def test_filters_and_bad_files(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    db = tmp_path / "r.db"
    make_recording(db, 4, n_frames=150)
    assert run_json(capsys, str(db), "--tracker", "other")["arrays"] == []
    assert len(run_json(capsys, str(db), "--array", "a0")["arrays"]) == 1
    assert report.main([str(tmp_path / "nope.db")]) == 2
    assert "no such file" in capsys.readouterr().err


def test_estimate_noise_prints_a_yaml_snippet_within_5_percent(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    db = tmp_path / "still.db"
    make_recording(db, 9, n_frames=1000, still=True)
    doc = run_json(capsys, str(db), "--estimate-noise")
    (noise,) = doc["noise"]
    assert noise["still"] is True
    np.testing.assert_allclose(noise["std_mm"], PAPER_NOISE_STD_MM, rtol=0.05)
    snippet = yaml.safe_load(noise["yaml"])
    np.testing.assert_allclose(snippet["filter"]["r_mm2"], np.square(PAPER_NOISE_STD_MM), rtol=0.1)
    assert report.main([str(db), "--estimate-noise"]) == 0
    text = capsys.readouterr().out
    assert "filter:\n      r_mm2: [" in text and "WARNING" not in text


def test_estimate_noise_warns_on_a_moving_array(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    db = tmp_path / "moving.db"
    make_recording(db, 9, n_frames=1000)
    assert report.main([str(db), "--estimate-noise"]) == 0
    assert "WARNING: the array was not still" in capsys.readouterr().out


def test_plots_are_written_and_named_after_what_they_show(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pytest.importorskip("matplotlib")
    db = tmp_path / "r.db"
    make_recording(db, 5, n_frames=250)
    assert report.main([str(db), "--plots", str(tmp_path / "png")]) == 0
    names = sorted(p.name for p in (tmp_path / "png").iterdir())
    assert "sim-a0-fiducial1-xyz-last200.png" in names
    assert "sim-a0-fiducial4-xyz-whole.png" in names
    assert {"sim-a0-squared-error.png", "sim-a0-alerts.png", "sim-a0-latency.png"} <= set(names)
    assert len(names) == 4 * 2 + 3
    for name in names:
        assert (tmp_path / "png" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_sparse_recordings_do_not_trip_the_report(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A burn-in longer than the run, an array with only alerts, one with only raw."""
    db = tmp_path / "r.db"
    make_recording(db, 6, n_frames=120)
    conn = recording.open_for_writing(db)
    only_raw = encode(RawFrame(0, T0, [RawFiducial(1, (1.0, 2.0, 3.0))]))
    stale = encode(Alert(0, T0, "stale", True, severity="critical"))
    messages = [
        ("raw", "kf/raw/other/raw-only", only_raw, T0 + 1),
        ("alerts", "kf/alerts/other/alerts-only", stale, T0 + 2),
    ]
    recording.write_rows(conn, RowBuilder.for_connection(conn, "kf").build(messages))
    conn.close()
    doc = run_json(capsys, str(db), "--burn-in", "500")
    by_name = {a["array"]: a for a in doc["arrays"]}
    assert by_name["a0"]["paper_table"]["frames_matched"] == 0
    assert by_name["a0"]["paper_table"]["mean"]["raw_mse"] == [None, None, None]
    assert by_name["raw-only"]["rejections"]["count"] is None  # no filtered stream at all
    assert by_name["raw-only"]["paper_table"] is None
    assert by_name["alerts-only"]["alerts"]["active_at_end"] == 1
    assert by_name["alerts-only"]["latency_us"]["filtered_publish"]["p50"] is None
    assert report.main([str(db), "--burn-in", "500"]) == 0
    assert "alerts-only" in capsys.readouterr().out
    pytest.importorskip("matplotlib")
    assert report.main([str(db), "--array", "alerts-only", "--plots", str(tmp_path / "p")]) == 0
    names = sorted(p.name for p in (tmp_path / "p").iterdir())
    assert names == ["other-alerts-only-alerts.png", "other-alerts-only-latency.png"]
