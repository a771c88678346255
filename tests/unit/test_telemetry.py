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
    counts = metrics.stream_counts()
    counts.latency.observe(math.nan)
    counts.latency.observe(-0.002)  # clocks not synchronised
    counts.processing.observe(math.inf)
    metrics.count_dropped(0)
    metrics.count_dropped(-3)
    counts.latency.observe(0.0015)
    metrics.count_dropped(4)
    assert registry.get_sample_value("kf_latency_seconds_count") == 1.0
    assert registry.get_sample_value("kf_latency_seconds_sum") == 0.0015
    assert registry.get_sample_value("kf_processing_seconds_count") == 0.0
    assert registry.get_sample_value("kf_frames_dropped_total") == 4.0
    # the 1.5 ms observation lands in the 2 ms bucket and not the 1 ms one
    assert registry.get_sample_value("kf_latency_seconds_bucket", {"le": "0.001"}) == 0.0
    assert registry.get_sample_value("kf_latency_seconds_bucket", {"le": "0.002"}) == 1.0


def test_streams_are_summed_and_buckets_are_inclusive_as_prometheus_clients() -> None:
    # Two streams' plain counts, summed at scrape, against prometheus-client's own
    # Histogram fed the same values: same buckets (a value on a bound counts in it).
    from prometheus_client import Histogram

    from kf_service.telemetry import LATENCY_BUCKETS_S

    registry = CollectorRegistry()
    metrics = Metrics(registry)
    first, second = metrics.stream_counts(), metrics.stream_counts()
    reference = Histogram(
        "reference_seconds", "", buckets=LATENCY_BUCKETS_S, registry=CollectorRegistry()
    )
    values = [5e-6, 10e-6, 10.5e-6, 200e-6, 0.049, 0.05, 0.3, 1e-3]
    for k, value in enumerate(values):
        (first if k % 2 else second).processing.observe(value)
        reference.observe(value)
    first.received, second.received, metrics.unassigned.received = 3, 4, 2
    first.published = 5
    assert registry.get_sample_value("kf_frames_received_total") == 9.0
    assert registry.get_sample_value("kf_frames_published_total") == 5.0
    ours = {
        s.labels["le"]: s.value
        for m in registry.collect() if m.name == "kf_processing_seconds"
        for s in m.samples if s.name.endswith("_bucket")
    }  # fmt: skip
    theirs = {
        s.labels["le"]: s.value
        for m in reference.collect()
        for s in m.samples if s.name.endswith("_bucket")
    }  # fmt: skip
    assert ours == theirs and ours["+Inf"] == len(values)
    total = registry.get_sample_value("kf_processing_seconds_sum")
    assert total is not None and math.isclose(total, sum(values))
