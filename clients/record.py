"""The ``kf-record`` command: record the bus's streams into an SQLite file.

The Zenoh callback only stamps the arrival time and puts ``(stream, key, payload,
recv_ns)`` on a bounded queue (never blocking: a full queue counts a drop); a writer
thread drains the queue and writes batched transactions, committing at least every
``commit_interval_s``. SIGTERM or SIGINT: stop subscribing, drain, commit, exit 0.
"""

from __future__ import annotations

import argparse
import queue
import signal
import sqlite3
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from types import FrameType

from kf_service.bus_flags import add_bus_arguments, settings_from_args
from kf_service.transport import Bus, BusError
from kf_service.wire import DEFAULT_PREFIX, STREAMS

from .recording import (
    RecordingError,
    RowBuilder,
    Rows,
    open_for_writing,
    set_meta,
    write_rows,
)

#: What kf-record can record: the four streams, and the tool definitions.
RECORDABLE = (*STREAMS, "geometry")
Message = tuple[str, str, bytes, int]
#: Ends the writer after everything queued before it.
_STOP: Message = ("", "", b"", -1)


class Recorder:
    """A bounded queue in front of a writer thread that owns the SQLite connection.

    ``on_message(stream)`` returns the callback to hand to ``Bus.subscribe``. Counters
    are read by the progress line: ``written`` and ``undecodable`` are the writer's own,
    ``dropped`` is bumped by the callbacks under a lock (only on overflow).
    """

    def __init__(
        self,
        conn: sqlite3.Connection,
        prefix: str,
        *,
        queue_size: int = 100_000,
        commit_interval_s: float = 0.05,
        batch_max: int = 5_000,
    ) -> None:
        self.conn = conn
        self.queue: queue.Queue[Message] = queue.Queue(maxsize=queue_size)
        self.commit_interval_s = commit_interval_s
        self.batch_max = batch_max
        self.builder = RowBuilder.for_connection(conn, prefix)
        self.written = dict.fromkeys(RECORDABLE, 0)
        self.undecodable = 0
        self.dropped = dict.fromkeys(RECORDABLE, 0)
        self.commits = 0
        self.error: BaseException | None = None
        self._drop_lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name="kf-record-writer", daemon=True)

    def on_message(self, stream: str) -> Callable[[str, bytes], None]:
        """The subscriber callback of ``stream``: stamp, enqueue, never block."""
        put = self.queue.put_nowait
        clock = time.time_ns

        def callback(key: str, payload: bytes) -> None:
            try:
                put((stream, key, payload, clock()))
            except queue.Full:
                with self._drop_lock:
                    self.dropped[stream] += 1

        return callback

    def start(self) -> None:
        """Start the writer thread."""
        self._thread.start()

    def stop(self, timeout_s: float | None = None) -> None:
        """Write everything queued so far, commit and end the writer thread.

        Call it after the subscriptions are gone, so nothing arrives behind the stop.
        """
        if self._thread.is_alive():
            self.queue.put(_STOP)  # may wait for room: the writer is draining
        self._thread.join(timeout_s)

    @property
    def alive(self) -> bool:
        """Whether the writer thread is still running."""
        return self._thread.is_alive()

    def _run(self) -> None:
        try:
            stopping = False
            while not stopping:
                batch, stopping = self._collect()
                if batch:
                    self._write(batch)
            # A callback already running when the bus closed may have queued behind the
            # stop marker: write that too rather than leave it behind.
            late: list[Message] = []
            while True:
                try:
                    late.append(self.queue.get_nowait())
                except queue.Empty:
                    break
            if late:
                self._write(late)
        except BaseException as exc:  # reported by main(); the recorder cannot go on
            self.error = exc

    def _collect(self) -> tuple[list[Message], bool]:
        """Messages for one transaction: until the commit interval ends or the batch is full."""
        batch: list[Message] = []
        deadline = time.monotonic() + self.commit_interval_s
        while len(batch) < self.batch_max:
            remaining = deadline - time.monotonic()
            try:
                message = (
                    self.queue.get(timeout=remaining) if remaining > 0 else self.queue.get_nowait()
                )
            except queue.Empty:
                break
            if message is _STOP:
                return batch, True
            batch.append(message)
        return batch, False

    def _write(self, batch: list[Message]) -> None:
        rows = self.builder.build(batch)
        try:
            write_rows(self.conn, rows)
        except (sqlite3.InterfaceError, OverflowError, UnicodeError):
            # A message that decoded but cannot be stored (an integer beyond 64 bits, a
            # lone surrogate in a string) spoiled the batch: store the good ones one by
            # one and keep the bad ones as undecodable, as for any other bad input.
            rows = self._write_one_by_one(batch)
        self.commits += 1
        self.undecodable += len(rows.undecodable)
        for row in rows.frames:
            self.written[str(row[0])] += 1
        self.written["alerts"] += len(rows.alerts)
        self.written["geometry"] += len(rows.tools)

    def _write_one_by_one(self, batch: list[Message]) -> Rows:
        written = Rows([], [], [], [], [])
        for message in batch:
            rows = self.builder.build([message])
            try:
                write_rows(self.conn, rows)
            except (sqlite3.InterfaceError, OverflowError, UnicodeError) as exc:
                stream, key, payload, recv_ns = message
                safe_key = key.encode("utf-8", "backslashreplace").decode("utf-8")
                rows = Rows(
                    [], [], [], [(stream, safe_key, recv_ns, f"not storable: {exc}", payload)], []
                )
                write_rows(self.conn, rows)
            written.frames += rows.frames
            written.alerts += rows.alerts
            written.undecodable += rows.undecodable
            written.tools += rows.tools
        return written

    def status_line(self) -> str:
        """``raw 1200 truth 1200 ... | queue 3 | dropped 0 | undecodable 0``."""
        per_stream = " ".join(f"{s} {n}" for s, n in self.written.items())
        return (
            f"{per_stream} | queue {self.queue.qsize()} | dropped {sum(self.dropped.values())}"
            f" | undecodable {self.undecodable}"
        )


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``kf-record``."""
    parser = argparse.ArgumentParser(
        prog="kf-record",
        description="Record kf-service streams (raw, truth, filtered, alerts, geometry) into"
        " SQLite.",
    )
    parser.add_argument("--out", type=Path, required=True, metavar="FILE.db", help="recording")
    parser.add_argument("--prefix", default=DEFAULT_PREFIX, help="key prefix (default kf)")
    parser.add_argument(
        "--streams",
        default=",".join(RECORDABLE),
        help="comma-separated streams to record (default raw,truth,filtered,alerts,geometry)",
    )
    parser.add_argument(
        "--queue-size", type=int, default=100_000, help="messages held before dropping"
    )
    parser.add_argument(
        "--progress-s", type=float, default=5.0, help="seconds between progress lines"
    )
    add_bus_arguments(parser)
    return parser


def _parse_streams(text: str) -> list[str]:
    streams = [s.strip() for s in text.split(",") if s.strip()]
    unknown = [s for s in streams if s not in RECORDABLE]
    if unknown or not streams:
        raise ValueError(f"--streams: choose from {','.join(RECORDABLE)} (got {text!r})")
    return list(dict.fromkeys(streams))


def main(argv: list[str] | None = None) -> int:
    """Record until SIGTERM/SIGINT; 0 on a clean stop, 1 on a write failure, 2 on bad use."""
    args = build_parser().parse_args(argv)
    try:
        streams = _parse_streams(args.streams)
        if args.queue_size < 1 or args.progress_s <= 0:
            raise ValueError("--queue-size must be >= 1 and --progress-s > 0")
        conn = open_for_writing(args.out)
    except (ValueError, RecordingError, sqlite3.Error) as exc:
        print(f"kf-record: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    set_meta(
        conn,
        {"prefix": args.prefix, "streams": ",".join(streams), "started_ns": str(time.time_ns())},
    )
    recorder = Recorder(conn, args.prefix, queue_size=args.queue_size)
    recorder.start()
    try:
        bus = Bus(settings_from_args(args))
    except BusError as exc:
        print(f"kf-record: {exc}", file=sys.stderr)
        recorder.stop()
        conn.close()
        return 2
    for stream in streams:
        bus.subscribe(f"{args.prefix}/{stream}/**", recorder.on_message(stream))
    if "geometry" in streams:  # and the definitions published before we started
        bus.ask(f"{args.prefix}/geometry/**", recorder.on_message("geometry"))
    print(f"kf-record: recording {','.join(streams)} to {args.out}", file=sys.stderr, flush=True)
    next_progress = time.monotonic() + args.progress_s
    while not stop.wait(0.2) and recorder.alive:
        if time.monotonic() >= next_progress:
            next_progress += args.progress_s
            print(f"kf-record: {recorder.status_line()}", file=sys.stderr, flush=True)
    bus.close()  # no callback runs after this, so the stop marker is the queue's last item
    recorder.stop()
    if recorder.error is not None:
        print(f"kf-record: writing failed: {recorder.error!r}", file=sys.stderr)
        conn.close()
        return 1
    set_meta(
        conn,
        {
            "stopped_ns": str(time.time_ns()),
            "dropped": str(sum(recorder.dropped.values())),
            "undecodable": str(recorder.undecodable),
        },
    )
    conn.close()
    print(f"kf-record: done, {recorder.status_line()} -> {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
