"""The real kf-service over real Zenoh on loopback, scraped over real HTTP."""

from __future__ import annotations

import subprocess
import threading
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path

import numpy as np

from kf_service.assembly import build_tracker
from kf_service.config import ServiceConfig
from kf_service.wire import (
    ALERT_DECODER,
    FILTERED_DECODER,
    STATE_DECODER,
    Alert,
    FilteredFrame,
    RawFiducial,
    RawFrame,
    encode,
    stream_key,
)

from .conftest import RunningService, command, send_in_lockstep, wait_until

PERIOD_NS = 5_000_000


class Listener:
    """Collects the filtered frames and alerts a service publishes."""

    def __init__(self, service: RunningService) -> None:
        self.bus = service.client()
        self.filtered: list[FilteredFrame] = []
        self.alerts: list[tuple[str, Alert]] = []
        self.lock = threading.Lock()
        self.bus.subscribe("kf/filtered/**", self._on_filtered)
        self.bus.subscribe("kf/alerts/**", self._on_alert)
        time.sleep(0.3)  # subscriptions reach the daemon before anything is sent

    def _on_filtered(self, _key: str, payload: bytes) -> None:
        with self.lock:
            self.filtered.append(FILTERED_DECODER.decode(payload))

    def _on_alert(self, key: str, payload: bytes) -> None:
        with self.lock:
            self.alerts.append((key, ALERT_DECODER.decode(payload)))

    def edges(self) -> list[tuple[str, Alert]]:
        """The alerts heard that are edges (not repetitions of an active alert)."""
        with self.lock:
            return [(key, a) for key, a in self.alerts if not a.repeat]

    def close(self) -> None:
        self.bus.close()


def raw(seq: int, t0: int, points: dict[int, tuple[float, float, float] | None]) -> bytes:
    fids = [RawFiducial(i, xyz) for i, xyz in points.items()]
    return encode(RawFrame(seq=seq, t_ns=t0 + seq * PERIOD_NS, fiducials=fids))


def test_filtered_output_equals_the_core(kf_service: RunningService) -> None:
    listener = Listener(kf_service)
    rng = np.random.default_rng(11)
    truth = np.array([[0.0, 0.0, 1000.0], [40.0, 10.0, 1010.0], [-30.0, 25.0, 990.0]])
    zs = truth + rng.normal(scale=0.15, size=(200, 3, 3))
    put = listener.bus.publisher(stream_key("kf", "raw", "cam", "tibia"), drop_when_congested=False)
    t0 = time.time_ns()
    frames = [raw(k, t0, {i + 1: tuple(zs[k, i].tolist()) for i in range(3)}) for k in range(200)]
    send_in_lockstep(put, frames, lambda: len(listener.filtered))
    reference = build_tracker(ServiceConfig(), "tibia", [1, 2, 3])
    for k, out in enumerate(listener.filtered):
        assert out.seq == k and out.t_ns == t0 + k * PERIOD_NS and out.t_pub_ns > 0
        expected = reference.step(zs[k], 1.0 if k == 0 else PERIOD_NS * 1e-9).position_mm
        got = np.array([f.xyz for f in out.fiducials])
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-9)
    assert kf_service.sample("kf_frames_received_total") == 200
    assert kf_service.sample("kf_frames_published_total") == 200
    assert kf_service.sample("kf_processing_seconds_count") == 200
    listener.close()


