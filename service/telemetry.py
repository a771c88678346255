"""The service's Prometheus metrics: the only module that imports prometheus_client.

Every family is created on an injected registry (tests build a fresh one and read
values with ``get_sample_value``), and every label value exists from start-up, so a
dashboard sees zeros rather than gaps. Computed increments go through ``_finite`` so a
NaN can never poison a counter.

The families every frame touches (received, shed, published, processing time, age)
are plain numbers per stream (``StreamCounts``), each written by one thread and summed
when Prometheus scrapes: a prometheus-client ``inc`` or ``observe`` takes a lock of its
own and costs more than the filter's step on a cold cache.
"""

from __future__ import annotations

import bisect
import math
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Protocol, cast

from prometheus_client import CollectorRegistry, Counter, Gauge, start_http_server
from prometheus_client.core import CounterMetricFamily, HistogramMetricFamily, Metric
from prometheus_client.utils import floatToGoString

from .wire import ALERT_KINDS, REJECT_REASONS

#: 10 µs to 50 ms, fine below 1 ms so that a p99 of a few hundred µs can be read
#: (150 and 300 µs on either side of the 200 µs processing target).
LATENCY_BUCKETS_S = (
    10e-6, 20e-6, 50e-6, 100e-6, 150e-6, 200e-6, 300e-6, 500e-6,
    1e-3, 2e-3, 5e-3, 10e-3, 20e-3, 50e-3,
)  # fmt: skip


class MetricsTLS(Protocol):
    """The TLS files of the metrics endpoint (``config.MetricsTLSConfig``)."""

    @property
    def certfile(self) -> Path: ...
    @property
    def keyfile(self) -> Path: ...
    @property
    def client_cafile(self) -> Path | None: ...
    @property
    def client_auth_required(self) -> bool: ...


def _finite(value: float) -> bool:
    return math.isfinite(value) and value >= 0.0


class Buckets:
    """A histogram's counts in plain numbers: ``counts[i]`` holds the observations in
    ``(LATENCY_BUCKETS_S[i - 1], LATENCY_BUCKETS_S[i]]``, the last one those above."""

    __slots__ = ("counts", "sum")

    def __init__(self) -> None:
        self.counts = [0] * (len(LATENCY_BUCKETS_S) + 1)
        #: Sum of the observations, s.
        self.sum = 0.0

    def observe(self, seconds: float) -> None:
        """Count one observation, s (skipped unless finite and ≥ 0)."""
        if _finite(seconds):
            # bisect_left: the first bound ≥ seconds, as Prometheus's ``le`` is inclusive
            self.counts[bisect.bisect_left(LATENCY_BUCKETS_S, seconds)] += 1
            self.sum += seconds

    def add(self, other: Buckets) -> None:
        """Add ``other``'s observations to these."""
        self.counts = [a + b for a, b in zip(self.counts, other.counts, strict=True)]
        self.sum += other.sum


class StreamCounts:
    """The per-frame counts of one stream (or of the frames that belong to none).

    Each field has one writer: ``received`` and ``shed_replaced`` the ingest (under its
    lock, on Zenoh's threads), the others the service's worker thread. A scrape reads
    them as they are: a count read mid-frame is at most one frame behind.

    Attributes:
        tracker, array: the stream's key chunks ("" for the unassigned counts).
        received: raw samples received.
        shed_replaced: frames replaced by a newer one before their turn.
        shed_late: frames found older than ``overload.max_age_ms`` at their turn or
            after their step.
        rejected: frames rejected as a whole (``kf_frames_rejected_total`` by reason).
        published: filtered frames published.
        processing: arrival in the callback to publish returned, s.
        latency: ``t_pub_ns − t_ns``, s.
    """

    __slots__ = (
        "array", "latency", "processing", "published", "received", "rejected",
        "shed_late", "shed_replaced", "tracker",
    )  # fmt: skip

    def __init__(self, tracker: str = "", array: str = "") -> None:
        self.tracker = tracker
        self.array = array
        self.received = 0
        self.shed_replaced = 0
        self.shed_late = 0
        self.rejected = 0
        self.published = 0
        self.processing = Buckets()
        self.latency = Buckets()

    @property
    def shed(self) -> int:
        """Frames shed, for either reason."""
        return self.shed_replaced + self.shed_late

    def add(self, other: StreamCounts) -> None:
        """Add ``other``'s counts to these."""
        self.received += other.received
        self.shed_replaced += other.shed_replaced
        self.shed_late += other.shed_late
        self.rejected += other.rejected
        self.published += other.published
        self.processing.add(other.processing)
        self.latency.add(other.latency)


