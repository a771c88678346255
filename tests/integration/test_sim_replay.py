"""kf-sim --replay: a recording's payloads republished byte for byte, in t_ns order."""

from __future__ import annotations

import contextlib
import random
import sqlite3
import subprocess
from collections.abc import Callable, Iterator
from pathlib import Path

import msgspec
import numpy as np
import pytest

from kf_clients.recording import open_for_writing
from kf_clients.sim.publish import raw_frame
from kf_clients.sim.replay import ReplayError, open_recording
from kf_service.wire import FILTERED_DECODER, RAW_DECODER, FilteredFrame, encode

from .conftest import RunningService, command, wait_until
from .test_sim_cli import Heard, Listener, listening

pytestmark = pytest.mark.integration

T0_NS = 1_765_000_000_000_000_000
#: One row of ``frames``: stream, tracker, array, seq, t_ns, recv_ns, payload.
Row = tuple[str, str, str, int, int, int, bytes]
FRAMES_DDL = (
    "CREATE TABLE frames (stream TEXT, tracker TEXT, array TEXT, seq INTEGER,"
    " t_ns INTEGER, recv_ns INTEGER, payload BLOB)"
)


def recorded_rows(seed: int) -> list[Row]:
    """Two arrays × 40 frames of raw and truth, array1 1 ms after array0, plus filtered."""
    rng = np.random.default_rng(seed)
    rows = []
    for k in range(40):
        for array, offset_ns in (("a0", 0), ("a1", 1_000_000)):
            t_ns = T0_NS + k * 5_000_000 + offset_ns
            xyz = rng.normal(size=(4, 3)) * 100
            if k % 7 == 3:
                xyz[1] = np.nan
            payload = encode(raw_frame(k, t_ns, [1, 2, 3, 4], xyz))
            rows.append(("raw", "trk", array, k, t_ns, t_ns + 300_000, payload))
            truth = encode(raw_frame(k, t_ns, [1, 2, 3, 4], np.round(xyz)))
            rows.append(("truth", "trk", array, k, t_ns, t_ns + 300_000, truth))
            rows.append(("filtered", "trk", array, k, t_ns, t_ns + 400_000, b"{}"))
    return rows


@pytest.fixture
def listener() -> Iterator[Listener]:
    """The test subscriber kf-sim connects to."""
    yield from listening()


def write_db(path: Path, rows: list[Row]) -> None:
    """The bare schema of the brief, rows inserted in shuffled order."""
    shuffled = rows[:]
    random.Random(1).shuffle(shuffled)
    with sqlite3.connect(path) as conn:
        conn.execute(FRAMES_DDL)
        conn.executemany("INSERT INTO frames VALUES (?, ?, ?, ?, ?, ?, ?)", shuffled)
    conn.close()


def expected_order(rows: list[Row], streams: set[str]) -> list[tuple[str, bytes]]:
    """``(key, payload)`` of the rows of ``streams`` in the order a replay sends them."""
    chosen = [r for r in rows if r[0] in streams]
    chosen.sort(key=lambda r: (r[4], r[3], r[0]))
    return [(f"kf/{r[0]}/{r[1]}/{r[2]}", r[6]) for r in chosen]


def replay(listener: Listener, db: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*command("kf-sim"), "--connect", listener.endpoint, "--replay", str(db), *args],
        capture_output=True,
        text=True,
        timeout=30,
    )


@pytest.mark.parametrize("truth", [False, True], ids=["raw-only", "with-truth"])
def test_replay_sends_the_recorded_bytes_in_t_ns_order(
    listener: Listener,
    tmp_path: Path,
    truth: bool,
) -> None:
    rows = recorded_rows(seed=5)
    db = tmp_path / "rec.db"
    write_db(db, rows)
    done = replay(listener, db, "--speed", "0", *(["--truth"] if truth else []))
    assert done.returncode == 0, done.stderr
    expected = expected_order(rows, {"raw", "truth"} if truth else {"raw"})
    wait_until(lambda: listener.heard.count() >= len(expected), timeout_s=2.0)
    assert listener.heard.messages == expected
    assert "kf/raw/trk/a0 40" in done.stderr and "kf/raw/trk/a1 40" in done.stderr


def test_replay_of_a_kf_record_file_at_recorded_pace(listener: Listener, tmp_path: Path) -> None:
    rows = [r for r in recorded_rows(seed=6) if r[0] == "raw"][:20]
    db = tmp_path / "wal.db"
    conn = open_for_writing(db)  # the recorder's own schema, in WAL mode
    conn.executemany(
        "INSERT INTO frames (stream, tracker, array, seq, t_ns, recv_ns, payload)"
        " VALUES (?, ?, ?, ?, ?, ?, ?)",
        rows,
    )
    conn.close()
    done = replay(listener, db, "--speed", "2", "--prefix", "other")
    assert done.returncode == 0, done.stderr
    wait_until(lambda: listener.heard.count() >= 20, timeout_s=2.0)
    assert listener.heard.messages == [(f"other/raw/trk/{r[2]}", r[6]) for r in rows]
    last_offset_s = (rows[-1][4] - rows[0][4]) / 1e9
    assert f"{last_offset_s:.3f} s of recording" in done.stderr


