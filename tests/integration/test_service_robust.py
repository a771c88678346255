"""Issue 5 through the real daemon: occlusion named per fiducial, pose, reconstruction.

The occlusion simulator's streams are published frame by frame over Zenoh on loopback
to a real ``kf-service`` whose YAML lists the array's geometry; the alerts, poses and
published positions are judged against the scenario's own truth, not against the core.
The cases are ones ``benchmarks/robustness.py`` shows are reliably handled (fiducial 4,
whose reconstruction from the other three magnifies their error least), with a fixed
seed, so the same stream reaches the daemon on every run.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import pytest

from kf_clients.sim.scenarios.base import Scenario
from kf_clients.sim.scenarios.occlusion import generate
from kf_service.wire import (
    ALERT_DECODER,
    FILTERED_DECODER,
    Alert,
    FilteredFrame,
    RawFiducial,
    RawFrame,
    encode,
    stream_key,
)

from .conftest import RunningService, send_in_lockstep, wait_until

pytestmark = pytest.mark.integration

PERIOD_NS = 5_000_000
TRACKER, ARRAY = "cam", "tool"
#: Frames of every stream that must reach the listener (the daemon's filtered
#: publisher drops rather than blocks when the link is congested).
MIN_RECEIVED = 0.9


#: These tests judge the filters on every frame, not the service's timeliness: a frame
#: that waited for a loaded machine is filtered rather than shed.
PATIENT = "overload:\n  max_age_ms: 2000\n"


def geometry_yaml(scenario: Scenario, name: str = ARRAY) -> str:
    """A config whose ``arrays:`` entry ``name`` is the scenario's geometry (mm)."""
    rows = [
        f"      {int(fid)}: [{g[0]!r}, {g[1]!r}, {g[2]!r}]"
        for fid, g in zip(scenario.fiducial_ids, scenario.geometry_mm.tolist(), strict=True)
    ]
    return (
        PATIENT + "arrays:\n  - name: " + name + "\n    fiducials:\n" + "\n".join(rows) + "\n"
    )


@dataclass
class Collected:
    """What the daemon published for one stream: filtered frames by seq, alerts in order."""

    filtered: dict[int, FilteredFrame] = field(default_factory=dict)
    alerts: list[tuple[str, Alert]] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def on_filtered(self, _key: str, payload: bytes) -> None:
        frame = FILTERED_DECODER.decode(payload)
        with self.lock:
            self.filtered[frame.seq] = frame

    def on_alert(self, key: str, payload: bytes) -> None:
        alert = ALERT_DECODER.decode(payload)
        with self.lock:
            self.alerts.append((key, alert))

    def edges(self, kind: str) -> list[tuple[str, Alert]]:
        """The ``kind`` alerts (raises and clears, not repeats) in arrival order."""
        with self.lock:
            return [(key, a) for key, a in self.alerts if a.kind == kind and not a.repeat]


def raw_frame(scenario: Scenario, k: int, t0_ns: int) -> bytes:
    """Frame ``k`` of the scenario on the wire; a NaN row is a fiducial not seen."""
    fiducials = []
    for row, fid in enumerate(scenario.fiducial_ids.tolist()):
        z = scenario.raw_mm[k, row]
        xyz = None if np.isnan(z).any() else (float(z[0]), float(z[1]), float(z[2]))
        fiducials.append(RawFiducial(int(fid), xyz))
    return encode(RawFrame(seq=k, t_ns=t0_ns + k * PERIOD_NS, fiducials=fiducials))


def replay(service: RunningService, scenario: Scenario) -> Collected:
    """Publish every frame of ``scenario`` to ``service`` and collect what comes back."""
    collected = Collected()
    bus = service.client()
    try:
        bus.subscribe(f"kf/filtered/{TRACKER}/{ARRAY}", collected.on_filtered)
        bus.subscribe(f"kf/alerts/{TRACKER}/{ARRAY}/**", collected.on_alert)
        bus.subscribe(f"kf/alerts/{TRACKER}/{ARRAY}", collected.on_alert)
        time.sleep(0.3)  # the subscriptions reach the daemon before anything is sent
        put = bus.publisher(stream_key("kf", "raw", TRACKER, ARRAY), drop_when_congested=False)
        n_frames = scenario.raw_mm.shape[0]
        t0_ns = time.time_ns()
        # One at a time (the service sheds a frame that a newer one of its array
        # overtakes): every frame of the scenario is filtered, as a tracker at 200 fps
        # on an idle host would have it.
        frames = [raw_frame(scenario, k, t0_ns) for k in range(n_frames)]
        send_in_lockstep(put, frames, service.handled)
        published = wait_until(
            lambda: service.sample("kf_frames_published_total") >= n_frames, timeout_s=15.0
        )
        assert published, f"the daemon did not publish all {n_frames} frames:\n{service.log()}"
        wait_until(lambda: n_frames - 1 in collected.filtered, timeout_s=2.0)
        time.sleep(0.2)  # the last alerts follow the last frame
    finally:
        bus.close()
    assert len(collected.filtered) >= MIN_RECEIVED * n_frames
    return collected


