"""Noise calibration from a real recording: kf-sim (static) → kf-record → kf-report."""

from __future__ import annotations

import json
import signal
import subprocess
from pathlib import Path

import numpy as np
import pytest

from kf_clients.sim.scenarios import PAPER_NOISE_STD_MM

from ..conftest import free_port
from .conftest import command, wait_until

pytestmark = pytest.mark.integration


@pytest.mark.parametrize("seed", [13])
def test_estimate_noise_recovers_the_simulators_noise(tmp_path: Path, seed: int) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    db = tmp_path / "still.db"
    log = tmp_path / "kf-record.log"
    with log.open("w") as stderr_file:
        recorder = subprocess.Popen(
            [
                *command("kf-record"),
                "--out",
                str(db),
                "--listen",
                endpoint,
                "--streams",
                "raw",
                "--progress-s",
                "0.5",
            ],
            stdout=subprocess.DEVNULL,
            stderr=stderr_file,
        )
    try:
        # Subscribed once it says so; kf-sim connecting afterwards knows of it from the start.
        assert wait_until(lambda: "recording raw" in log.read_text(), 10.0), log.read_text()
        sim = subprocess.run(
            [*command("kf-sim"), "--scenario", "static", "--duration", "5", "--seed", str(seed),
             "--speed", "0", "--connect", endpoint],
            capture_output=True, text=True, timeout=30,
        )  # fmt: skip
        assert sim.returncode == 0, sim.stderr
        assert wait_until(lambda: "raw 1000 " in log.read_text(), 10.0), log.read_text()
    finally:
        recorder.send_signal(signal.SIGTERM)
        code = recorder.wait(timeout=10)
    assert code == 0, log.read_text()
    result = subprocess.run(
        [*command("kf-report"), str(db), "--estimate-noise", "--json"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    (noise,) = json.loads(result.stdout)["noise"]
    assert noise["frames"] == 1000 and noise["still"] is True
    np.testing.assert_allclose(noise["std_mm"], PAPER_NOISE_STD_MM, rtol=0.05)
    assert noise["yaml"].startswith("filter:\n  r_mm2: [")