def test_unusable_recordings_exit_2_with_a_clear_message(
    listener: Listener,
    tmp_path: Path,
) -> None:
    other = tmp_path / "other.db"
    with sqlite3.connect(other) as conn:
        conn.execute("CREATE TABLE something (x)")
    conn.close()
    not_db = tmp_path / "notes.txt"
    not_db.write_text("not a database, just text that is long enough to have a header" * 4)
    no_raw = tmp_path / "filtered-only.db"
    write_db(no_raw, [r for r in recorded_rows(seed=1) if r[0] == "filtered"])
    cases = {
        tmp_path / "missing.db": "no such file",
        other: "no 'frames' table",
        not_db: "not a readable SQLite database",
        no_raw: "holds no raw frames",
    }
    for path, message in cases.items():
        done = replay(listener, path)
        assert done.returncode == 2, (path, done.stderr)
        assert message in done.stderr and str(path) in done.stderr
    assert listener.heard.count() == 0


def test_open_recording_is_read_only(tmp_path: Path) -> None:
    db = tmp_path / "rec.db"
    write_db(db, recorded_rows(seed=2)[:3])
    conn = open_recording(db)
    with pytest.raises(sqlite3.OperationalError, match="readonly"):
        conn.execute("DELETE FROM frames")
    conn.close()
    with pytest.raises(ReplayError):
        open_recording(tmp_path / "nope.db")


def _without_publish_time(payload: bytes) -> FilteredFrame:
    """The frame without what differs between two services (publish time, instance)."""
    return msgspec.structs.replace(FILTERED_DECODER.decode(payload), t_pub_ns=0, instance="")


def test_replay_through_a_fresh_service_reproduces_its_filtered_output(
    start_kf_service: Callable[..., RunningService], tmp_path: Path
) -> None:
    # Every frame filtered, however loaded the machine: a frame shed for its age would
    # change the filters' course (the bit-exactness under test), not the contract.
    patient = "overload:\n  max_age_ms: 2000\n"
    first = start_kf_service(patient)
    with contextlib.ExitStack() as stack:
        # kf-sim talks to the service and, directly, to the test's recorder of what a
        # tracker sends: raw frames and the array's tool definition.
        raw = stack.enter_context(contextlib.contextmanager(listening)("kf/*/rec/**"))
        client = stack.enter_context(first.client())
        filtered = Heard()
        client.subscribe("kf/filtered/rec/**", filtered.on_message)
        done = subprocess.run(
            [*command("kf-sim"), "--connect", first.endpoint, "--connect", raw.endpoint,
             "--scenario", "dropout", "--duration", "3", "--speed", "4", "--seed", "4",
             "--tracker", "rec", "--lockstep"],
            capture_output=True, text=True, timeout=30,
        )  # fmt: skip
        assert done.returncode == 0, done.stderr
        sent = int(first.sample("kf_frames_received_total"))
        tools = [(k, p) for k, p in raw.heard.messages if k.startswith("kf/geometry/")]
        raws = [(k, p) for k, p in raw.heard.messages if k.startswith("kf/raw/")]
        assert len(raws) == sent and [k for k, _ in tools] == ["kf/geometry/rec/array0"]
        # In lockstep every frame is answered; the service's publisher may still drop a
        # few answers on a starved machine.
        wait_until(lambda: filtered.count() == sent, timeout_s=5.0)
        assert filtered.count() >= 0.9 * sent
        original = filtered.messages[:]
        rows = [
            ("raw", "rec", "array0", f.seq, f.t_ns, f.t_ns, p)
            for _, p in raws
            for f in [RAW_DECODER.decode(p)]
        ] + [
            ("filtered", "rec", "array0", f.seq, f.t_ns, f.t_pub_ns, p)
            for _, p in original
            for f in [FILTERED_DECODER.decode(p)]
        ]
    db = tmp_path / "recorded.db"
    write_db(db, rows)
    with contextlib.closing(sqlite3.connect(db)) as conn, conn:  # as kf-record keeps them
        conn.execute("CREATE TABLE tools (tracker, array, recv_ns, payload)")
        conn.executemany(
            "INSERT INTO tools VALUES ('rec', 'array0', ?, ?)",
            [(i, p) for i, (_, p) in enumerate(tools)],
        )

    second = start_kf_service(patient)
    with second.client() as client:
        heard = Heard()
        client.subscribe("kf/filtered/rec/**", heard.on_message)
        done = subprocess.run(
            [*command("kf-sim"), "--connect", second.endpoint, "--replay", str(db),
             "--speed", "0", "--lockstep"],
            capture_output=True, text=True, timeout=30,
        )  # fmt: skip
        assert done.returncode == 0, done.stderr
        assert wait_until(lambda: second.sample("kf_frames_received_total") == sent, 5.0)
        wait_until(lambda: heard.count() == len(original), timeout_s=5.0)
        replayed = heard.messages[:]
    assert {key for key, _ in replayed} == {"kf/filtered/rec/array0"}
    before = {f.seq: f for f in (_without_publish_time(p) for _, p in original)}
    after = {f.seq: f for f in (_without_publish_time(p) for _, p in replayed)}
    common = sorted(before.keys() & after.keys())
    assert len(common) >= 0.9 * sent
    differing = [
        (seq, name, getattr(before[seq], name), getattr(after[seq], name))
        for seq in common
        for name in FilteredFrame.__struct_fields__
        if getattr(before[seq], name) != getattr(after[seq], name)
    ]
    assert differing == [], f"(seq, field, recorded, replayed), first: {differing[:3]}"
    # The replay gave the array its recorded geometry: the pose is there again.
    assert all(after[seq].pose is not None for seq in common[-10:])
    # The stream did exercise gaps and missing fiducials, not just the easy case.
    assert max(before) + 1 > sent
    # (with the geometry, a fiducial not seen is reconstructed from the others)
    statuses = {f.status for frame in before.values() for f in frame.fiducials}
    assert statuses & {"coasting", "reconstructed"}
