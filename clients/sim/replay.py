"""``kf-sim --replay DB``: republish a kf-record recording's raw (and truth) frames.

Rows of ``frames(stream, tracker, array, seq, t_ns, recv_ns, payload)`` are sent in
``t_ns``, then ``seq`` order (ties: raw before truth, then recording order), each
payload byte for byte as it was received, on ``{prefix}/{stream}/{tracker}/{array}``.
The original seq and t_ns travel inside the payload, so a fresh kf-service fed the
replay in ``--lockstep`` reproduces its filtered output (without it, the service may
shed frames that a fast replay makes overtake each other). Pace: the recorded ``t_ns``
differences divided by ``--speed`` (0: as fast as possible). The database is opened
read-only and rows are streamed from the cursor, so memory stays flat on long
recordings.
"""

from __future__ import annotations

import argparse
import sqlite3
import sys
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

from kf_service.bus_flags import settings_from_args
from kf_service.transport import Bus
from kf_service.wire import stream_key

from .lockstep import Lockstep
from .publish import Message, pace
from .tools import publish_tool_payloads


class ReplayError(Exception):
    """The recording is missing, not SQLite, or has no usable ``frames`` table."""


def open_recording(path: Path) -> sqlite3.Connection:
    """``path`` opened read-only, checked to hold a ``frames`` table.

    Raises:
        ReplayError: the file is missing, not a database, or lacks ``frames``.
    """
    if not path.is_file():
        raise ReplayError(f"{path}: no such file")
    try:
        conn = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
        found = conn.execute(
            "SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = 'frames'"
        ).fetchone()
    except sqlite3.DatabaseError as exc:
        raise ReplayError(f"{path}: not a readable SQLite database: {exc}") from exc
    if found is None:
        conn.close()
        raise ReplayError(f"{path}: no 'frames' table (is this a kf-record recording?)")
    return conn


def recorded_keys(conn: sqlite3.Connection, streams: Sequence[str]) -> list[tuple[str, str, str]]:
    """The distinct ``(stream, tracker, array)`` of the rows to replay, sorted."""
    marks = ",".join("?" * len(streams))
    rows = conn.execute(
        f"SELECT DISTINCT stream, tracker, array FROM frames WHERE stream IN ({marks})"
        " ORDER BY stream, tracker, array",
        tuple(streams),
    ).fetchall()
    return [(str(s), str(t), str(a)) for s, t, a in rows]


def recorded_messages(
    conn: sqlite3.Connection,
    streams: Sequence[str],
    channels: dict[tuple[str, str, str], int],
) -> Iterator[Message]:
    """The rows as messages, offset by their ``t_ns`` after the first row's."""
    marks = ",".join("?" * len(streams))
    cursor = conn.execute(
        f"SELECT stream, tracker, array, t_ns, payload FROM frames WHERE stream IN ({marks})"
        " ORDER BY t_ns, seq, stream, rowid",
        tuple(streams),
    )
    first_t_ns: int | None = None
    for stream, tracker, array, t_ns, payload in cursor:
        if first_t_ns is None:
            first_t_ns = int(t_ns)
        channel = channels[(str(stream), str(tracker), str(array))]
        yield Message((int(t_ns) - first_t_ns) / 1e9, channel, bytes(payload))


def recorded_tools(conn: sqlite3.Connection) -> dict[tuple[str, str], bytes]:
    """The last tool definition recorded per (tracker, array) (none in a recording made
    before kf-record kept them, or in a bare ``frames`` table)."""
    try:
        rows = conn.execute("SELECT tracker, array, payload FROM tools ORDER BY recv_ns").fetchall()
    except sqlite3.OperationalError:  # no tools table
        return {}
    return {(str(tracker), str(array)): bytes(payload) for tracker, array, payload in rows}


def run_replay(args: argparse.Namespace, stop: Callable[[], bool]) -> int:
    """Replay ``args.replay``; print what was sent on stderr. Exit 2 for a bad DB."""
    path = Path(args.replay)
    streams = ("raw", "truth") if args.truth else ("raw",)
    try:
        conn = open_recording(path)
    except ReplayError as exc:
        print(f"kf-sim: {exc}", file=sys.stderr)
        return 2
    try:
        keys = recorded_keys(conn, streams)
        if not any(stream == "raw" for stream, _, _ in keys):
            print(f"kf-sim: {path}: the recording holds no raw frames", file=sys.stderr)
            return 2
        channels = {key: i for i, key in enumerate(keys)}
        with Bus(settings_from_args(args)) as bus:
            publishers: dict[int, Callable[[bytes], None]] = {
                i: bus.publisher(stream_key(args.prefix, *key), drop_when_congested=False)
                for key, i in channels.items()
            }
            # The recorded tool definitions first, so that the service gives each array
            # the geometry it had (a stream's geometry fixes its filters from frame one).
            publish_tool_payloads(bus, args.prefix, recorded_tools(conn))
            lockstep = Lockstep(bus, args.prefix) if args.lockstep else None
            if lockstep is not None:
                for (stream, tracker, array), i in channels.items():
                    if stream == "raw":
                        publishers[i] = lockstep.wrap(tracker, array, publishers[i])
            messages = recorded_messages(conn, streams, channels)
            report = pace(messages, publishers, speed=args.speed, should_stop=stop)
    finally:
        conn.close()
    counts = ", ".join(
        f"{stream_key(args.prefix, *key)} {report.sent.get(i, 0)}" for key, i in channels.items()
    )
    pace_text = (
        f"{report.last_offset_s / report.elapsed_s:.3f}× recorded pace"
        if report.elapsed_s > 0
        else "n/a"
    )
    how = "stopped by signal" if report.stopped else "done"
    unanswered = "" if lockstep is None else f"; in lockstep, unanswered {lockstep.unanswered}"
    print(
        f"kf-sim: {how}: replayed {path}: {counts}; {report.last_offset_s:.3f} s of recording"
        f" in {report.elapsed_s:.3f} s ({pace_text}){unanswered}",
        file=sys.stderr,
    )
    return 0
