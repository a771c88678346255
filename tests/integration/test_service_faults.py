"""Faults of the bus, with real processes: a router that is late, killed and restarted,
and a service that is killed or hung (SIGKILL, SIGSTOP) while a UI watches its token.

The router is a real ``kf-router`` (a Zenoh router in Python) on loopback TCP; the
service and the test's tracker and UI are its clients. Timings are bounded generously
here; ``benchmarks/faults.py`` measures them.
"""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Callable

from kf_service.wire import (
    FILTERED_DECODER,
    STATE_DECODER,
    RawFiducial,
    RawFrame,
    encode,
    stream_key,
)

from ..conftest import free_port
from .conftest import RunningRouter, RunningService, client_bus, wait_until

PERIOD_S = 0.005
FIDUCIALS = [RawFiducial(1, (0.0, 0.0, 1000.0)), RawFiducial(2, (40.0, 0.0, 1000.0))]


class Heard:
    """Filtered seqs a UI received, with when (monotonic s)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.seqs: list[tuple[float, int]] = []

    def __call__(self, _key: str, payload: bytes) -> None:
        seq = FILTERED_DECODER.decode(payload).seq
        with self.lock:
            self.seqs.append((time.monotonic(), seq))

    def count(self) -> int:
        with self.lock:
            return len(self.seqs)

    def since(self, t_s: float) -> list[int]:
        with self.lock:
            return [seq for when, seq in self.seqs if when >= t_s]


class Tracker(threading.Thread):
    """Publishes one array at 200 fps through the router until stopped (seq +1 per frame)."""

    def __init__(self, endpoint: str) -> None:
        super().__init__(daemon=True)
        self.bus = client_bus(endpoint)
        self.put = self.bus.publisher(stream_key("kf", "raw", "cam", "femur"))
        self.halt = threading.Event()
        self.sent = 0

    def run(self) -> None:
        t0_ns, start = time.time_ns(), time.monotonic()
        while not self.halt.is_set() and self.sent < 20_000:  # 100 s at most
            frame = RawFrame(seq=self.sent, t_ns=t0_ns + self.sent * 5_000_000, fiducials=FIDUCIALS)
            self.put(encode(frame))
            self.sent += 1
            pause = start + self.sent * PERIOD_S - time.monotonic()
            if pause > 0:
                time.sleep(pause)

    def finish(self) -> None:
        self.halt.set()
        self.join(timeout=5)
        self.bus.close()


def test_started_before_its_router_the_service_waits_then_serves(
    start_kf_service: Callable[..., RunningService], router: RunningRouter
) -> None:
    router.stop()  # the fixture's router is down: the service comes first
    late = RunningRouter(router.config_path, free_port())
    service = start_kf_service(
        "", "--mode", "client", "--connect", late.endpoint, listen=False, wait=False
    )
    assert wait_until(lambda: "waiting for the router" in service.log(), 10.0), service.log()
    time.sleep(0.5)  # it keeps waiting, not failing
    assert service.proc.poll() is None and "ready:" not in service.log()
    late.start()
    try:
        assert wait_until(lambda: "ready:" in service.log(), 10.0), service.log()
        heard = Heard()
        with client_bus(late.endpoint) as ui:
            ui.subscribe("kf/filtered/**", heard)
            tracker = Tracker(late.endpoint)
            tracker.start()
            assert wait_until(lambda: heard.count() >= 20, 10.0)
            tracker.finish()
    finally:
        late.stop()
    # Waiting lines are rate-limited: one per 10 s window.
    assert service.log().count("waiting for the router") <= 2


def test_a_router_restart_resumes_the_stream_and_counts_the_loss(
    start_kf_service: Callable[..., RunningService], router: RunningRouter
) -> None:
    service = start_kf_service(
        "", "--mode", "client", "--connect", router.endpoint, listen=False
    )
    heard = Heard()
    ui = client_bus(router.endpoint)
    ui.subscribe("kf/filtered/**", heard)
    tracker = Tracker(router.endpoint)
    try:
        tracker.start()
        assert wait_until(lambda: heard.count() >= 50, 10.0)
        router.kill()
        time.sleep(1.0)
        router.start()
        back_s = time.monotonic()
        assert wait_until(lambda: len(heard.since(back_s)) >= 20, 10.0), service.log()
    finally:
        tracker.finish()
        ui.close()
    # Every frame the tracker sent is received or counted as dropped, from the seq gaps:
    # once the last frame is in, every gap before it is closed.
    sent = tracker.sent
    assert wait_until(lambda: _last_seq(service, router.endpoint) == sent - 1, 5.0)
    received = service.sample("kf_frames_received_total")
    dropped = service.sample("kf_frames_dropped_total")
    assert 0 < dropped < sent  # the outage lost frames, and they are counted
    assert received + dropped == sent


def _last_seq(service: RunningService, endpoint: str) -> int:
    """The last seq the service accepted for cam/femur, from its state reply (asked
    through the router at ``endpoint``)."""
    with client_bus(endpoint) as bus:
        replies = bus.query(f"kf/service/{service.instance}/state", timeout_s=2.0)
    (array,) = STATE_DECODER.decode(replies[0]).arrays
    return array.last_seq


def test_a_killed_or_hung_service_loses_its_token(
    start_kf_service: Callable[..., RunningService],
) -> None:
    killed = start_kf_service()
    hung = start_kf_service()
    watcher = killed.client()
    gone: dict[str, float] = {}

    def on_change(key: str, alive: bool) -> None:
        if not alive:
            gone.setdefault(key, time.monotonic())

    watcher.watch_liveliness("kf/service/*", on_change)
    try:
        # The watcher hears of the hung service through its own link too.
        watcher_of_hung = hung.client()
        watcher_of_hung.watch_liveliness("kf/service/*", on_change)
        for service, bus in ((killed, watcher), (hung, watcher_of_hung)):
            token = f"kf/service/{service.instance}"
            assert wait_until(lambda: token in bus.alive("kf/service/*", 0.5), 5.0)  # noqa: B023
        killed_at = time.monotonic()
        killed.proc.send_signal(signal.SIGKILL)
        key = f"kf/service/{killed.instance}"
        assert wait_until(lambda: key in gone, 3.0)
        assert gone[key] - killed_at < 2.0  # at once: its sockets close
        stopped_at = time.monotonic()
        hung.proc.send_signal(signal.SIGSTOP)
        key = f"kf/service/{hung.instance}"
        try:
            # The shipped lease (1 s, 4 keep-alives) ends a silent link within ~1.3 s.
            assert wait_until(lambda: key in gone, 5.0)
            assert gone[key] - stopped_at < 3.0
        finally:
            hung.proc.send_signal(signal.SIGCONT)
        watcher_of_hung.close()
    finally:
        watcher.close()
