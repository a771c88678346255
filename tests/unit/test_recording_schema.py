"""The recording schema round-trips on a real SQLite file."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import numpy as np
import pytest

from kf_clients import recording
from kf_clients.recording import RecordingError, RowBuilder
from kf_service.wire import (
    Alert,
    FilteredFiducial,
    FilteredFrame,
    RawFiducial,
    RawFrame,
    encode,
)

T0 = 1_700_000_000_000_000_000


def raw(seq: int, *xyz: tuple[float, float, float] | None) -> bytes:
    fiducials = [RawFiducial(i + 1, p) for i, p in enumerate(xyz)]
    return encode(RawFrame(seq=seq, t_ns=T0 + seq * 5_000_000, fiducials=fiducials))


def filtered(seq: int, xyz: tuple[float, float, float] | None, status: str = "tracking") -> bytes:
    fid = FilteredFiducial(1, xyz, (0.0, 0.0, 0.0), (0.1, 0.1, 0.1), status)  # type: ignore[arg-type]
    frame = FilteredFrame(
        seq=seq, t_ns=T0 + seq * 5_000_000, t_pub_ns=T0 + seq * 5_000_000 + 123, fiducials=[fid]
    )
    return encode(frame)


def write(path: Path, messages: list[tuple[str, str, bytes, int]]) -> None:
    conn = recording.open_for_writing(path)
    recording.write_rows(conn, RowBuilder.for_connection(conn, "kf").build(messages))
    conn.close()


def test_schema_version_tables_and_indexes(tmp_path: Path) -> None:
    path = tmp_path / "r.db"
    recording.open_for_writing(path).close()
    conn = sqlite3.connect(path)
    assert conn.execute("PRAGMA user_version").fetchone()[0] == recording.SCHEMA_VERSION
    assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    names = {r[0] for r in conn.execute("SELECT name FROM sqlite_master")}
    assert {"frames", "fiducials", "alerts", "undecodable", "meta"} <= names
    assert {"frames_by_array", "fiducials_by_array", "alerts_by_array"} <= names
    columns = [r[1] for r in conn.execute("PRAGMA table_info(frames)")]
    # The contract's columns first and in order (kf-sim --replay reads them by name).
    assert columns[:7] == ["stream", "tracker", "array", "seq", "t_ns", "recv_ns", "payload"]
    plan = " ".join(
        str(r[-1])
        for r in conn.execute(
            "EXPLAIN QUERY PLAN SELECT seq FROM frames "
            "WHERE stream='raw' AND tracker='t' AND array='a' ORDER BY seq"
        )
    )
    assert "frames_by_array" in plan
    conn.close()


def test_frames_fiducials_and_alerts_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "r.db"
    payloads = [raw(0, (1.0, 2.0, 3.0), None), raw(1, (1.5, 2.5, 3.5), (4.0, 5.0, 6.0))]
    alert = Alert(seq=1, t_ns=T0 + 5_000_000, kind="missing", active=True, fiducial=2, value=2.0)
    write(
        path,
        [
            ("raw", "kf/raw/t1/a1", payloads[0], T0 + 10),
            ("raw", "kf/raw/t1/a1", payloads[1], T0 + 5_000_020),
            ("filtered", "kf/filtered/t1/a1", filtered(0, (1.0, 2.0, 3.0)), T0 + 30),
            ("filtered", "kf/filtered/t1/a1", filtered(1, None, "lost"), T0 + 5_000_040),
            ("alerts", "kf/alerts/t1/a1/2", encode(alert), T0 + 5_000_050),
        ],
    )
    conn = recording.open_for_reading(path)
    stored = conn.execute("SELECT payload FROM frames WHERE stream='raw' ORDER BY seq").fetchall()
    assert [bytes(p) for (p,) in stored] == payloads  # the exact bytes received
    assert conn.execute("SELECT t_pub_ns FROM frames WHERE stream='raw'").fetchall() == [
        (None,),
        (None,),
    ]
    rows = conn.execute(
        "SELECT seq, id, x, y, z, status FROM fiducials WHERE stream='raw' ORDER BY seq, id"
    ).fetchall()
    assert rows == [
        (0, 1, 1.0, 2.0, 3.0, None),
        (0, 2, None, None, None, None),
        (1, 1, 1.5, 2.5, 3.5, None),
        (1, 2, 4.0, 5.0, 6.0, None),
    ]
    assert recording.arrays(conn) == [("t1", "a1")]
    assert recording.frame_counts(conn, "t1", "a1") == {
        "raw": 2,
        "truth": 0,
        "filtered": 2,
        "alerts": 1,
    }
    data = recording.read_stream(conn, "raw", "t1", "a1")
    assert data.seq.tolist() == [0, 1] and data.ids.tolist() == [1, 2]
    assert data.recv_ns.tolist() == [T0 + 10, T0 + 5_000_020]
    np.testing.assert_array_equal(data.xyz_mm[0, 1], [np.nan] * 3)
    np.testing.assert_array_equal(data.xyz_mm[1, 1], [4.0, 5.0, 6.0])
    calls: list[tuple[int, int]] = []
    recording.read_stream(conn, "raw", "t1", "a1", lambda *a: calls.append(a), progress_every=2)
    assert calls == [(2, 4), (4, 4)]
    filt = recording.read_stream(conn, "filtered", "t1", "a1")
    assert filt.status.tolist() == [["tracking"], ["lost"]]
    assert (filt.t_pub_ns - filt.t_ns).tolist() == [123, 123]
    (row,) = recording.read_alerts(conn, "t1", "a1")
    assert (row.kind, row.fiducial, row.active, row.value, row.seq) == ("missing", 2, True, 2.0, 1)
    conn.close()


def test_bad_messages_are_kept_apart_and_counted(tmp_path: Path) -> None:
    path = tmp_path / "r.db"
    write(
        path,
        [
            ("raw", "kf/raw/t/a", b"not json", 1),
            ("raw", "kf/raw/t/a/extra", raw(0, (1.0, 2.0, 3.0)), 2),  # wrong key depth
            ("filtered", "kf/filtered/t/a", raw(0, (1.0, 2.0, 3.0)), 3),  # wrong type
            ("alerts", "kf/alerts/t/a/x", b"{}", 4),
            ("raw", "kf/raw/t/a", raw(5, (1.0, 2.0, 3.0)), 5),
        ],
    )
    conn = recording.open_for_reading(path)
    assert recording.undecodable_counts(conn) == {"raw": 2, "filtered": 1, "alerts": 1}
    assert conn.execute("SELECT COUNT(*), MIN(seq) FROM frames").fetchone() == (1, 5)
    (payload,) = conn.execute("SELECT payload FROM undecodable WHERE recv_ns=1").fetchone()
    assert bytes(payload) == b"not json"
    conn.close()


def test_duplicate_seq_keeps_the_first_copy_and_reopening_continues_ids(tmp_path: Path) -> None:
    path = tmp_path / "r.db"
    write(path, [("raw", "kf/raw/t/a", raw(3, (1.0, 1.0, 1.0)), 1)])
    write(path, [("raw", "kf/raw/t/a", raw(3, (9.0, 9.0, 9.0)), 2)])  # reopened file
    conn = recording.open_for_reading(path)
    assert conn.execute("SELECT id FROM frames ORDER BY id").fetchall() == [(1,), (2,)]
    data = recording.read_stream(conn, "raw", "t", "a")
    assert data.seq.tolist() == [3]
    np.testing.assert_array_equal(data.xyz_mm[0, 0], [1.0, 1.0, 1.0])
    conn.close()


def test_not_a_recording_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match="no such file"):
        recording.open_for_reading(tmp_path / "missing.db")
    other = tmp_path / "other.db"
    sqlite3.connect(other).close()
    with pytest.raises(RecordingError, match="schema version 0"):
        recording.open_for_reading(other)
    garbage = tmp_path / "garbage.db"
    garbage.write_bytes(b"x" * 4096)
    with pytest.raises(RecordingError, match="not an SQLite database"):
        recording.open_for_reading(garbage)
