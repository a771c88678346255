"""kf-sim as a real process publishing to a test subscriber over Zenoh on loopback."""

from __future__ import annotations

import itertools
import re
import signal
import subprocess
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np
import pytest

from kf_clients.sim.scenarios import dropout, paper
from kf_service.transport import Bus, BusSettings
from kf_service.wire import RAW_DECODER, RawFrame

from ..conftest import free_port
from .conftest import command, wait_until

pytestmark = pytest.mark.integration

TIMEOUT_S = 30.0


@dataclass
class Heard:
    """Everything a test subscriber received, in arrival order."""

    messages: list[tuple[str, bytes]] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def on_message(self, key: str, payload: bytes) -> None:
        with self.lock:
            self.messages.append((key, payload))

    def frames(self, key: str) -> list[RawFrame]:
        with self.lock:
            return [RAW_DECODER.decode(p) for k, p in self.messages if k == key]

    def count(self) -> int:
        with self.lock:
            return len(self.messages)


@dataclass
class Listener:
    endpoint: str
    heard: Heard


def listening(key_expr: str = "**") -> Iterator[Listener]:
    """A Zenoh peer listening on a free loopback port, subscribed to ``key_expr``."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    heard = Heard()
    with Bus(BusSettings(listen=(endpoint,), multicast_scouting=False)) as bus:
        bus.subscribe(key_expr, heard.on_message)
        yield Listener(endpoint, heard)


@pytest.fixture
def listener() -> Iterator[Listener]:
    """The test subscriber kf-sim connects to."""
    yield from listening()


def run_sim(listener: Listener, *args: str) -> subprocess.CompletedProcess[str]:
    """Run kf-sim connected to ``listener`` to completion."""
    return subprocess.run(
        [*command("kf-sim"), "--connect", listener.endpoint, *args],
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
    )


def settle(heard: Heard, expected: int) -> None:
    """Wait (≤ 2 s) for the last messages in flight after kf-sim exited."""
    wait_until(lambda: heard.count() >= expected, timeout_s=2.0)


def test_paper_with_truth_arrives_complete_in_order_and_exact(listener: Listener) -> None:
    done = run_sim(listener, "--duration", "1", "--truth", "--seed", "3", "--speed", "2")
    assert done.returncode == 0, done.stderr
    settle(listener.heard, 400)
    raw = listener.heard.frames("kf/raw/sim/array0")
    truth = listener.heard.frames("kf/truth/sim/array0")
    assert [f.seq for f in raw] == list(range(200))
    assert [f.seq for f in truth] == list(range(200))
    t_ns = np.array([f.t_ns for f in raw])
    assert (np.diff(t_ns) == 5_000_000).all()  # exactly 1e9 / rate, integers
    assert [f.t_ns for f in truth] == t_ns.tolist()
    assert abs(t_ns[0] - time.time_ns()) < 60e9  # on the wall clock
    expected = paper.generate(seed=3, n_frames=200)
    got_raw = np.array([[f.xyz for f in frame.fiducials] for frame in raw])
    got_truth = np.array([[f.xyz for f in frame.fiducials] for frame in truth])
    assert got_raw.tobytes() == expected.raw_mm.tobytes()  # floats survive JSON exactly
    assert got_truth.tobytes() == expected.truth_mm.tobytes()
    assert "frames sent per array: array0 200 (and as many truth frames)" in done.stderr
    assert "frames/s (requested 400.00)" in done.stderr


def test_many_arrays_of_dropout_as_fast_as_possible(listener: Listener) -> None:
    done = run_sim(
        listener, "--scenario", "dropout", "--arrays", "3", "--duration", "4", "--speed", "0",
        "--seed", "9", "--tracker", "bench", "--prefix", "lab/kf",
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    scenarios = [dropout.generate(seed=9 + i, duration_s=4.0) for i in range(3)]
    settle(listener.heard, sum(int(s.frame_sent.sum()) for s in scenarios))
    for i, scenario in enumerate(scenarios):
        frames = listener.heard.frames(f"lab/kf/raw/bench/array{i}")
        # Whole-frame gaps are seq gaps; every frame sent arrived, in order.
        assert [f.seq for f in frames] == np.flatnonzero(scenario.frame_sent).tolist()
        assert all(f.t_ns - frames[0].t_ns == 5_000_000 * f.seq for f in frames)
        nulls = np.array([[p.xyz is None for p in f.fiducials] for f in frames])
        seen = np.isnan(scenario.raw_mm[[f.seq for f in frames]]).any(axis=2)
        assert np.array_equal(nulls, seen)
        assert f"array{i} {int(scenario.frame_sent.sum())}" in done.stderr
    assert not any(k.startswith("lab/kf/truth") for k, _ in listener.heard.messages)


def test_noise_override_and_rate_reach_the_wire(listener: Listener) -> None:
    done = run_sim(
        listener, "--scenario", "static", "--duration", "2", "--rate", "500", "--speed", "0",
        "--noise-mm", "0.5", "0.05", "0.3", "--truth",
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    settle(listener.heard, 2000)
    raw = listener.heard.frames("kf/raw/sim/array0")
    truth = listener.heard.frames("kf/truth/sim/array0")
    assert len(raw) == len(truth) == 1000
    assert {b.t_ns - a.t_ns for a, b in itertools.pairwise(raw)} == {2_000_000}
    error = np.array([[f.xyz for f in r.fiducials] for r in raw]) - np.array(
        [[f.xyz for f in t.fiducials] for t in truth]
    )
    np.testing.assert_allclose(error.reshape(-1, 3).std(axis=0), (0.5, 0.05, 0.3), rtol=0.06)


def test_sigterm_stops_cleanly_with_the_summary(listener: Listener) -> None:
    proc = subprocess.Popen(
        [*command("kf-sim"), "--connect", listener.endpoint, "--scenario", "static"],
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert wait_until(lambda: listener.heard.count() >= 100, timeout_s=10.0)
        proc.send_signal(signal.SIGTERM)
        _, stderr = proc.communicate(timeout=5.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0
    assert "kf-sim: stopped by signal" in stderr
    found = re.search(r"frames sent per array: array0 (\d+)", stderr)
    assert found, stderr
    sent = int(found.group(1))
    settle(listener.heard, sent)
    frames = listener.heard.frames("kf/raw/sim/array0")
    assert [f.seq for f in frames] == list(range(sent))
