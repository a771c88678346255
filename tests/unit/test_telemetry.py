"""Every series exists at 0 from start-up, and no NaN can reach a metric."""

from __future__ import annotations

import math

from prometheus_client import CollectorRegistry

from kf_service.telemetry import ALERT_KINDS, REJECT_REASONS, Metrics


def test_all_series_are_present_at_zero() -> None:
    registry = CollectorRegistry()
    Metrics(registry)
    for reason in REJECT_REASONS:
        assert registry.get_sample_value("kf_frames_rejected_total", {"reason": reason}) == 0.0
    for kind in ALERT_KINDS:
        assert registry.get_sample_value("kf_alerts_total", {"kind": kind}) == 0.0
    for name in ("kf_frames_received_total", "kf_frames_published_total",
                 "kf_frames_dropped_total", "kf_stream_restarts_total",
                 "kf_tracked_fiducials", "kf_arrays", "kf_processing_seconds_count",
                 "kf_latency_seconds_count"):  # fmt: skip
        assert registry.get_sample_value(name) == 0.0, name


def test_non_finite_and_negative_values_are_not_recorded() -> None:
    registry = CollectorRegistry()
    metrics = Metrics(registry)
    metrics.observe_latency(math.nan)
    metrics.observe_latency(-0.002)  # clocks not synchronised
    metrics.observe_processing(math.inf)
    metrics.count_dropped(0)
    metrics.count_dropped(-3)
    metrics.observe_latency(0.0015)
    metrics.count_dropped(4)
    assert registry.get_sample_value("kf_latency_seconds_count") == 1.0
    assert registry.get_sample_value("kf_latency_seconds_sum") == 0.0015
    assert registry.get_sample_value("kf_processing_seconds_count") == 0.0
    assert registry.get_sample_value("kf_frames_dropped_total") == 4.0
    # the 1.5 ms observation lands in the 2 ms bucket and not the 1 ms one
    assert registry.get_sample_value("kf_latency_seconds_bucket", {"le": "0.001"}) == 0.0
    assert registry.get_sample_value("kf_latency_seconds_bucket", {"le": "0.002"}) == 1.0