def test_each_rejection_reason_is_counted(kf_service: RunningService) -> None:
    listener = Listener(kf_service)
    t0 = time.time_ns()
    one = {1: (1.0, 2.0, 3.0)}
    good = stream_key("kf", "raw", "cam", "femur")
    sends = [
        (good, raw(0, t0, one)),
        (good, raw(1, t0, one)),
        (good, raw(2, t0, one)),
        (good, b"not json"),  # malformed
        ("kf/raw/cam", raw(3, t0, one)),  # malformed: key depth
        ("kf/raw/cam/femur/extra", raw(3, t0, one)),  # malformed: key depth
        (good, b'{"v": 2, "seq": 3, "t_ns": 1, "fiducials": []}'),  # malformed: version
        (good, b'{"v": 1, "seq": "3", "t_ns": 1, "fiducials": []}'),  # malformed: types
        (good, raw(3, t0, {1: (1.0, 2.0, 1e5)})),  # invalid: beyond 10 m
        (good, encode(RawFrame(seq=3, t_ns=t0, fiducials=[RawFiducial(1, (0.0, 0.0, 0.0))]))),
        (good, raw(2, t0, one)),  # duplicate
        (good, raw(1, t0, one)),  # out_of_order
        (good, raw(3, t0, one)),  # accepted
    ]
    for key, payload in sends:
        send_in_lockstep(partial(listener.bus.put, key), [payload], kf_service.handled)
    assert kf_service.sample("kf_frames_received_total") == len(sends)
    assert kf_service.sample("kf_frames_rejected_total", 'reason="malformed"') == 5
    assert kf_service.sample("kf_frames_rejected_total", 'reason="invalid"') == 2
    assert kf_service.sample("kf_frames_rejected_total", 'reason="duplicate"') == 1
    assert kf_service.sample("kf_frames_rejected_total", 'reason="out_of_order"') == 1
    assert kf_service.sample("kf_frames_published_total") == 4
    assert [f.seq for f in listener.filtered] == [0, 1, 2, 3]
    assert "malformed" in kf_service.log()  # logged, once in a while
    listener.close()


def test_missing_lost_and_stale_alerts_raise_and_clear(kf_service: RunningService) -> None:
    listener = Listener(kf_service)
    put = listener.bus.publisher(stream_key("kf", "raw", "cam", "probe"), drop_when_congested=False)
    t0 = time.time_ns()
    both = {1: (0.0, 0.0, 1000.0), 2: (30.0, 0.0, 1000.0)}
    gone: dict[int, tuple[float, float, float] | None] = {1: (0.0, 0.0, 1000.0), 2: None}
    # fiducial 2 absent on frames 10..54 (45 frames); sent faster than stale_after_s, so
    # no stale during the stream
    frames = [raw(k, t0, gone if 10 <= k < 55 else both) for k in range(60)]
    send_in_lockstep(put, frames, lambda: len(listener.filtered))
    # then silence: stale must come from the service's timer
    assert wait_until(lambda: any(a.kind == "stale" for _, a in listener.edges()), 2.0)
    put(raw(60, t0, both))
    assert wait_until(lambda: len(listener.filtered) == 61, timeout_s=5.0)
    assert wait_until(lambda: len(listener.edges()) == 6, timeout_s=5.0)
    seen = [(key, a.seq, a.kind, a.active) for key, a in listener.edges()]
    assert seen == [
        ("kf/alerts/cam/probe/2", 11, "missing", True),
        ("kf/alerts/cam/probe/2", 50, "lost", True),
        ("kf/alerts/cam/probe/2", 55, "missing", False),
        ("kf/alerts/cam/probe/2", 55, "lost", False),
        ("kf/alerts/cam/probe", 59, "stale", True),
        ("kf/alerts/cam/probe", 60, "stale", False),
    ]
    statuses = [f.fiducials[1].status for f in listener.filtered]
    assert statuses[10] == "coasting" and statuses[50] == "lost" and statuses[55] == "init"
    assert kf_service.sample("kf_alerts_total", 'kind="missing"') == 1
    assert kf_service.sample("kf_alerts_total", 'kind="lost"') == 1
    assert kf_service.sample("kf_alerts_total", 'kind="stale"') == 1
    listener.close()


def test_state_queryable_lists_arrays_and_active_alerts(kf_service: RunningService) -> None:
    listener = Listener(kf_service)
    put = listener.bus.publisher(stream_key("kf", "raw", "cam", "femur"), drop_when_congested=False)
    t0 = time.time_ns()
    gone: dict[int, tuple[float, float, float] | None] = {1: (0.0, 0.0, 1000.0), 2: None}
    frames = [raw(0, t0, {1: (0.0, 0.0, 1000.0), 2: (30.0, 0.0, 1000.0)})]
    frames += [raw(k, t0, gone) for k in range(1, 4)]
    send_in_lockstep(put, frames, lambda: len(listener.filtered))
    replies = listener.bus.query(f"kf/service/{kf_service.instance}/state")
    assert len(replies) == 1
    state = STATE_DECODER.decode(replies[0])
    assert state.instance == kf_service.instance and state.uptime_s > 0
    assert len(state.config_digest) == 16
    [array] = state.arrays
    assert (array.tracker, array.array, array.last_seq) == ("cam", "femur", 3)
    assert [(f.id, f.status) for f in array.fiducials] == [(1, "tracking"), (2, "coasting")]
    active = {(a.alert.kind, a.alert.fiducial) for a in state.active_alerts}
    assert ("missing", 2) in active
    listener.close()


