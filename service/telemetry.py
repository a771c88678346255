"""The service's Prometheus metrics: the only module that imports prometheus_client.

Every family is created on an injected registry (tests build a fresh one and read
values with ``get_sample_value``), and every label value exists from start-up, so a
dashboard sees zeros rather than gaps. Computed increments go through ``_finite`` so a
NaN can never poison a counter.
"""

from __future__ import annotations

import math
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, start_http_server

#: Why a raw frame was rejected (the label values of kf_frames_rejected_total).
REJECT_REASONS = ("malformed", "invalid", "duplicate", "out_of_order")
ALERT_KINDS = ("missing", "lost", "stale", "occluded", "geometry")

#: 10 µs to 50 ms, fine below 1 ms so that a p99 of a few hundred µs can be read.
LATENCY_BUCKETS_S = (
    10e-6, 20e-6, 50e-6, 100e-6, 200e-6, 500e-6,
    1e-3, 2e-3, 5e-3, 10e-3, 20e-3, 50e-3,
)  # fmt: skip


def _finite(value: float) -> bool:
    return math.isfinite(value) and value >= 0.0


class Metrics:
    """The metric families of one service instance, on ``registry``."""

    def __init__(self, registry: CollectorRegistry) -> None:
        self.registry = registry
        self.frames_received = Counter(
            "kf_frames_received", "Raw frames received, accepted or not", registry=registry
        )
        self.frames_published = Counter(
            "kf_frames_published", "Filtered frames published", registry=registry
        )
        self.frames_rejected = Counter(
            "kf_frames_rejected",
            "Raw frames rejected as a whole, by reason",
            ["reason"],
            registry=registry,
        )
        self.frames_dropped = Counter(
            "kf_frames_dropped",
            "Frames the service never received, inferred from seq gaps",
            registry=registry,
        )
        self.stream_restarts = Counter(
            "kf_stream_restarts",
            "Tracker restarts detected (seq back to 0 with a later t_ns)",
            registry=registry,
        )
        self.alerts = Counter(
            "kf_alerts", "Alerts raised (not cleared), by kind", ["kind"], registry=registry
        )
        self.internal_errors = Counter(
            "kf_internal_errors",
            "Frames whose processing failed inside the service (a bug: please report)",
            registry=registry,
        )
        self.tracked_fiducials = Gauge(
            "kf_tracked_fiducials", "Fiducials with a live filter", registry=registry
        )
        self.arrays = Gauge("kf_arrays", "(tracker, array) streams tracked", registry=registry)
        self.processing = Histogram(
            "kf_processing_seconds",
            "In-service time from sample arrival in the callback to publish returned",
            buckets=LATENCY_BUCKETS_S,
            registry=registry,
        )
        self.latency = Histogram(
            "kf_latency_seconds",
            "Frame age at publish, t_pub_ns - t_ns (needs synchronised clocks)",
            buckets=LATENCY_BUCKETS_S,
            registry=registry,
        )
        for reason in REJECT_REASONS:
            self.frames_rejected.labels(reason=reason)
        for kind in ALERT_KINDS:
            self.alerts.labels(kind=kind)

    def count_dropped(self, frames: int) -> None:
        """Add ``frames`` inferred from a seq gap."""
        if frames > 0:
            self.frames_dropped.inc(frames)

    def observe_processing(self, seconds: float) -> None:
        """Record one frame's in-service time."""
        if _finite(seconds):
            self.processing.observe(seconds)

    def observe_latency(self, seconds: float) -> None:
        """Record one frame's age at publish (skipped when clocks disagree: negative)."""
        if _finite(seconds):
            self.latency.observe(seconds)


def serve(registry: CollectorRegistry, port: int, bind: str) -> tuple[Any, int]:
    """Serve ``/metrics`` on ``bind:port`` in a daemon thread; return (server, port)."""
    server, _thread = start_http_server(port, addr=bind, registry=registry)
    return server, int(server.server_port)