class _FrameCollector:
    """Sums every stream's ``StreamCounts`` into the per-frame families, and lists the
    live streams' own series."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        #: What the streams dropped so far had counted (counters never go down).
        self._retired = StreamCounts()
        self._streams: dict[int, StreamCounts] = {}
        self._all: dict[int, StreamCounts] = {id(self._retired): self._retired}

    def add(self, counts: StreamCounts, *, stream: bool) -> StreamCounts:
        """Sum ``counts`` from now on (and list them per stream if ``stream``)."""
        with self._lock:
            self._all[id(counts)] = counts
            if stream:
                self._streams[id(counts)] = counts
        return counts

    def retire(self, counts: StreamCounts) -> None:
        """Fold the counts of a stream that is gone into one total (its owner no longer
        updates them), so that a stream of new names cannot grow the tables forever."""
        with self._lock:
            if self._all.pop(id(counts), None) is None:
                return
            self._streams.pop(id(counts), None)
            self._retired.add(counts)

    def describe(self) -> list[Metric]:
        """The families' names, so that the registry refuses a second of any of them."""
        return list(self._families([], []))

    def collect(self) -> Iterator[Metric]:
        """The families, summed over every stream's counts now."""
        with self._lock:
            every = list(self._all.values())
            streams = list(self._streams.values())
        return self._families(every, streams)

    @staticmethod
    def _families(every: list[StreamCounts], streams: list[StreamCounts]) -> Iterator[Metric]:
        yield CounterMetricFamily(
            "kf_frames_received",
            "Raw frames received, accepted or not",
            value=sum(c.received for c in every),
        )
        yield CounterMetricFamily(
            "kf_frames_published",
            "Filtered frames published",
            value=sum(c.published for c in every),
        )
        yield CounterMetricFamily(
            "kf_frames_shed",
            "Raw frames shed to keep published frames within overload.max_age_ms",
            value=sum(c.shed for c in every),
        )
        for name, documentation, value in (
            ("received", "Raw frames received, per stream tracked now", _received),
            ("published", "Filtered frames published, per stream tracked now", _published),
            ("shed", "Raw frames shed, per stream tracked now", _shed),
        ):
            family = CounterMetricFamily(
                f"kf_stream_frames_{name}", documentation, labels=["tracker", "array"]
            )
            for c in streams:
                family.add_metric([c.tracker, c.array], value(c))
            yield family
        yield _histogram(
            "kf_processing_seconds",
            "In-service time from sample arrival in the callback to publish returned",
            [c.processing for c in every],
        )
        yield _histogram(
            "kf_latency_seconds",
            "Frame age at publish, t_pub_ns - t_ns (needs synchronised clocks)",
            [c.latency for c in every],
        )


def _received(c: StreamCounts) -> float:
    return float(c.received)


def _published(c: StreamCounts) -> float:
    return float(c.published)


def _shed(c: StreamCounts) -> float:
    return float(c.shed)


#: prometheus-client's own formatting of a bucket bound (untyped there), so that the
#: ``le`` labels are those its Histogram writes.
_le = cast(Callable[[float], str], floatToGoString)


def _histogram(name: str, documentation: str, parts: list[Buckets]) -> HistogramMetricFamily:
    """One histogram family out of ``parts`` added up (none: every bucket at 0)."""
    totals = [sum(part.counts[i] for part in parts) for i in range(len(LATENCY_BUCKETS_S) + 1)]
    cumulative, buckets = 0, []
    for bound, count in zip((*LATENCY_BUCKETS_S, math.inf), totals, strict=True):
        cumulative += count
        buckets.append((_le(bound), float(cumulative)))
    return HistogramMetricFamily(
        name, documentation, buckets=buckets, sum_value=sum(part.sum for part in parts)
    )


class Metrics:
    """The metric families of one service instance, on ``registry``."""

    def __init__(self, registry: CollectorRegistry) -> None:
        self.registry = registry
        self._frames = _FrameCollector()
        registry.register(self._frames)
        #: Frames that belong to no stream (malformed keys, a full table, oversize
        #: payloads before their stream exists); written under the ingest's lock.
        self.unassigned = self._frames.add(StreamCounts(), stream=False)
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
        self.active_alerts = Gauge(
            "kf_active_alerts", "Alerts active now, by kind", ["kind"], registry=registry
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
        self.open_publishers = Gauge(
            "kf_open_publishers", "Zenoh publishers held open (one per stream)", registry=registry
        )
        self.serving = Gauge(
            "kf_serving",
            "1 while this instance serves its shard, 0 while it is a standby",
            registry=registry,
        )
        self.state_replies = Counter(
            "kf_state_replies", "State queries answered", registry=registry
        )
        self.tool_definitions = Counter(
            "kf_tool_definitions",
            "Tool definitions heard on the bus, by outcome",
            ["outcome"],
            registry=registry,
        )
        for reason in REJECT_REASONS:
            self.frames_rejected.labels(reason=reason)
        for kind in ALERT_KINDS:
            self.alerts.labels(kind=kind)
            self.active_alerts.labels(kind=kind)
        for outcome in ("accepted", "refused"):
            self.tool_definitions.labels(outcome=outcome)

    def stream_counts(self, tracker: str = "", array: str = "") -> StreamCounts:
        """The per-frame counts of a new stream, listed under its labels."""
        return self._frames.add(StreamCounts(tracker, array), stream=True)

    def retire_stream_counts(self, counts: StreamCounts) -> None:
        """A stream was dropped: keep what it counted, stop listing it."""
        self._frames.retire(counts)

    def count_rejected(self, counts: StreamCounts, reason: str) -> None:
        """One frame of ``counts``' stream rejected for ``reason``."""
        counts.rejected += 1
        self.frames_rejected.labels(reason=reason).inc()

    def count_dropped(self, frames: int) -> None:
        """Add ``frames`` inferred from a seq gap."""
        if frames > 0:
            self.frames_dropped.inc(frames)

    def set_active_alerts(self, by_kind: dict[str, int]) -> None:
        """The gauge of active alerts: ``by_kind`` counts (kinds absent are 0)."""
        for kind in ALERT_KINDS:
            self.active_alerts.labels(kind=kind).set(by_kind.get(kind, 0))


def serve(
    registry: CollectorRegistry, port: int, bind: str, tls: MetricsTLS | None = None
) -> tuple[Any, int]:
    """Serve ``/metrics`` on ``bind:port`` in a daemon thread; return (server, port).

    With ``tls``, over HTTPS (and mutual TLS when it names a client CA).
    """
    options: dict[str, Any] = {}
    if tls is not None:
        options = {
            "certfile": str(tls.certfile),
            "keyfile": str(tls.keyfile),
            "client_cafile": None if tls.client_cafile is None else str(tls.client_cafile),
            "client_auth_required": tls.client_auth_required,
        }
    server, _thread = start_http_server(port, addr=bind, registry=registry, **options)
    return server, int(server.server_port)
