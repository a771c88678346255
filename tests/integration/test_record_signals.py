"""kf-record as a real process: every stream recorded, clean stops, and a kill -9 survived."""

from __future__ import annotations

import signal
import sqlite3
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from kf_service.transport import Bus, BusSettings
from kf_service.wire import (
    Alert,
    FilteredFiducial,
    FilteredFrame,
    RawFiducial,
    RawFrame,
    alert_key,
    encode,
    stream_key,
)

from ..conftest import free_port
from .conftest import command, wait_until

pytestmark = pytest.mark.integration

N_FRAMES = 300
N_ALERTS = 10


@dataclass
class Recording:
    """A kf-record subprocess connected to the test's own Zenoh session."""

    proc: subprocess.Popen[str]
    db: Path
    bus: Bus
    stderr_path: Path

    def rows(self, sql: str) -> int:
        """The first column of one row of ``sql``, read while the recorder writes (0 if no db)."""
        if not self.db.exists():
            return 0
        conn = sqlite3.connect(self.db, timeout=5)
        try:
            return int(conn.execute(sql).fetchone()[0])
        except sqlite3.OperationalError:  # the schema is not there yet
            return 0
        finally:
            conn.close()

    def log(self) -> str:
        return self.stderr_path.read_text()


@pytest.fixture
def recording(tmp_path: Path) -> Iterator[Recording]:
    """kf-record --connect to a session the test listens on, subscribed and proven live."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    bus = Bus(BusSettings(listen=(endpoint,), multicast_scouting=False))
    db = tmp_path / "rec.db"
    stderr_path = tmp_path / "kf-record.log"
    with stderr_path.open("w") as stderr_file:
        proc = subprocess.Popen(
            [*command("kf-record"), "--out", str(db), "--connect", endpoint, "--progress-s", "1"],
            stdout=subprocess.DEVNULL,
            stderr=stderr_file,
            text=True,
        )
    rec = Recording(proc, db, bus, stderr_path)
    try:
        # Probe until a frame on another array lands in the file: the subscription has
        # reached our session, so nothing published after this is missed.
        probe = bus.publisher(stream_key("kf", "raw", "probe", "p"), drop_when_congested=False)
        for seq in range(200):
            probe(encode(RawFrame(seq=seq, t_ns=seq + 1, fiducials=[])))
            if wait_until(lambda: rec.rows("SELECT COUNT(*) FROM frames") > 0, 0.05):
                break
        assert rec.rows("SELECT COUNT(*) FROM frames") > 0, rec.log()
        yield rec
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=5)
        bus.close()


def publish_everything(bus: Bus) -> None:
    """N raw, truth and filtered frames of array t/a, and N_ALERTS alerts, without drops."""
    put = {
        s: bus.publisher(stream_key("kf", s, "t", "a"), drop_when_congested=False)
        for s in ("raw", "truth", "filtered")
    }
    put_alert = bus.publisher(alert_key("kf", "t", "a", 2), drop_when_congested=False)
    t0 = time.time_ns()
    for seq in range(N_FRAMES):
        t_ns = t0 + seq * 5_000_000
        raw = RawFrame(seq=seq, t_ns=t_ns, fiducials=[RawFiducial(1, (1.0, 2.0, float(seq)))])
        fid = FilteredFiducial(
            1, (1.0, 2.0, float(seq)), (0.0, 0.0, 0.0), (0.1, 0.1, 0.1), "tracking"
        )
        put["raw"](encode(raw))
        put["truth"](encode(raw))
        put["filtered"](encode(FilteredFrame(seq, t_ns, time.time_ns(), [fid])))
        if seq % (N_FRAMES // N_ALERTS) == 0:
            put_alert(encode(Alert(seq, t_ns, "missing", seq % 2 == 0, fiducial=2)))
        if seq % 50 == 0:
            time.sleep(0.002)  # a tracker's pace is bursty but not unbounded


def assert_all_recorded(db: Path) -> None:
    conn = sqlite3.connect(db)
    assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    counts = dict(
        conn.execute(
            "SELECT stream, COUNT(DISTINCT seq) FROM frames WHERE tracker='t' GROUP BY stream"
        ).fetchall()
    )
    assert counts == {"raw": N_FRAMES, "truth": N_FRAMES, "filtered": N_FRAMES}
    assert conn.execute("SELECT COUNT(*) FROM fiducials WHERE tracker='t'").fetchone()[0] == (
        3 * N_FRAMES
    )
    assert conn.execute("SELECT COUNT(*) FROM alerts").fetchone()[0] == N_ALERTS
    z = [
        r[0]
        for r in conn.execute(
            "SELECT z FROM fiducials WHERE stream='raw' AND tracker='t' ORDER BY seq"
        )
    ]
    assert z == [float(s) for s in range(N_FRAMES)]
    conn.close()


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_a_clean_stop_keeps_everything_and_exits_0(recording: Recording, signum: int) -> None:
    publish_everything(recording.bus)
    expected = 3 * N_FRAMES
    # Everything has reached the recorder once the last frame is in (the publishers keep
    # order per key); the stop must then flush whatever is still queued.
    assert wait_until(
        lambda: recording.rows("SELECT COUNT(*) FROM frames WHERE tracker='t'") >= expected, 10.0
    )
    recording.proc.send_signal(signum)
    assert recording.proc.wait(timeout=10) == 0, recording.log()
    assert_all_recorded(recording.db)
    log = recording.log()
    assert "kf-record: done, raw" in log and "dropped 0" in log
    conn = sqlite3.connect(recording.db)
    meta = dict(conn.execute("SELECT key, value FROM meta").fetchall())
    conn.close()
    assert meta["schema_version"] == "1" and meta["dropped"] == "0" and "stopped_ns" in meta


def test_sigkill_leaves_a_clean_file_with_everything_committed(recording: Recording) -> None:
    publish_everything(recording.bus)
    time.sleep(0.5)  # well past the 100 ms commit interval
    recording.proc.send_signal(signal.SIGKILL)
    recording.proc.wait(timeout=5)
    assert_all_recorded(recording.db)


def test_a_stop_in_mid_stream_loses_nothing_in_the_middle(recording: Recording) -> None:
    publish_everything(recording.bus)
    recording.proc.send_signal(signal.SIGTERM)  # frames may still be queued or in flight
    assert recording.proc.wait(timeout=10) == 0, recording.log()
    conn = sqlite3.connect(recording.db)
    assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    for stream in ("raw", "truth", "filtered"):
        seqs = [
            r[0]
            for r in conn.execute(
                "SELECT seq FROM frames WHERE stream=? AND tracker='t' ORDER BY seq", (stream,)
            )
        ]
        # Whatever arrived before the stop is all there: a prefix of what was sent.
        assert seqs == list(range(len(seqs)))
    conn.close()


def test_the_progress_line_counts_per_stream(recording: Recording) -> None:
    publish_everything(recording.bus)
    wanted = (
        f"truth {N_FRAMES} filtered {N_FRAMES} alerts {N_ALERTS} geometry 0 | queue 0 | dropped 0"
    )
    assert wait_until(lambda: wanted in recording.log(), 5.0), recording.log()
    recording.proc.send_signal(signal.SIGTERM)
    assert recording.proc.wait(timeout=10) == 0
