"""The stream table stays open to new arrays, and the stale timer survives a bug.

In-process ``Service`` on a real Zenoh session on loopback (scouting off); raw frames
go straight into its ingest and the test takes the worker's turns, and a second
session watches what it publishes.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from prometheus_client import CollectorRegistry

from kf_service.app import Service
from kf_service.config import load_config
from kf_service.telemetry import Metrics
from kf_service.transport import Bus, BusSettings
from kf_service.wire import ALERT_DECODER, Alert, RawFiducial, RawFrame, encode, stream_key

from ..conftest import free_port
from .conftest import wait_until


def _frame(seq: int) -> bytes:
    fiducials = [RawFiducial(1, (1.0, 2.0, 3.0))]
    return encode(RawFrame(seq=seq, t_ns=time.time_ns(), fiducials=fiducials))


@pytest.fixture
def service_on_bus(tmp_path: Path) -> Iterator[tuple[Service, Bus, Bus]]:
    path = tmp_path / "kf.yaml"
    path.write_text(
        "alerts:\n  stale_after_s: 0.05\nlimits:\n  max_streams: 2\n  forget_after_s: 0.6\n"
    )
    registry = CollectorRegistry()
    service = Service(load_config(path), "streams", Metrics(registry))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    bus = Bus(BusSettings(listen=(endpoint,), multicast_scouting=False))
    service.attach(bus)
    watcher = Bus(BusSettings(connect=(endpoint,), multicast_scouting=False))
    yield service, bus, watcher
    watcher.close()
    service.ingest.close()
    bus.close()


def offer(service: Service, array: str, seq: int) -> None:
    """One raw frame of ``t/array`` through the ingest and the worker's turn."""
    service.ingest.offer(stream_key("kf", "raw", "t", array), _frame(seq))
    while service.process():
        pass


def test_a_full_table_makes_room_by_dropping_the_stream_silent_longest(
    service_on_bus: tuple[Service, Bus, Bus],
) -> None:
    service, service_bus, watcher = service_on_bus
    alerts: list[Alert] = []
    lock = threading.Lock()

    def on_alert(_key: str, payload: bytes) -> None:
        with lock:
            alerts.append(ALERT_DECODER.decode(payload))

    watcher.subscribe("kf/alerts/**", on_alert)
    # The service's session knows the watcher's subscription before anything is sent.
    probe = service_bus.session.declare_publisher("kf/alerts/t/old")
    # (zenoh's stubs type matching_status as a bool; it is a MatchingStatus)
    assert wait_until(lambda: probe.matching_status.matching, timeout_s=5.0)  # type: ignore[attr-defined]
    probe.undeclare()  # type: ignore[no-untyped-call]

    offer(service, "old", 0)
    offer(service, "busy", 0)
    time.sleep(0.1)
    service.tick(time.monotonic_ns())  # "old" and "busy" are stale now
    # A third array while both are recent: no room, refused.
    offer(service, "new", 0)
    registry = service.metrics.registry

    def rejected() -> float | None:
        return registry.get_sample_value("kf_frames_rejected_total", {"reason": "invalid"})

    assert rejected() == 1.0
    time.sleep(0.6)
    offer(service, "busy", 1)  # "busy" speaks again
    offer(service, "new", 1)  # "old" makes room
    service.tick(time.monotonic_ns())  # the worker drops "old" between frames
    assert {a.array for a in service.state().arrays} == {"busy", "new"}
    assert rejected() == 1.0

    def cleared_old() -> bool:
        with lock:
            return any(a.kind == "stale" and not a.active and a.message.startswith("stream dropped")
                       for a in alerts)  # fmt: skip

    assert wait_until(cleared_old, timeout_s=3.0), alerts
    # What the dropped stream counted stays in the counters; its own series went.
    assert registry.get_sample_value("kf_frames_received_total") == 5.0
    assert registry.get_sample_value("kf_frames_published_total") == 4.0
    labels = {"tracker": "t", "array": "old"}
    assert registry.get_sample_value("kf_stream_frames_received_total", labels) is None
    labels = {"tracker": "t", "array": "new"}
    assert registry.get_sample_value("kf_stream_frames_received_total", labels) == 1.0
    # And its publisher was undeclared: one per stream left.
    service.tick(time.monotonic_ns() + 10**9)  # past the gauges' period
    assert registry.get_sample_value("kf_open_publishers") == 2.0


def test_an_error_in_one_stream_does_not_stop_the_timer(
    service_on_bus: tuple[Service, Bus, Bus], monkeypatch: pytest.MonkeyPatch
) -> None:
    service, _bus, _watcher = service_on_bus
    for name in ("a", "b"):
        offer(service, name, 0)
    table = service.frames.table
    broken_stream, other = table.get("kf/raw/t/a"), table.get("kf/raw/t/b")
    assert broken_stream is not None and other is not None
    broken = broken_stream.pipeline

    def fails(_now_ns: int) -> list[Alert]:
        raise RuntimeError("a bug")

    monkeypatch.setattr(broken, "on_tick", fails)
    time.sleep(0.1)
    service.tick(time.monotonic_ns())  # must not raise
    assert service.metrics.registry.get_sample_value("kf_internal_errors_total") == 1.0
    # The other stream was still checked: it is stale.
    assert ("stale", None) in other.pipeline.active
