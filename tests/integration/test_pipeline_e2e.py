"""sim → service → recorder → report, all real processes on loopback.

kf-sim publishes the paper's dataset with truth to a real kf-service running the paper's
configuration; kf-record records raw, truth, filtered and alerts; kf-report --json
turns the file into the paper's table, which the test recomputes from the recorded rows.
"""

from __future__ import annotations

import contextlib
import json
import re
import signal
import sqlite3
import subprocess
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import yaml

from kf_service.wire import RawFiducial, RawFrame, encode, stream_key

from ..conftest import REPO, free_port
from .conftest import RunningService, command, wait_until

pytestmark = pytest.mark.integration

#: The paper's filter (see docs/method.md), used if deploy/paper.yaml is not there yet.
PAPER_FILTER = {
    "model": "paper",
    "q": 1e-6,
    "r_mm2": [0.0225, 0.0225, 0.0441],
    "p0_diag": [1.0, 1.0, 1.0],
}
N_FRAMES = 1000


#: Zenoh drops a message that waits more than ``wait_before_drop`` (1 ms by default) for
#: room in a full send queue. On this 2-core machine, shared with other test runs, the
#: daemon's sending thread is sometimes off the CPU that long and a few filtered frames
#: never leave it. This test counts every frame through the recorder, so it lets the
#: daemon wait up to 0.2 s instead; the daemon's own loss figures are benchmarks' business.
ZENOH_PATIENT = (
    "{transport: {link: {tx: {queue: {congestion_control: {drop: {wait_before_drop: 200000}}}}}}}"
)


def paper_yaml(tmp_path: Path) -> str:
    """The filter section of deploy/paper.yaml (the fixture sets endpoints and ports)."""
    path = REPO / "deploy" / "paper.yaml"
    section = yaml.safe_load(path.read_text())["filter"] if path.exists() else PAPER_FILTER
    zenoh_file = tmp_path / "patient.json5"
    zenoh_file.write_text(ZENOH_PATIENT + "\n")
    # Every frame filtered, however loaded the machine (the paper's table needs them all).
    return yaml.safe_dump(
        {
            "filter": section,
            "zenoh": {"config_file": str(zenoh_file)},
            "overload": {"max_age_ms": 2000},
        }
    )


def count(db: Path, sql: str) -> int:
    """One number from the recording while kf-record writes it (0 before the schema exists)."""
    if not db.exists():
        return 0
    conn = sqlite3.connect(db, timeout=5)
    try:
        return int(conn.execute(sql).fetchone()[0])
    except sqlite3.OperationalError:
        return 0
    finally:
        conn.close()


def describe(db: Path) -> str:
    """What the recording holds per stream: seq count, first and last seq (for failures)."""
    conn = sqlite3.connect(db, timeout=5)
    rows = conn.execute(
        "SELECT stream, COUNT(*), MIN(seq), MAX(seq) FROM frames WHERE tracker='sim' "
        "GROUP BY stream"
    ).fetchall()
    conn.close()
    return f"recorded (stream, frames, first seq, last seq): {rows}"


