"""Alert edges and repetitions onto the bus: counted, logged (rate-limited), put DROP."""

from __future__ import annotations

from .pipeline import ArrayPipeline
from .ratelimit import RateLimitedLog
from .telemetry import Metrics
from .transport import Bus
from .wire import Alert, alert_key, encode


class AlertSender:
    """Publishes a stream's alerts on their keys (docs/protocol.md, "Alert").

    Args:
        bus: the open bus (``Bus.put``: congestion control DROP, never waits).
        prefix: the key prefix.
        metrics: ``kf_alerts_total`` counts raised edges (not clears, not repeats).
        events: where edges are logged; repeats are not.
    """

    def __init__(self, bus: Bus, prefix: str, metrics: Metrics, events: RateLimitedLog) -> None:
        self._bus = bus
        self._prefix = prefix
        self._metrics = metrics
        self._events = events

    def send(self, pipeline: ArrayPipeline, alerts: list[Alert]) -> None:
        """Put ``alerts`` of ``pipeline``'s stream."""
        tracker, array = pipeline.tracker_name, pipeline.array_name
        for alert in alerts:
            if alert.active and not alert.repeat:
                self._metrics.alerts.labels(kind=alert.kind).inc()
            self._bus.put(alert_key(self._prefix, tracker, array, alert.fiducial), encode(alert))
            if not alert.repeat:
                fiducial = "" if alert.fiducial is None else f"/{alert.fiducial}"
                self._events.info(
                    "alert",
                    f"{'raised' if alert.active else 'cleared'} alert {alert.kind} "
                    f"{tracker}/{array}{fiducial}: {alert.message}",
                )