def test_sigterm_exits_zero_and_the_token_goes_within_a_second(
    kf_service: RunningService,
) -> None:
    bus = kf_service.client()
    token = f"kf/service/{kf_service.instance}"
    assert wait_until(lambda: bus.alive("kf/service/*") == [token], timeout_s=3.0)
    stopped_at = time.monotonic()
    kf_service.proc.terminate()
    assert kf_service.proc.wait(timeout=5.0) == 0
    assert time.monotonic() - stopped_at < 1.0
    assert wait_until(lambda: bus.alive("kf/service/*", timeout_s=0.3) == [], timeout_s=1.0)
    bus.close()
    assert "stopped" in kf_service.log()


def test_check_names_a_misspelled_key_and_exits_2(tmp_path: Path) -> None:
    config = tmp_path / "typo.yaml"
    config.write_text("alerts:\n  missing_after_frame: 3\n")
    result = subprocess.run(
        [*command("kf-service"), "--config", str(config), "--check"],
        capture_output=True, text=True, timeout=30,
    )  # fmt: skip
    assert result.returncode == 2
    assert f"{config}: alerts.missing_after_frame:" in result.stderr
    good = tmp_path / "good.yaml"
    good.write_text("alerts:\n  missing_after_frames: 3\n")
    ok = subprocess.run(
        [*command("kf-service"), "--config", str(good), "--check"],
        capture_output=True, text=True, timeout=30,
    )  # fmt: skip
    assert ok.returncode == 0, ok.stderr


def test_a_bad_value_fails_before_anything_opens(tmp_path: Path) -> None:
    config = tmp_path / "bad.yaml"
    config.write_text("filter:\n  r_mm2: [0.02, -1, 0.04]\nmetrics:\n  port: 70000\n")
    result = subprocess.run(
        [*command("kf-service"), "--config", str(config)],
        capture_output=True, text=True, timeout=30,
    )  # fmt: skip
    assert result.returncode == 2
    assert f"{config}: filter.r_mm2.1:" in result.stderr
    assert f"{config}: metrics.port:" in result.stderr
    assert "ready" not in result.stderr


def test_a_ui_that_joins_late_learns_the_active_alerts_within_repeat_s(
    start_kf_service: Callable[..., RunningService],
) -> None:
    service = start_kf_service("alerts:\n  repeat_s: 0.5\n")
    listener = Listener(service)
    put = listener.bus.publisher(stream_key("kf", "raw", "cam", "femur"), drop_when_congested=False)
    t0 = time.time_ns()
    both = {1: (0.0, 0.0, 1000.0), 2: (30.0, 0.0, 1000.0)}
    gone: dict[int, tuple[float, float, float] | None] = {1: (0.0, 0.0, 1000.0), 2: None}
    frames = [raw(0, t0, both)] + [raw(k, t0, gone) for k in range(1, 4)]
    send_in_lockstep(put, frames, lambda: len(listener.filtered))
    # The stream stops: missing (fiducial 2) and stale (the array) are active now.
    assert wait_until(lambda: {a.kind for _, a in listener.edges()} == {"missing", "stale"}, 2.0)
    late = Listener(service)  # a UI that missed both edges
    joined = time.monotonic()
    assert wait_until(lambda: {a.kind for _, a in late.alerts} == {"missing", "stale"}, 2.0)
    assert time.monotonic() - joined < 0.5 + 0.5  # within repeat_s (and its tick)
    assert all(a.repeat and a.active for _, a in late.alerts)
    assert {(key, a.fiducial) for key, a in late.alerts} == {
        ("kf/alerts/cam/femur/2", 2), ("kf/alerts/cam/femur", None)
    }
    # Repeats are not counted as raised alerts.
    assert service.sample("kf_alerts_total", 'kind="missing"') == 1
    assert service.sample("kf_active_alerts", 'kind="missing"') == 1
    late.close()
    listener.close()