def row_of(scenario: Scenario, fid: int) -> int:
    return int(np.flatnonzero(scenario.fiducial_ids == fid)[0])


def published_xyz(frame: FilteredFrame, fid: int) -> tuple[str, np.ndarray]:
    """Status and position (mm; NaN if absent) of fiducial ``fid`` in ``frame``."""
    [entry] = [f for f in frame.fiducials if f.id == fid]
    xyz = np.full(3, np.nan) if entry.xyz is None else np.array(entry.xyz)
    return entry.status, xyz


def pose_positions(frame: FilteredFrame, scenario: Scenario) -> np.ndarray:
    """Every fiducial placed by the frame's pose, ``R·g + t`` (N, 3) mm."""
    assert frame.pose is not None
    rotation = np.array(frame.pose.R).reshape(3, 3)
    assert np.linalg.det(rotation) == pytest.approx(1.0, abs=1e-6)
    np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-6)
    placed: np.ndarray = scenario.geometry_mm @ rotation.T + np.array(frame.pose.t)
    return placed


@pytest.mark.parametrize(
    ("covered", "shift_mm", "moving", "seed", "pose_tol_mm"),
    [
        # still array: the pose is as good as the still filter, a few hundredths of a mm
        (4, 1.0, False, 3, 0.3),
        (3, 0.5, False, 2, 0.3),
        # hand-held: the default filter's largest error at a reach onset is ~1 mm
        (4, 1.0, True, 0, 1.0),
    ],
    ids=["still-4-1.0mm", "still-3-0.5mm", "moving-4-1.0mm"],
)
def test_a_covered_fiducial_is_named_reconstructed_and_cleared(
    start_kf_service: Callable[..., RunningService],
    covered: int,
    shift_mm: float,
    moving: bool,
    seed: int,
    pose_tol_mm: float,
) -> None:
    scenario = generate(
        seed=seed,
        duration_s=3.5,
        start_s=1.0,
        cover_s=1.5,
        fiducial=covered,
        shift_mm=shift_mm,
        moving=moving,
    )
    [(label, first, end)] = scenario.events
    assert label == f"occluded:{covered}"
    row = row_of(scenario, covered)
    all_ids = [int(i) for i in scenario.fiducial_ids]
    service = start_kf_service(geometry_yaml(scenario))
    got = replay(service, scenario)

    # occluded: raised for the covered fiducial within 25 frames, cleared within 50
    occluded = got.edges("occluded")
    assert [(key, a.active) for key, a in occluded] == [
        (f"kf/alerts/{TRACKER}/{ARRAY}/{covered}", True),
        (f"kf/alerts/{TRACKER}/{ARRAY}/{covered}", False),
    ], occluded
    raised, cleared = occluded[0][1], occluded[1][1]
    assert first <= raised.seq <= first + 25
    assert end <= cleared.seq <= end + 50
    assert raised.fiducial == covered and raised.severity == "warning"
    assert raised.value is not None and 0.5 * shift_mm < raised.value < 1.5 * shift_mm
    # never another fiducial, never a geometry alarm: the covered one is all there is
    named = {a.fiducial for _, a in got.alerts if a.fiducial is not None}
    assert named == {covered}
    assert {a.kind for _, a in got.alerts} <= {"occluded", "stale"}

    # every frame after the filters settle has a proper pose; the latched fiducial
    # stays out of it, and the pose places the other fiducials where they truly are
    for seq in range(100, scenario.raw_mm.shape[0]):
        frame = got.filtered.get(seq)
        if frame is None:
            continue
        assert frame.pose is not None, seq
        used = frame.pose.fiducials_used
        if raised.seq + 1 <= seq < cleared.seq:
            assert used == [i for i in all_ids if i != covered], (seq, used)
        elif seq < first:
            assert used == all_ids, (seq, used)
        others = [r for r in range(len(all_ids)) if r != row]
        placed = pose_positions(frame, scenario)[others]
        assert np.abs(placed - scenario.truth_mm[seq, others]).max() < pose_tol_mm, seq

    # while latched, the covered fiducial is published reconstructed, close to the truth
    # and far closer than its shifted measurement
    errors, raw_errors = [], []
    for seq in range(raised.seq + 1, min(end, cleared.seq)):
        frame = got.filtered.get(seq)
        if frame is None:
            continue
        status, xyz = published_xyz(frame, covered)
        assert status == "reconstructed", (seq, status)
        errors.append(np.linalg.norm(xyz - scenario.truth_mm[seq, row]))
        raw_errors.append(np.linalg.norm(scenario.raw_mm[seq, row] - scenario.truth_mm[seq, row]))
    assert len(errors) >= MIN_RECEIVED * (min(end, cleared.seq) - raised.seq - 1)
    rms, raw_rms = (
        float(np.sqrt(np.mean(np.square(errors)))),
        float(np.sqrt(np.mean(np.square(raw_errors)))),
    )
    # the target; the benchmark measures 0.03-0.07 still, 0.10 hand-held for these
    assert rms <= 0.15, rms
    assert rms < 0.25 * raw_rms, (rms, raw_rms)
    assert np.mean(np.less(errors, raw_errors)) > 0.95

    # the 4 mm spikes at placement and removal never reach the output
    for seq in (first, end):
        frame = got.filtered.get(seq)
        if frame is not None:
            _, xyz = published_xyz(frame, covered)
            assert np.linalg.norm(xyz - scenario.truth_mm[seq, row]) < 1.0, seq

    assert service.sample("kf_alerts_total", 'kind="occluded"') == 1
    assert service.sample("kf_alerts_total", 'kind="geometry"') == 0