@pytest.mark.parametrize("seed", [7])
def test_paper_run_through_the_real_daemon(
    start_kf_service: Callable[..., RunningService], tmp_path: Path, seed: int
) -> None:
    service = start_kf_service(paper_yaml(tmp_path))
    db = tmp_path / "paper.db"
    log = tmp_path / "kf-record.log"
    # The tracker side connects to the service and to the recorder directly: a peer that
    # hears of a subscriber only second-hand (by gossip through the service) may send
    # its first frame before it knows, and the recorder would miss it.
    recorder_endpoint = f"tcp/127.0.0.1:{free_port()}"
    with log.open("w") as stderr_file:
        recorder = subprocess.Popen(
            [
                *command("kf-record"),
                "--out",
                str(db),
                "--connect",
                service.endpoint,
                "--listen",
                recorder_endpoint,
            ],
            stdout=subprocess.DEVNULL,
            stderr=stderr_file,
        )
    try:
        # Ready when a probe frame from a third session shows up both raw and filtered
        # in the file: the recorder hears the tracker's side and the service's side.
        with service.client() as bus:
            probe = bus.publisher(stream_key("kf", "raw", "probe", "p"), drop_when_congested=False)
            for seq in range(100):
                frame = RawFrame(seq, 1_000_000 + seq, [RawFiducial(1, (0.0, 0.0, 1000.0))])
                probe(encode(frame))
                if wait_until(
                    lambda: count(db, "SELECT COUNT(DISTINCT stream) FROM frames") == 2, 0.1
                ):
                    break
        assert count(db, "SELECT COUNT(DISTINCT stream) FROM frames") == 2, (
            log.read_text() + service.log()
        )

        sim = subprocess.run(
            [*command("kf-sim"), "--scenario", "paper", "--truth", "--seed", str(seed),
             "--speed", "1", "--lockstep", "--connect", service.endpoint,
             "--connect", recorder_endpoint],
            capture_output=True, text=True, timeout=30,
        )  # fmt: skip
        assert sim.returncode == 0, sim.stderr
        sent = re.search(r"frames sent per array: array0 (\d+)", sim.stderr)
        assert sent is not None, sim.stderr
        assert int(sent.group(1)) == N_FRAMES

        in_file = "SELECT COUNT(*) FROM frames WHERE tracker='sim' AND stream='filtered'"
        assert wait_until(lambda: count(db, in_file) == N_FRAMES, 10.0), describe(db)
        # The service raises `stale` 0.1 s after the last frame: let it reach the file.
        stale = "SELECT COUNT(*) FROM alerts WHERE tracker='sim' AND kind='stale'"
        assert wait_until(lambda: count(db, stale) == 1, 2.0), describe(db)
        # The paper's stream has every fiducial in every frame: its only alert is that one.
        only = "SELECT kind, active, seq FROM alerts WHERE tracker='sim'"
        with contextlib.closing(sqlite3.connect(db)) as conn:
            assert conn.execute(only).fetchall() == [("stale", 1, N_FRAMES - 1)]
    finally:
        recorder.send_signal(signal.SIGTERM)
        code = recorder.wait(timeout=10)
    assert code == 0, log.read_text()

    result = subprocess.run(
        [*command("kf-report"), str(db), "--json", "--tracker", "sim"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    (arr,) = json.loads(result.stdout)["arrays"]
    assert arr["frames"]["raw"] == arr["frames"]["truth"] == N_FRAMES, describe(db)
    assert arr["frames"]["filtered"] == N_FRAMES, describe(db)
    assert arr["rejections"]["count"] == 0 and arr["seq_gaps"]["missing"] == 0
    assert arr["latency_us"]["filtered_publish"]["n"] == N_FRAMES
    assert 0 < arr["latency_us"]["filtered_publish"]["p50"] < 50_000  # clocks shared here

    # The paper's table, recomputed from the recorded per-fiducial rows.
    conn = sqlite3.connect(db)
    rows = np.array(
        conn.execute(
            "SELECT t.id, r.x - t.x, r.y - t.y, r.z - t.z, f.x - t.x, f.y - t.y, f.z - t.z "
            "FROM fiducials t "
            "JOIN fiducials r ON r.stream='raw' AND r.tracker=t.tracker AND r.array=t.array "
            "AND r.seq=t.seq AND r.id=t.id "
            "JOIN fiducials f ON f.stream='filtered' AND f.tracker=t.tracker "
            "AND f.array=t.array AND f.seq=t.seq AND f.id=t.id "
            "WHERE t.stream='truth' AND t.tracker='sim' AND t.seq >= 100"
        ).fetchall()
    )
    conn.close()
    table = arr["paper_table"]
    assert table["frames_matched"] == N_FRAMES - 100
    filtered_mse = np.empty((4, 3))
    for i, entry in enumerate(table["fiducials"]):
        mine = rows[rows[:, 0] == entry["id"]]
        assert mine.shape[0] == N_FRAMES - 100
        for a, ax in enumerate("xyz"):
            cell = entry[ax]
            assert cell["raw_mse"] == pytest.approx(np.mean(mine[:, 1 + a] ** 2), rel=1e-9)
            assert cell["filtered_mse"] == pytest.approx(np.mean(mine[:, 4 + a] ** 2), rel=1e-9)
            assert cell["raw_error_var"] == pytest.approx(np.var(mine[:, 1 + a]), rel=1e-9)
            filtered_mse[i, a] = cell["filtered_mse"]
    # The paper's reading (docs/method.md): raw ≈ 2.2e-2 / 4.4e-2 mm², filtered ≈ 4e-4 in
    # x, y and 8e-4 in z. One seed's filtered MSE scatters widely (the error is slow), so
    # the band is generous; it still excludes the literal Q (about 5× larger).
    median_xy = float(np.median(filtered_mse[:, :2]))
    median_z = float(np.median(filtered_mse[:, 2]))
    assert 1.5e-4 < median_xy < 1.0e-3, filtered_mse
    assert 3.0e-4 < median_z < 2.0e-3, filtered_mse
    raw_mse = np.array([[e[ax]["raw_mse"] for ax in "xyz"] for e in table["fiducials"]])
    np.testing.assert_allclose(np.median(raw_mse, axis=0), [0.0225, 0.0225, 0.0441], rtol=0.15)
