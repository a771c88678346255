"""The recorder's queue and writer thread, fed directly (no bus, no sockets)."""

from __future__ import annotations

import json
from pathlib import Path

from kf_clients import recording
from kf_clients.record import Recorder
from kf_service.wire import RawFiducial, RawFrame, encode


def raw(seq: int) -> bytes:
    return encode(RawFrame(seq=seq, t_ns=1_000 + seq, fiducials=[RawFiducial(1, (1.0, 2.0, 3.0))]))


def test_everything_queued_before_stop_is_written(tmp_path: Path) -> None:
    conn = recording.open_for_writing(tmp_path / "r.db")
    recorder = Recorder(conn, "kf", batch_max=64)
    recorder.start()
    on_raw, on_truth = recorder.on_message("raw"), recorder.on_message("truth")
    for seq in range(1000):
        on_raw("kf/raw/t/a", raw(seq))
        on_truth("kf/truth/t/a", raw(seq))
    recorder.stop(timeout_s=10)
    assert not recorder.alive and recorder.error is None
    assert recorder.written["raw"] == 1000 and recorder.written["truth"] == 1000
    assert recorder.commits >= 2000 // 64
    counts = conn.execute("SELECT stream, COUNT(DISTINCT seq) FROM frames GROUP BY stream")
    assert dict(counts) == {"raw": 1000, "truth": 1000}
    conn.close()


def test_a_full_queue_drops_and_counts_without_blocking(tmp_path: Path) -> None:
    conn = recording.open_for_writing(tmp_path / "r.db")
    recorder = Recorder(conn, "kf", queue_size=10)  # writer not started: nothing drains
    on_raw = recorder.on_message("raw")
    for seq in range(25):
        on_raw("kf/raw/t/a", raw(seq))
    assert recorder.dropped["raw"] == 15 and recorder.queue.qsize() == 10
    assert "dropped 15" in recorder.status_line()
    recorder.start()
    recorder.stop(timeout_s=10)
    assert conn.execute("SELECT COUNT(*) FROM frames").fetchone()[0] == 10
    conn.close()


def test_messages_that_decode_but_cannot_be_stored_do_not_stop_the_writer(tmp_path: Path) -> None:
    conn = recording.open_for_writing(tmp_path / "r.db")
    recorder = Recorder(conn, "kf")
    recorder.start()
    on_raw, on_alerts = recorder.on_message("raw"), recorder.on_message("alerts")
    huge = json.dumps({"v": 1, "seq": 2**70, "t_ns": 5, "fiducials": []}).encode()
    surrogate = b'{"seq":1,"t_ns":2,"kind":"stale","active":true,"message":"\\ud800"}'
    on_raw("kf/raw/t/a", raw(0))
    on_raw("kf/raw/t/a", huge)  # an integer SQLite cannot hold
    on_alerts("kf/alerts/t/a", surrogate)  # a lone surrogate: refused by msgspec or SQLite
    on_raw("kf/raw/t/a", raw(1))
    recorder.stop(timeout_s=10)
    assert recorder.error is None
    assert conn.execute("SELECT seq FROM frames ORDER BY seq").fetchall() == [(0,), (1,)]
    assert recording.undecodable_counts(conn) == {"raw": 1, "alerts": 1}
    assert recorder.undecodable == 2
    conn.close()
