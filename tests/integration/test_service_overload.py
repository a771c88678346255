"""Past capacity and beside slow consumers, with real processes: never stale, never stalled.

The side loads are real processes (``benchmarks/load.py``): a process spinning a core,
an array flooding as fast as one publisher can, a UI whose callback sleeps 0.3 s. The
assertions are the contract's, not speeds: every frame is accounted for exactly, every
published frame was published within its age bound, the flood sheds and raises
``overload`` while the other arrays keep being served, and a healthy UI still gets its
frames and its alert edges on time while a slow one is connected.
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

from kf_service.wire import (
    ALERT_DECODER,
    FILTERED_DECODER,
    Alert,
    RawFiducial,
    RawFrame,
    encode,
    stream_key,
)

from ..conftest import REPO
from .conftest import RunningService, wait_until

#: The age bound of these tests, ms: 5 ms below the 20 ms histogram bucket, for the put
#: after the age check.
MAX_AGE_MS = 15
CONFIG = f"overload:\n  max_age_ms: {MAX_AGE_MS}\n"
QUIET = [f"q{i}" for i in range(4)]


@contextmanager
def side_load(*args: str) -> Iterator[subprocess.Popen[str]]:
    """``benchmarks/load.py ARGS`` while the block runs, stopped by its PID."""
    proc = subprocess.Popen(
        [sys.executable, str(REPO / "benchmarks" / "load.py"), *args],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
    )  # fmt: skip
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
        yield proc
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=3)
        except subprocess.TimeoutExpired:  # deep in its sleeping callbacks
            proc.kill()
            proc.wait(timeout=5)
        assert proc.stdout is not None
        proc.stdout.close()


class Heard:
    """What a healthy UI received: filtered frames per array, alerts in order."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.frames: dict[str, int] = {}
        self.alerts: list[tuple[float, Alert]] = []

    def on_filtered(self, key: str, payload: bytes) -> None:
        FILTERED_DECODER.decode(payload)
        with self.lock:
            array = key.rsplit("/", 1)[1]
            self.frames[array] = self.frames.get(array, 0) + 1

    def on_alert(self, _key: str, payload: bytes) -> None:
        alert = ALERT_DECODER.decode(payload)
        with self.lock:
            self.alerts.append((time.monotonic(), alert))

    def edges(self, kind: str) -> list[tuple[float, Alert]]:
        with self.lock:
            return [(t, a) for t, a in self.alerts if a.kind == kind and not a.repeat]


def send_quiet(service: RunningService, duration_s: float, gone_from: int = 1 << 30) -> int:
    """The four quiet arrays at 200 fps for ``duration_s``; fiducial 2 of ``q0`` is not
    seen from frame ``gone_from`` on. Returns frames sent per array."""
    with service.client() as bus:
        puts = [bus.publisher(stream_key("kf", "raw", "bench", name)) for name in QUIET]
        t0_ns, start = time.time_ns(), time.monotonic()
        n = int(duration_s * 200)
        for k in range(n):
            for i, put in enumerate(puts):
                second = None if (i == 0 and k >= gone_from) else (40.0, 0.0, 1000.0)
                fiducials = [RawFiducial(1, (0.0, 0.0, 1000.0)), RawFiducial(2, second)]
                put(encode(RawFrame(seq=k, t_ns=t0_ns + k * 5_000_000, fiducials=fiducials)))
            pause = start + (k + 1) * 0.005 - time.monotonic()
            if pause > 0:
                time.sleep(pause)
        time.sleep(0.2)
    return n


def stream_sample(service: RunningService, name: str, array: str) -> float:
    return service.sample(f"kf_stream_frames_{name}_total", f'array="{array}",tracker="bench"')


