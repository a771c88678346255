"""The bridge's Prometheus metrics, on an injected registry (the only module of the
bridge that imports prometheus_client).

Every labelled series exists from start-up, at 0. Names and meanings are listed in
``docs/slicer.md``.
"""

from __future__ import annotations

from typing import Any

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, start_http_server

from .inbound import GARBAGE_REASONS

#: Message types the bridge sends.
MESSAGE_TYPES = ("TRANSFORM", "POINT", "STRING", "STATUS")
#: Why the bridge closed a client: it sent garbage, it stopped reading for longer than
#: the stall timeout, or the bridge already served ``--max-clients``.
DROP_REASONS = ("garbage", "stalled", "full")
#: Where an undecodable Zenoh sample came from.
STREAMS = ("filtered", "alerts")
#: 10 µs to 50 ms, as the service's histograms.
LATENCY_BUCKETS_S = (
    10e-6, 20e-6, 50e-6, 100e-6, 150e-6, 200e-6, 300e-6, 500e-6,
    1e-3, 2e-3, 5e-3, 10e-3, 20e-3, 50e-3,
)  # fmt: skip


class BridgeMetrics:
    """The families of one bridge, on ``registry``."""

    def __init__(self, registry: CollectorRegistry) -> None:
        self.registry = registry
        self.clients = Gauge("kf_igtl_clients", "OpenIGTLink clients connected now",
                             registry=registry)  # fmt: skip
        self.connections = Counter(
            "kf_igtl_connections", "OpenIGTLink clients accepted", registry=registry
        )
        self.disconnects = Counter(
            "kf_igtl_disconnects", "Clients that closed their connection", registry=registry
        )
        self.dropped = Counter(
            "kf_igtl_clients_dropped", "Clients the bridge disconnected, by reason", ["reason"],
            registry=registry,
        )  # fmt: skip
        self.garbage = Counter(
            "kf_igtl_garbage", "Client byte streams that were not OpenIGTLink, by reason",
            ["reason"], registry=registry,
        )  # fmt: skip
        self.sent = Counter(
            "kf_igtl_messages_sent", "Messages written to a client's socket, by type", ["type"],
            registry=registry,
        )  # fmt: skip
        self.replaced = Counter(
            "kf_igtl_messages_replaced",
            "Messages a slow client never got because a newer one of the same device replaced "
            "it in its queue",
            registry=registry,
        )
        self.events_dropped = Counter(
            "kf_igtl_alert_messages_dropped",
            "Alert STRINGs dropped from a stalled client's full queue",
            registry=registry,
        )
        self.frames_received = Counter(
            "kf_igtl_frames_received", "Filtered frames received from Zenoh", registry=registry
        )
        self.frames_forwarded = Counter(
            "kf_igtl_frames_forwarded", "Filtered frames translated and queued for the clients",
            registry=registry,
        )  # fmt: skip
        self.frames_skipped = Counter(
            "kf_igtl_frames_skipped",
            "Filtered frames not forwarded: held back by --rate and replaced by a newer one, "
            "or superseded before the loop read them",
            registry=registry,
        )
        self.alerts_received = Counter(
            "kf_igtl_alerts_received", "Alert messages received from Zenoh", registry=registry
        )
        self.undecodable = Counter(
            "kf_igtl_undecodable", "Zenoh samples that were not contract messages, by stream",
            ["stream"], registry=registry,
        )  # fmt: skip
        self.latency = Histogram(
            "kf_igtl_latency_seconds",
            "Zenoh sample arrival in the bridge to its message written to a client's socket",
            buckets=LATENCY_BUCKETS_S, registry=registry,
        )  # fmt: skip
        for reason in DROP_REASONS:
            self.dropped.labels(reason=reason)
        for reason in GARBAGE_REASONS:
            self.garbage.labels(reason=reason)
        for type_name in MESSAGE_TYPES:
            self.sent.labels(type=type_name)
        for stream in STREAMS:
            self.undecodable.labels(stream=stream)


def serve(registry: CollectorRegistry, port: int, bind: str) -> tuple[Any, int]:
    """Serve ``/metrics`` on ``bind:port`` in a daemon thread; (server, bound port)."""
    server, _thread = start_http_server(port, addr=bind, registry=registry)
    return server, int(server.server_port)
