"""The recording format: one SQLite file per recording, its schema and how to read it.

``kf-record`` writes it, ``kf-report`` and ``kf-sim --replay`` read it; the schema is
described for people (and plain SQL) in ``docs/recording.md``. Tables:

- ``frames``: one row per raw, truth or filtered message, with the exact bytes received
  in ``payload``. ``t_pub_ns`` is the filtered frame's publish time (NULL for raw and
  truth); ``id`` numbers the rows in the order they were written.
- ``fiducials``: one row per fiducial per frame (``frame`` = ``frames.id``); NULL x/y/z
  when not seen (raw/truth) or lost (filtered); ``status`` is NULL for raw and truth.
- ``alerts``: one row per alert message.
- ``tools``: the tool definitions heard (``{prefix}/geometry/...``): tracker, array,
  receive time and the exact bytes, so that a replay gives a service the same geometry.
- ``undecodable``: messages that arrived but were not contract messages (key and bytes
  kept, with the decoder's reason), so nothing that arrived is lost and ``frames``
  holds only rows a replay can trust.
- ``meta``: key/value facts about the recording (schema version, prefix, start/stop
  times, counts); the schema version is also in ``PRAGMA user_version``.
"""

from __future__ import annotations

import re
import sqlite3
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import msgspec
import numpy as np
from numpy.typing import NDArray

from kf_service.wire import (
    ALERT_DECODER,
    FILTERED_DECODER,
    RAW_DECODER,
    TOOL_DECODER,
    KeyExpressionError,
    parse_stream_key,
)

SCHEMA_VERSION = 1
#: Streams stored in ``frames`` (alerts have their own table).
FRAME_STREAMS = ("raw", "truth", "filtered")

SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT);
CREATE TABLE IF NOT EXISTS frames (
    stream TEXT NOT NULL, tracker TEXT NOT NULL, array TEXT NOT NULL,
    seq INTEGER NOT NULL, t_ns INTEGER NOT NULL, recv_ns INTEGER NOT NULL,
    payload BLOB NOT NULL, t_pub_ns INTEGER, id INTEGER PRIMARY KEY
);
CREATE TABLE IF NOT EXISTS fiducials (
    stream TEXT NOT NULL, tracker TEXT NOT NULL, array TEXT NOT NULL,
    seq INTEGER NOT NULL, id INTEGER NOT NULL, x REAL, y REAL, z REAL, status TEXT,
    frame INTEGER NOT NULL REFERENCES frames (id)
);
CREATE TABLE IF NOT EXISTS alerts (
    tracker TEXT NOT NULL, array TEXT NOT NULL, fiducial INTEGER, seq INTEGER NOT NULL,
    t_ns INTEGER NOT NULL, kind TEXT NOT NULL, active INTEGER NOT NULL, severity TEXT,
    value REAL, message TEXT, recv_ns INTEGER NOT NULL
);
CREATE TABLE IF NOT EXISTS tools (
    tracker TEXT NOT NULL, array TEXT NOT NULL, recv_ns INTEGER NOT NULL,
    payload BLOB NOT NULL
);
CREATE TABLE IF NOT EXISTS undecodable (
    stream TEXT NOT NULL, key TEXT NOT NULL, recv_ns INTEGER NOT NULL, error TEXT,
    payload BLOB NOT NULL
);
CREATE INDEX IF NOT EXISTS frames_by_array ON frames (stream, tracker, array, seq);
CREATE INDEX IF NOT EXISTS fiducials_by_array ON fiducials (stream, tracker, array, seq);
CREATE INDEX IF NOT EXISTS fiducials_by_frame ON fiducials (frame);
CREATE INDEX IF NOT EXISTS alerts_by_array ON alerts (tracker, array, seq);
"""


class RecordingError(RuntimeError):
    """The file is not a recording this code can read."""


def open_for_writing(path: Path) -> sqlite3.Connection:
    """Create (or reopen) a recording in WAL mode with the current schema.

    WAL with ``synchronous=NORMAL`` keeps every committed transaction across a killed
    process (only a power cut can lose the last few), and lets a reader (a report on a
    live recording) run beside the writer.
    """
    conn = sqlite3.connect(path, check_same_thread=False, isolation_level=None)
    conn.execute("PRAGMA journal_mode=WAL")
    conn.execute("PRAGMA synchronous=NORMAL")
    version = conn.execute("PRAGMA user_version").fetchone()[0]
    if version not in (0, SCHEMA_VERSION):
        conn.close()
        raise RecordingError(f"{path}: schema version {version}, this kf-record writes 1")
    conn.executescript(SCHEMA)
    conn.execute(f"PRAGMA user_version={SCHEMA_VERSION}")
    set_meta(conn, {"schema_version": str(SCHEMA_VERSION)})
    return conn


def open_for_reading(path: Path) -> sqlite3.Connection:
    """Open an existing recording; raises RecordingError if it is not one."""
    if not path.is_file():
        raise RecordingError(f"{path}: no such file")
    conn = sqlite3.connect(path)
    try:
        version = conn.execute("PRAGMA user_version").fetchone()[0]
    except sqlite3.DatabaseError as exc:
        conn.close()
        raise RecordingError(f"{path}: not an SQLite database ({exc})") from exc
    if version != SCHEMA_VERSION:
        conn.close()
        raise RecordingError(f"{path}: schema version {version}, expected {SCHEMA_VERSION}")
    return conn


def set_meta(conn: sqlite3.Connection, values: dict[str, str]) -> None:
    """Insert or replace ``meta`` rows."""
    conn.executemany("INSERT OR REPLACE INTO meta VALUES (?, ?)", values.items())


def meta(conn: sqlite3.Connection) -> dict[str, str]:
    """All ``meta`` rows as a dict."""
    return dict(conn.execute("SELECT key, value FROM meta"))


# -- writing -----------------------------------------------------------------------------


@dataclass
class Rows:
    """Rows of one batch, ready for ``executemany`` (in the tables' column order)."""

    frames: list[tuple[object, ...]]
    fiducials: list[tuple[object, ...]]
    alerts: list[tuple[object, ...]]
    undecodable: list[tuple[object, ...]]
    tools: list[tuple[object, ...]]


def _alert_key(prefix: str, key: str) -> tuple[str, str, int | None]:
    """``(tracker, array, fiducial)`` of ``{prefix}/alerts/{tracker}/{array}[/{fiducial}]``."""
    head = f"{prefix}/alerts/"
    parts = key[len(head) :].split("/") if key.startswith(head) else []
    if len(parts) == 2 and all(parts):
        return parts[0], parts[1], None
    if len(parts) == 3 and all(parts) and re.fullmatch(r"-?[0-9]+", parts[2]):
        return parts[0], parts[1], int(parts[2])
    raise KeyExpressionError(f"key {key!r} is not {head}{{tracker}}/{{array}}[/{{fiducial}}]")


class RowBuilder:
    """Turns received ``(stream, key, payload, recv_ns)`` into table rows.

    It numbers frames itself (``frames.id``), continuing after the highest id already
    in the file, so a frame and its fiducial rows go in with one ``executemany`` each.
    """

    def __init__(self, prefix: str, next_frame_id: int) -> None:
        self.prefix = prefix
        self.next_frame_id = next_frame_id

    @classmethod
    def for_connection(cls, conn: sqlite3.Connection, prefix: str) -> RowBuilder:
        """A builder continuing the frame numbering of an open recording."""
        last = conn.execute("SELECT MAX(id) FROM frames").fetchone()[0]
        return cls(prefix, 1 if last is None else int(last) + 1)

    def build(self, messages: Sequence[tuple[str, str, bytes, int]]) -> Rows:
        """The rows of ``messages``; a message that does not decode goes to ``undecodable``."""
        rows = Rows([], [], [], [], [])
        for stream, key, payload, recv_ns in messages:
            try:
                self._add(rows, stream, key, payload, recv_ns)
            except (msgspec.DecodeError, KeyExpressionError) as exc:
                rows.undecodable.append((stream, key, recv_ns, str(exc), payload))
        return rows

    def _add(self, rows: Rows, stream: str, key: str, payload: bytes, recv_ns: int) -> None:
        if stream == "geometry":
            tracker, array = parse_stream_key(self.prefix, stream, key)
            TOOL_DECODER.decode(payload)  # a contract message, or undecodable
            rows.tools.append((tracker, array, recv_ns, payload))
            return
        if stream == "alerts":
            tracker, array, key_fiducial = _alert_key(self.prefix, key)
            alert = ALERT_DECODER.decode(payload)
            fiducial = alert.fiducial if alert.fiducial is not None else key_fiducial
            rows.alerts.append(
                (
                    tracker,
                    array,
                    fiducial,
                    alert.seq,
                    alert.t_ns,
                    alert.kind,
                    int(alert.active),
                    alert.severity,
                    alert.value,
                    alert.message,
                    recv_ns,
                )
            )
            return
        tracker, array = parse_stream_key(self.prefix, stream, key)
        frame_id = self.next_frame_id
        head = (stream, tracker, array)
        frame: tuple[int, int, int, bytes, int | None]
        if stream == "filtered":
            filtered = FILTERED_DECODER.decode(payload)
            for f in filtered.fiducials:
                x, y, z = f.xyz if f.xyz is not None else (None, None, None)
                rows.fiducials.append((*head, filtered.seq, f.id, x, y, z, f.status, frame_id))
            frame = (filtered.seq, filtered.t_ns, recv_ns, payload, filtered.t_pub_ns)
        else:
            raw = RAW_DECODER.decode(payload)
            for r in raw.fiducials:
                x, y, z = r.xyz if r.xyz is not None else (None, None, None)
                rows.fiducials.append((*head, raw.seq, r.id, x, y, z, None, frame_id))
            frame = (raw.seq, raw.t_ns, recv_ns, payload, None)
        rows.frames.append((*head, *frame, frame_id))
        self.next_frame_id += 1


def write_rows(conn: sqlite3.Connection, rows: Rows) -> None:
    """Insert ``rows`` in one transaction."""
    with conn:  # a transaction; commits on success, rolls back on error
        conn.execute("BEGIN")
        conn.executemany("INSERT INTO frames VALUES (?,?,?,?,?,?,?,?,?)", rows.frames)
        conn.executemany("INSERT INTO fiducials VALUES (?,?,?,?,?,?,?,?,?,?)", rows.fiducials)
        conn.executemany("INSERT INTO alerts VALUES (?,?,?,?,?,?,?,?,?,?,?)", rows.alerts)
        conn.executemany("INSERT INTO undecodable VALUES (?,?,?,?,?)", rows.undecodable)
        conn.executemany("INSERT INTO tools VALUES (?,?,?,?)", rows.tools)


# -- reading -----------------------------------------------------------------------------

#: ``progress(rows_read, rows_total)``
Progress = Callable[[int, int], None]


@dataclass(frozen=True)
class StreamData:
    """One array's stream as arrays, in seq order (duplicate seqs keep the first).

    Attributes:
        seq, t_ns, recv_ns: shape (T,), int64; ``t_pub_ns`` too, -1 where NULL.
        ids: fiducial ids, shape (N,), sorted.
        xyz_mm: positions, shape (T, N, 3), mm; NaN where not seen, lost or absent.
        status: per-fiducial status, shape (T, N), str ('' for raw/truth or absent).
    """

    seq: NDArray[np.int64]
    t_ns: NDArray[np.int64]
    recv_ns: NDArray[np.int64]
    t_pub_ns: NDArray[np.int64]
    ids: NDArray[np.int64]
    xyz_mm: NDArray[np.float64]
    status: NDArray[np.str_]

    @property
    def n_frames(self) -> int:
        """Frames in the stream (distinct seqs)."""
        return int(self.seq.shape[0])


def arrays(conn: sqlite3.Connection) -> list[tuple[str, str]]:
    """Every (tracker, array) that has frames or alerts, sorted."""
    rows = conn.execute(
        "SELECT DISTINCT tracker, array FROM frames "
        "UNION SELECT DISTINCT tracker, array FROM alerts"
    ).fetchall()
    return sorted((str(t), str(a)) for t, a in rows)


def frame_counts(conn: sqlite3.Connection, tracker: str, array: str) -> dict[str, int]:
    """Messages per stream (raw, truth, filtered, alerts) of one array, duplicates included."""
    counts = dict.fromkeys((*FRAME_STREAMS, "alerts"), 0)
    for stream, n in conn.execute(
        "SELECT stream, COUNT(*) FROM frames WHERE tracker=? AND array=? GROUP BY stream",
        (tracker, array),
    ):
        counts[str(stream)] = int(n)
    counts["alerts"] = int(
        conn.execute(
            "SELECT COUNT(*) FROM alerts WHERE tracker=? AND array=?", (tracker, array)
        ).fetchone()[0]
    )
    return counts


def read_stream(
    conn: sqlite3.Connection,
    stream: str,
    tracker: str,
    array: str,
    progress: Progress | None = None,
    progress_every: int = 100_000,
) -> StreamData:
    """One array's ``stream`` as a StreamData; ``progress(read, total)`` every so many rows."""
    frames = conn.execute(
        "SELECT id, seq, t_ns, recv_ns, COALESCE(t_pub_ns, -1) FROM frames "
        "WHERE stream=? AND tracker=? AND array=? ORDER BY seq, id",
        (stream, tracker, array),
    ).fetchall()
    table = np.array(frames, dtype=np.int64).reshape(-1, 5)
    # Keep the first copy of a repeated seq: it is what a subscriber would have used.
    _, first = np.unique(table[:, 1], return_index=True)
    table = table[first]
    row_of_frame = {int(frame_id): i for i, frame_id in enumerate(table[:, 0])}
    ids = np.array(
        [
            row[0]
            for row in conn.execute(
                "SELECT DISTINCT id FROM fiducials WHERE stream=? AND tracker=? AND array=? "
                "ORDER BY id",
                (stream, tracker, array),
            )
        ],
        dtype=np.int64,
    )
    col_of_id = {int(i): c for c, i in enumerate(ids)}
    xyz = np.full((table.shape[0], ids.shape[0], 3), np.nan)
    status = np.full((table.shape[0], ids.shape[0]), "", dtype="<U13")
    where = (stream, tracker, array)
    total = 0
    if progress is not None:
        total = conn.execute(
            "SELECT COUNT(*) FROM fiducials WHERE stream=? AND tracker=? AND array=?", where
        ).fetchone()[0]
    cursor = conn.execute(
        "SELECT frame, id, x, y, z, status FROM fiducials WHERE stream=? AND tracker=? AND array=?",
        where,
    )
    n_read = 0
    for frame_id, fid, x, y, z, st in cursor:
        n_read += 1
        if progress is not None and n_read % progress_every == 0:
            progress(n_read, total)
        row = row_of_frame.get(frame_id)
        if row is None:
            continue  # a repeated seq's later copy
        col = col_of_id[fid]
        if x is not None:
            xyz[row, col] = (x, y, z)
        status[row, col] = st or ""
    return StreamData(
        seq=table[:, 1],
        t_ns=table[:, 2],
        recv_ns=table[:, 3],
        t_pub_ns=table[:, 4],
        ids=ids,
        xyz_mm=xyz,
        status=status,
    )


@dataclass(frozen=True)
class AlertRow:
    """One recorded alert message."""

    fiducial: int | None
    seq: int
    t_ns: int
    kind: str
    active: bool
    severity: str
    value: float | None
    message: str
    recv_ns: int


def read_alerts(conn: sqlite3.Connection, tracker: str, array: str) -> list[AlertRow]:
    """One array's alerts in the order they were received."""
    rows = conn.execute(
        "SELECT fiducial, seq, t_ns, kind, active, severity, value, message, recv_ns "
        "FROM alerts WHERE tracker=? AND array=? ORDER BY recv_ns, rowid",
        (tracker, array),
    )
    return [
        AlertRow(f, int(s), int(t), str(k), bool(a), str(sev), v, str(m or ""), int(r))
        for f, s, t, k, a, sev, v, m, r in rows
    ]


def undecodable_counts(conn: sqlite3.Connection) -> dict[str, int]:
    """Messages per stream that did not decode."""
    rows = conn.execute("SELECT stream, COUNT(*) FROM undecodable GROUP BY stream")
    return {str(s): int(n) for s, n in rows}