def assert_every_frame_accounted_and_none_late(service: RunningService, arrays: list[str]) -> None:
    """received = published + shed per array (nothing here is rejected), and no
    published frame waited longer than the bound (beyond the moment between the age
    check and the put returning, where the OS may preempt the worker beside a CPU hog:
    then by at most a scheduler's slice)."""
    assert service.sample("kf_frames_rejected_total", 'reason="malformed"') == 0
    assert service.sample("kf_frames_rejected_total", 'reason="invalid"') == 0
    for array in arrays:
        received = stream_sample(service, "received", array)
        assert received == stream_sample(service, "published", array) + stream_sample(
            service, "shed", array
        ), array
    count = service.sample("kf_processing_seconds_count")
    assert count > 0
    assert service.sample("kf_processing_seconds_bucket", 'le="0.02"') >= 0.99 * count
    assert service.sample("kf_processing_seconds_bucket", 'le="0.05"') == count


def test_a_flood_beside_a_cpu_hog_sheds_its_own_frames_and_nothing_is_late(
    start_kf_service: Callable[..., RunningService],
) -> None:
    service = start_kf_service(CONFIG)
    heard = Heard()
    with service.client() as ui:
        ui.subscribe("kf/filtered/**", heard.on_filtered)
        ui.subscribe("kf/alerts/**", heard.on_alert)
        time.sleep(0.3)
        with side_load("busy"), side_load("flood", service.endpoint, "--array", "flood"):
            assert wait_until(lambda: stream_sample_or_0(service, "flood") > 1000, 10.0)
            sent = send_quiet(service, 2.0)
        # overload clears once a second has passed without a shed frame
        assert wait_until(lambda: _cleared(heard, "overload", "flood"), 5.0)
    assert_every_frame_accounted_and_none_late(service, [*QUIET, "flood"])
    # The flood shed its own frames, by the thousand, and raised overload on its key.
    flood_shed = stream_sample(service, "shed", "flood")
    assert flood_shed > 1000
    raised = [a for _, a in heard.edges("overload") if a.active]
    assert any(a.value is not None and a.value > 0 for a in raised)
    # ... and cleared it after a second without (the rule's timing is unit-tested)
    last = heard.edges("overload")[-1][1]
    assert not last.active and last.message.startswith("no frame shed for 1.")
    # The quiet arrays were served: every frame of theirs was published or, seldom, shed
    # for its age; none was overtaken by the flood, so they shed far less of theirs.
    for array in QUIET:
        assert stream_sample(service, "received", array) == sent
        assert stream_sample(service, "shed", array) / sent < flood_shed / stream_sample(
            service, "received", "flood"
        )


def stream_sample_or_0(service: RunningService, array: str) -> float:
    """Received frames of one array, 0 before its stream exists."""
    try:
        return stream_sample(service, "received", array)
    except AssertionError:
        return 0.0


def _cleared(heard: Heard, kind: str, array: str) -> bool:
    edges = heard.edges(kind)
    return bool(edges) and not edges[-1][1].active


def test_a_slow_subscriber_slows_neither_the_service_nor_a_healthy_ui(
    start_kf_service: Callable[..., RunningService],
) -> None:
    service = start_kf_service(CONFIG)
    heard = Heard()
    with service.client() as ui:
        ui.subscribe("kf/filtered/**", heard.on_filtered)
        ui.subscribe("kf/alerts/**", heard.on_alert)
        with side_load("slow-subscriber", service.endpoint, "--sleep-s", "0.3"):
            time.sleep(0.5)  # its subscription reaches the service
            sent = send_quiet(service, 3.0, gone_from=200)
            last_sent = time.monotonic() - 0.2
            # stale comes from the service's timer 0.1 s after the last frame
            assert wait_until(lambda: len(heard.edges("stale")) == len(QUIET), 3.0)
            stale_at = max(t for t, _ in heard.edges("stale"))
    assert_every_frame_accounted_and_none_late(service, QUIET)
    # The healthy UI got (nearly) every frame: a worker held up by the slow link would
    # have shed most of them and missed the timer.
    for array in QUIET:
        assert heard.frames.get(array, 0) >= 0.9 * sent, (array, heard.frames)
    assert stale_at - last_sent < 1.0
    # Fiducial 2 of q0 went missing at frame 200: the healthy UI has the edge.
    missing = [a for _, a in heard.edges("missing") if a.active]
    # (At 201, its second absence, unless a frame was shed on a loaded host: then later.)
    assert [a.fiducial for a in missing] == [2] and 201 <= missing[0].seq <= 210
    assert service.proc.poll() is None
