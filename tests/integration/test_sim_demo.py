"""kf-sim --demo end to end: it starts (or finds) a real kf-service and prints the table."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

from kf_clients.sim.demo import DemoError, StartedService, wait_until_alive
from kf_service.transport import Bus, BusSettings

from ..conftest import free_port
from .conftest import RunningService, command

pytestmark = pytest.mark.integration


def table_rows(stdout: str) -> list[tuple[float, float, float, float]]:
    """``(raw, kf, paper raw, paper kf)`` MSE of every fiducial-axis row of the table."""
    rows = []
    for line in stdout.splitlines():
        if re.match(r"fiducial \d, [XYZ] ", line):
            numbers = [float(x) for x in line.split(",", 1)[1].split()[1:]]
            rows.append((numbers[0], numbers[1], numbers[3], numbers[4]))
    return rows


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_demo_starts_a_service_streams_the_paper_and_stops_it() -> None:
    prefix = f"demo{free_port()}"  # no other service on the machine answers this prefix
    done = subprocess.run(
        [*command("kf-sim"), "--demo", "--duration", "2", "--prefix", prefix],
        capture_output=True,
        text=True,
        timeout=45,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    out = done.stdout
    started = re.search(r"started kf-service \(pid (\d+)\) on tcp/127\.0\.0\.1:\d+", out)
    assert started, out
    assert "metrics at http://127.0.0.1:" in out
    # The service must have every raw frame (kf-sim's publishers block, never drop), and
    # publishes each one or, on a machine too loaded to filter it within its age bound,
    # sheds it; its filtered publisher may also drop an answer when starved of CPU. The
    # table says over how many frames it ran.
    counted = re.search(
        r"the service counted received 400, published (\d+), shed (\d+), rejected 0, seq gaps 0",
        out,
    )
    assert counted, out
    assert int(counted.group(1)) + int(counted.group(2)) == 400
    back = re.search(r"400 frames sent, (\d+) filtered frames back", out)
    assert back, out
    assert int(back.group(1)) >= 360
    used = re.search(r"over (\d+) frames after the 100-frame burn-in", out)
    assert used, out
    assert int(back.group(1)) - 100 <= int(used.group(1)) <= 300
    assert len(re.findall(r"raw RMS 0\.\d+ mm  filtered RMS 0\.\d+ mm", out)) >= 1
    rows = table_rows(out)
    # The demo's own service knows the paper array's geometry: the fused pose's table,
    # then each fiducial's own filter's (FilteredFrame.own).
    assert "the fused pose's positions" in out and "each fiducial's own filter" in out
    assert len(rows) == 24
    for raw, kf, paper_raw, paper_kf in rows:
        assert 1e-2 < raw < 7e-2  # the paper's noise: (0.15, 0.15, 0.21) mm std
        assert kf < raw / 10  # the filter works through the real daemon
        assert (paper_raw, paper_kf) != (raw, kf)
    assert "stopped kf-service (exit 0)" in out
    assert not pid_alive(int(started.group(1)))


def test_demo_uses_a_running_service(start_kf_service: Callable[..., RunningService]) -> None:
    service = start_kf_service()
    done = subprocess.run(
        [*command("kf-sim"), "--demo", "--connect", service.endpoint, "--duration", "1",
         "--speed", "4", "--tracker", "demo"],
        capture_output=True,
        text=True,
        timeout=30,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout + done.stderr
    assert f"using the running kf-service kf/service/{service.instance}" in done.stdout
    assert service.sample("kf_frames_received_total") == 200
    back = re.search(r"200 frames sent, (\d+) filtered frames back", done.stdout)
    assert back, done.stdout
    assert int(back.group(1)) >= 180  # see the test above for why not all 200
    assert len(table_rows(done.stdout)) == 12
    assert service.proc.poll() is None  # the demo leaves a service it did not start alone


def test_a_service_that_dies_at_start_is_reported_with_its_stderr(tmp_path: Path) -> None:
    log_path = tmp_path / "svc.log"
    with log_path.open("wb") as log:
        proc = subprocess.Popen(
            [sys.executable, "-c", "import sys; sys.stderr.write('config: boom'); sys.exit(2)"],
            stderr=log,
        )
    proc.wait(timeout=10)
    service = StartedService(proc, "tcp/127.0.0.1:1", "http://127.0.0.1:1/metrics", "x", log_path)
    with Bus(BusSettings(multicast_scouting=False)) as bus, pytest.raises(DemoError) as exc:
        wait_until_alive(bus, service, "kf")
    assert "exited with 2" in str(exc.value) and "config: boom" in str(exc.value)