def test_the_occluded_alert_always_carries_the_shift(
    start_kf_service: Callable[..., RunningService],
) -> None:
    # Seed 5: the spike gate holds the covered fiducial's measurement back on the very
    # frame the latch rises, so the shift must come from the measurement itself.
    scenario = generate(seed=5, duration_s=2.0, start_s=1.0, cover_s=0.5, fiducial=4, shift_mm=1.0)
    service = start_kf_service(geometry_yaml(scenario))
    got = replay(service, scenario)
    raised = [a for _, a in got.edges("occluded") if a.active]
    assert len(raised) == 1 and raised[0].fiducial == 4
    assert raised[0].value is not None and 0.5 < raised[0].value < 1.5, raised[0]


def test_a_hidden_fiducial_of_a_moving_array_is_reconstructed_not_lost(
    start_kf_service: Callable[..., RunningService],
) -> None:
    hidden = 4
    scenario = generate(
        seed=1, duration_s=3.0, start_s=1.0, cover_s=1.5, fiducial=hidden, hidden=True, moving=True
    )
    [(label, first, end)] = scenario.events
    assert label == f"missing:{hidden}" and end - first == 300  # 1.5 s, well past lost_after
    row = row_of(scenario, hidden)
    speeds = (
        np.linalg.norm(np.diff(scenario.truth_mm[first:end, row], axis=0), axis=1)
        * scenario.rate_hz
    )
    assert speeds.max() > 20.0  # the array really moves while the fiducial is hidden
    service = start_kf_service(geometry_yaml(scenario))
    got = replay(service, scenario)

    errors = []
    for seq in range(first, end):
        frame = got.filtered.get(seq)
        if frame is None:
            continue
        status, xyz = published_xyz(frame, hidden)
        assert status == "reconstructed", (seq, status)
        assert np.isfinite(xyz).all(), seq
        assert frame.pose is not None, seq
        if seq >= first + 2:  # a fiducial counts as trusted for 2 frames after its last sighting
            assert hidden not in frame.pose.fiducials_used, (seq, frame.pose.fiducials_used)
        errors.append(np.linalg.norm(xyz - scenario.truth_mm[seq, row]))
    assert len(errors) >= MIN_RECEIVED * (end - first)
    rms = float(np.sqrt(np.mean(np.square(errors))))
    # the target for a fiducial missing on a moving array; the benchmark gives
    # ~0.10 mm RMS for fiducial 4, whose reconstruction magnifies the others' error least
    assert rms <= 0.15, rms
    assert max(errors) < 1.0

    missing = [(key, a.seq, a.active) for key, a in got.edges("missing")]
    key = f"kf/alerts/{TRACKER}/{ARRAY}/{hidden}"
    assert missing == [(key, first + 1, True), (key, end, False)]
    # the filter is dropped after lost_after_frames (40) as the protocol says, while the
    # published position stays reconstructed (checked above)
    lost = [(key, a.seq, a.active) for key, a in got.edges("lost")]
    assert lost == [(key, first + 40, True), (key, end, False)]
    named = {a.fiducial for _, a in got.alerts if a.fiducial is not None}
    assert named == {hidden}
    # once seen again it is never lost, and within 50 frames it is back near the truth
    for seq in range(end, min(end + 100, scenario.raw_mm.shape[0])):
        frame = got.filtered.get(seq)
        if frame is None:
            continue
        status, xyz = published_xyz(frame, hidden)
        assert status != "lost" and np.isfinite(xyz).all(), (seq, status)
        error = np.linalg.norm(xyz - scenario.truth_mm[seq, row])
        assert error < (1.0 if seq < end + 50 else 0.5), (seq, error)
    assert not got.edges("occluded") and not got.edges("geometry")
    assert service.sample("kf_alerts_total", 'kind="missing"') == 1
