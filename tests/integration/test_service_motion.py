"""Issue 14 through the real daemon: fast motion with gaps, followed without lag or spikes.

A real ``kf-sim --scenario fast`` (up to 3 m/s and 30 m/s² at 120 fps, every fiducial
missing in a quarter of the frames, gaps up to 2 s, 0.03 mm of noise) feeds a real
``kf-service`` on loopback whose YAML lists the body's geometry; ``--lockstep`` makes
kf-sim wait for each frame's answer, so the service filters every frame (none shed).
The published positions are judged against the scenario's own measurements and truth,
regenerated here from the same seed (``fast.generate`` is deterministic), not against
the core: per band of true speed, within 0.3 mm RMS of the measurements below 50 mm/s
and 1.0 mm above, no frame over 10 mm; a fiducial seen again after a gap is taken
(never rejected) and close to its measurement; the gaps longer than the pipeline's
``lost_after_frames`` raise and clear ``lost``; no ``occluded`` or ``geometry`` alert.
"""

from __future__ import annotations

import subprocess
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import pytest

from kf_clients.sim.scenarios import fast
from kf_clients.sim.scenarios.base import Scenario
from kf_service.wire import ALERT_DECODER, FILTERED_DECODER, Alert, FilteredFrame

from .conftest import RunningService, command, wait_until

pytestmark = pytest.mark.integration

#: The stream: seed 1's first 10 s reach every speed band (142 fiducial-frames above
#: 1.5 m/s) and hold four gaps longer than ``lost_after_frames``.
SEED, RATE_HZ, DURATION_S = 1, 120.0, 10.0
TRACKER, ARRAY = "sim", "array0"
BANDS = ((0.0, 50.0, 0.3), (50.0, 500.0, 1.0), (500.0, 1500.0, 1.0), (1500.0, np.inf, 1.0))
#: Filtered frames the listener must receive (the daemon's publisher drops when the
#: link is congested; kf-sim's lockstep listens to the same frames).
MIN_RECEIVED = 0.9


@dataclass
class Collected:
    """Filtered frames by seq and alerts in arrival order, from the daemon."""

    filtered: dict[int, FilteredFrame] = field(default_factory=dict)
    alerts: list[Alert] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def on_filtered(self, _key: str, payload: bytes) -> None:
        frame = FILTERED_DECODER.decode(payload)
        with self.lock:
            self.filtered[frame.seq] = frame

    def on_alert(self, _key: str, payload: bytes) -> None:
        alert = ALERT_DECODER.decode(payload)
        with self.lock:
            self.alerts.append(alert)


def geometry_yaml(scenario: Scenario) -> str:
    rows = [
        f"      {int(fid)}: [{g[0]!r}, {g[1]!r}, {g[2]!r}]"
        for fid, g in zip(scenario.fiducial_ids, scenario.geometry_mm.tolist(), strict=True)
    ]
    return "arrays:\n  - name: " + ARRAY + "\n    fiducials:\n" + "\n".join(rows) + "\n"


def published(frame: FilteredFrame, n: int) -> tuple[np.ndarray, list[str]]:
    """Positions (N, 3) mm (NaN where none) and statuses of a filtered frame."""
    xyz = np.full((n, 3), np.nan)
    status = ["lost"] * n
    for entry in frame.fiducials:
        row = entry.id - 1
        status[row] = entry.status
        if entry.xyz is not None:
            xyz[row] = entry.xyz
    return xyz, status


def test_a_fast_stream_with_gaps_is_followed_through_the_daemon(
    start_kf_service: Callable[..., RunningService],
) -> None:
    scenario = fast.generate(seed=SEED, duration_s=DURATION_S, rate_hz=RATE_HZ)
    n_frames, n = scenario.n_frames, scenario.raw_mm.shape[1]
    service = start_kf_service(geometry_yaml(scenario))
    collected = Collected()
    with service.client() as bus:
        bus.subscribe(f"kf/filtered/{TRACKER}/{ARRAY}", collected.on_filtered)
        bus.subscribe(f"kf/alerts/{TRACKER}/{ARRAY}", collected.on_alert)
        bus.subscribe(f"kf/alerts/{TRACKER}/{ARRAY}/**", collected.on_alert)
        time.sleep(0.3)  # the subscriptions reach the daemon before anything is sent
        done = subprocess.run(
            [*command("kf-sim"), "--scenario", "fast", "--rate", str(RATE_HZ),
             "--duration", str(DURATION_S), "--seed", str(SEED), "--lockstep",
             "--speed", "0", "--connect", service.endpoint],
            capture_output=True,
            text=True,
            timeout=120,
        )  # fmt: skip
        assert done.returncode == 0, done.stderr
        assert f"frames sent per array: {ARRAY} {n_frames}" in done.stderr, done.stderr
        assert wait_until(lambda: n_frames - 1 in collected.filtered, timeout_s=5.0)
        time.sleep(0.3)  # the last alerts follow the last frame
    with collected.lock:
        frames = dict(collected.filtered)
        alerts = list(collected.alerts)
    assert len(frames) >= MIN_RECEIVED * n_frames, f"{len(frames)} of {n_frames}"

    raw, truth = scenario.raw_mm, scenario.truth_mm
    speed = np.linalg.norm(np.gradient(truth, 1.0 / RATE_HZ, axis=0), axis=2)
    positions = np.full(raw.shape, np.nan)
    statuses: dict[int, list[str]] = {}
    for seq, frame in frames.items():
        positions[seq], statuses[seq] = published(frame, n)
    burn_in = round(0.5 * RATE_HZ)
    got = np.zeros(n_frames, dtype=bool)
    got[list(frames)] = True
    seen = np.isfinite(raw).all(axis=2) & got[:, None]
    seen[:burn_in] = False
    # Every fiducial that was measured is published, and close to its measurement.
    assert np.isfinite(positions[seen]).all()
    from_meas = np.linalg.norm(positions - raw, axis=2)
    assert from_meas[seen].max() < 10.0
    for low, high, target in BANDS:
        band = seen & (speed >= low) & (speed < high)
        assert band.sum() >= 100, (low, high)
        rms = float(np.sqrt((from_meas[band] ** 2).mean()))
        assert rms < target, f"{low}-{high} mm/s: {rms:.3f} mm from the measurements"
    from_truth = np.linalg.norm(positions - truth, axis=2)
    assert float(np.sqrt((from_truth[seen] ** 2).mean())) < 0.3

    # A return is a return: taken on its first frame, near its measurement.
    returns = 0
    for label, _first, end in scenario.events:
        row = int(label.split(":")[1]) - 1
        if end >= n_frames or end not in frames or end < burn_in:
            continue
        returns += 1
        assert statuses[end][row] in ("init", "tracking"), (label, end, statuses[end])
        assert from_meas[end, row] < 2.0, (label, end, from_meas[end, row])
    assert returns >= 20

    kinds = [(a.kind, a.active) for a in alerts if not a.repeat]
    assert ("lost", True) in kinds and ("lost", False) in kinds
    assert not [a for a in alerts if a.kind in ("occluded", "geometry")]
