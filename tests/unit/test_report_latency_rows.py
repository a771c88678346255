"""kf-report's latency table: one row per measurement per array, never twice (issue 16)."""

from __future__ import annotations

from pathlib import Path

import pytest

from kf_clients import recording, report
from kf_clients.recording import RowBuilder
from kf_service.wire import Alert, FilteredFiducial, FilteredFrame, RawFiducial, RawFrame, encode

T0 = 1_700_000_000_000_000_000
ROWS = ("filtered_publish", "recv_raw", "recv_truth", "recv_filtered", "recv_alerts")


def two_array_recording(path: Path) -> None:
    """Arrays a0 and a1 of tracker sim: raw, truth and filtered frames and one alert each."""
    messages = []
    for array in ("a0", "a1"):
        for k in range(20):
            t_ns = T0 + k * 5_000_000
            raw = encode(RawFrame(k, t_ns, [RawFiducial(1, (1.0, 2.0, 3.0))]))
            for stream in ("raw", "truth"):
                messages.append((stream, f"kf/{stream}/sim/{array}", raw, t_ns + 100_000))
            fid = FilteredFiducial(1, (1.0, 2.0, 3.0), (0.0, 0.0, 0.0), (0.1, 0.1, 0.1), "tracking")
            filtered = encode(FilteredFrame(k, t_ns, t_ns + 200_000, [fid]))
            messages.append(("filtered", f"kf/filtered/sim/{array}", filtered, t_ns + 300_000))
        alert = encode(Alert(19, T0 + 19 * 5_000_000, "stale", True, None, "critical", 0.1))
        messages.append(("alerts", f"kf/alerts/sim/{array}", alert, T0 + 200_000_000))
    conn = recording.open_for_writing(path)
    recording.write_rows(conn, RowBuilder.for_connection(conn, "kf").build(messages))
    conn.close()


def test_each_latency_row_is_printed_once_per_array(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    db = tmp_path / "two.db"
    two_array_recording(db)
    assert report.main([str(db)]) == 0
    out = capsys.readouterr().out
    sections = out.split("\nsim/")[1:]  # each array's detail, after the summary
    assert [s.splitlines()[0] for s in sections] == ["a0", "a1"]
    for section in sections:
        table = section[section.index("latency (µs)") :].splitlines()[1:]
        names = [line.split()[0] for line in table if line.strip()]
        assert names == list(ROWS), section
