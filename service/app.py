"""The daemon's wiring: bus in, pipeline, bus out, metrics, stale timer.

One raw sample's path (all of it on Zenoh's callback thread, nothing that blocks):
decode with msgspec → the array's ``ArrayPipeline.on_frame`` → publish the filtered
frame, then any alert edges → count. A timer thread calls ``on_tick`` for ``stale``
and refreshes the gauges. Bad input is counted and logged (rate-limited), never
raised.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import msgspec

from . import __version__
from .acceptance import FrameRejectedError
from .assembly import build_tracker
from .config import LoadedConfig
from .pipeline import ArrayPipeline, FrameOutcome
from .ratelimit import RateLimitedLog
from .telemetry import FrameCounts, Metrics
from .transport import Bus
from .wire import (
    RAW_DECODER,
    ActiveAlert,
    Alert,
    KeyExpressionError,
    RawFrame,
    ServiceState,
    alert_key,
    encode,
    liveliness_key,
    parse_stream_key,
    state_key,
    stream_key,
)

log = logging.getLogger("kf_service")

#: More (tracker, array) streams than this is a misbehaving publisher, not a theatre.
MAX_STREAMS = 4096
#: With ``MAX_STREAMS`` streams tracked, a new one replaces the one silent longest, if
#: it has been silent this long (s): a publisher that cycled through array names must
#: not lock new arrays out until a restart.
FORGET_AFTER_S = 60.0


@dataclass
class _Stream:
    pipeline: ArrayPipeline
    publish: Callable[[bytes], None]
    #: Its per-frame metrics, updated under ``lock``.
    counts: FrameCounts
    lock: threading.Lock = field(default_factory=threading.Lock)
    #: Taken out of the table (``Service._forget_one_silent``): a frame that fetched
    #: it just before starts a new stream instead.
    dropped: bool = False


class Service:
    """kf-service on an open bus.

    Args:
        loaded: the validated configuration.
        instance: this instance's name (liveliness and state keys).
        metrics: the metric families to record into.
    """

    def __init__(self, loaded: LoadedConfig, instance: str, metrics: Metrics) -> None:
        self.config = loaded.service
        self.digest = loaded.digest
        self.instance = instance
        self.prefix = self.config.zenoh.prefix
        self.metrics = metrics
        self._streams: dict[tuple[str, str], _Stream] = {}
        self._streams_lock = threading.Lock()
        self._bus: Bus | None = None
        self._accepting = False
        self._started_s = time.monotonic()
        self._log = RateLimitedLog(log)
        stale_s = self.config.alerts.stale_after_s
        #: How often the timer looks for stale streams: a fifth of the stale limit, and
        #: at least every 20 ms.
        self.tick_period_s = min(0.02, stale_s / 5.0)

    # -- life cycle ---------------------------------------------------------------------

    def attach(self, bus: Bus) -> None:
        """Subscribe to raw frames and declare the liveliness token and state queryable."""
        self._bus = bus
        self._accepting = True
        bus.subscribe(f"{self.prefix}/raw/**", self.on_raw)
        bus.queryable(state_key(self.prefix, self.instance), self.state_json)
        bus.liveliness_token(liveliness_key(self.prefix, self.instance))

    def stop_accepting(self) -> None:
        """Ignore samples from now on (the bus is about to close)."""
        self._accepting = False

    # -- the hot path -----------------------------------------------------------------------

    def on_raw(self, key: str, payload: bytes) -> None:
        """Zenoh callback for ``{prefix}/raw/**``: never raises."""
        arrival_ns = time.perf_counter_ns()
        if not self._accepting:
            return
        try:
            tracker, array = parse_stream_key(self.prefix, "raw", key)
            frame = RAW_DECODER.decode(payload)
        except (KeyExpressionError, msgspec.DecodeError) as exc:
            self.metrics.count_unassigned()
            self._reject(key, FrameRejectedError("malformed", str(exc)))
            return
        try:
            stream = self._streams.get((tracker, array))
            if stream is not None:
                with stream.lock:
                    if not stream.dropped:
                        stream.counts.received += 1
                        outcome = stream.pipeline.on_frame(frame, time.monotonic_ns())
                        self._emit(key, stream, frame, outcome, arrival_ns)
                        return
            # A new stream (or one dropped from the table a moment ago)
            self.metrics.count_unassigned()
            self._first_frame(key, tracker, array, frame, arrival_ns)
        except Exception:  # a bug must not take the theatre's tracking down with it
            self.metrics.internal_errors.inc()
            if self._log.warning("internal", f"{key}: error while processing a frame"):
                log.exception("internal error on %s", key)

    def _emit(
        self, key: str, stream: _Stream, frame: RawFrame, outcome: FrameOutcome, arrival_ns: int
    ) -> None:
        if outcome.rejected is not None:
            self._reject(key, outcome.rejected)
            return
        self.metrics.count_dropped(outcome.dropped)
        if outcome.restarted:
            self.metrics.stream_restarts.inc()
            log.info("%s: stream restarted at seq %d: filters re-initialised", key, frame.seq)
        if outcome.ignored_ids:
            self._log.warning(
                "unknown_fiducial",
                f"{key}: ids {outcome.ignored_ids} are not in the array's geometry: ignored",
            )
        assert outcome.filtered is not None
        t_pub_ns = time.time_ns()
        stream.publish(encode(msgspec.structs.replace(outcome.filtered, t_pub_ns=t_pub_ns)))
        counts = stream.counts
        counts.published += 1
        counts.processing.observe((time.perf_counter_ns() - arrival_ns) * 1e-9)
        counts.latency.observe((t_pub_ns - frame.t_ns) * 1e-9)
        self._publish_alerts(stream.pipeline, outcome.alerts)

    def _reject(self, key: str, rejected: FrameRejectedError) -> None:
        self.metrics.frames_rejected.labels(reason=rejected.reason).inc()
        self._log.warning(rejected.reason, f"{key}: {rejected.detail}")

    def _publish_alerts(self, pipeline: ArrayPipeline, alerts: list[Alert]) -> None:
        assert self._bus is not None
        for alert in alerts:
            if alert.active:
                self.metrics.alerts.labels(kind=alert.kind).inc()
            where = alert_key(
                self.prefix, pipeline.tracker_name, pipeline.array_name, alert.fiducial
            )
            self._bus.put(where, encode(alert))
            log.info(
                "%s alert %s %s%s: %s",
                "raised" if alert.active else "cleared",
                alert.kind,
                f"{pipeline.tracker_name}/{pipeline.array_name}",
                "" if alert.fiducial is None else f"/{alert.fiducial}",
                alert.message,
            )

    def _first_frame(
        self, key: str, tracker: str, array: str, frame: RawFrame, arrival_ns: int
    ) -> None:
        """A stream is created by its first *accepted* frame, never by garbage."""
        with self._streams_lock:
            stream = self._streams.get((tracker, array))
            if stream is None:
                if self._bus is None or (
                    len(self._streams) >= MAX_STREAMS and not self._forget_one_silent()
                ):
                    self._reject(key, FrameRejectedError("invalid", "too many streams"))
                    return
                config = self.config
                geometry = next((a for a in config.arrays if a.name == array), None)
                pipeline = ArrayPipeline(
                    tracker,
                    array,
                    config,
                    lambda ids: build_tracker(config, array, ids),
                    fixed_ids=list(geometry.fiducials) if geometry is not None else None,
                )
                outcome = pipeline.on_frame(frame, time.monotonic_ns())
                if outcome.rejected is not None:
                    self._reject(key, outcome.rejected)
                    return
                publish = self._bus.publisher(stream_key(self.prefix, "filtered", tracker, array))
                stream = _Stream(pipeline, publish, self.metrics.stream_counts())
                with stream.lock:
                    self._streams[(tracker, array)] = stream
                    log.info("tracking %s/%s", tracker, array)
                    self._emit(key, stream, frame, outcome, arrival_ns)
                return
        with stream.lock:  # another thread created it meanwhile
            self._emit(key, stream, frame, stream.pipeline.on_frame(frame, time.monotonic_ns()),
                       arrival_ns)  # fmt: skip

    def _forget_one_silent(self) -> bool:
        """Drop the stream silent longest if it has been silent ``FORGET_AFTER_S``,
        clearing its active alerts; whether one was dropped. (Under ``_streams_lock``.)"""
        now_ns = time.monotonic_ns()
        key, stream = min(
            self._streams.items(), key=lambda item: item[1].pipeline.last_arrival_ns or 0
        )
        silent_s = (now_ns - (stream.pipeline.last_arrival_ns or 0)) * 1e-9
        if silent_s < FORGET_AFTER_S:
            return False
        with stream.lock:
            del self._streams[key]
            stream.dropped = True
            self.metrics.retire_stream_counts(stream.counts)
            alerts = stream.pipeline.forget(f"stream dropped after {silent_s:.0f} s of silence")
            self._publish_alerts(stream.pipeline, alerts)
        log.info("forgot %s/%s: silent for %.0f s, making room", *key, silent_s)
        return True

    # -- the timer ---------------------------------------------------------------------------

    def tick(self) -> None:
        """Raise ``stale`` where a stream went silent; refresh the gauges. Never raises."""
        tracked = 0
        for stream in list(self._streams.values()):
            with stream.lock:  # publish under the lock: a frame's clear must not overtake
                try:
                    alerts = stream.pipeline.on_tick(time.monotonic_ns())
                    tracked += stream.pipeline.live_filters
                    if alerts and self._accepting:
                        self._publish_alerts(stream.pipeline, alerts)
                except Exception:  # as on_raw: one stream's bug must not stop the timer
                    self.metrics.internal_errors.inc()
                    if self._log.warning("internal", "error in the stale timer"):
                        log.exception("internal error in the stale timer")
        self.metrics.tracked_fiducials.set(tracked)
        self.metrics.arrays.set(len(self._streams))

    # -- the state queryable ------------------------------------------------------------------

    def state(self) -> ServiceState:
        """What a UI that joins late needs: streams, fiducial status, active alerts."""
        arrays, active = [], []
        for stream in list(self._streams.values()):
            with stream.lock:
                pipeline = stream.pipeline
                arrays.append(pipeline.state())
                active += [
                    ActiveAlert(tracker=pipeline.tracker_name, array=pipeline.array_name, alert=a)
                    for a in pipeline.active.values()
                ]
        return ServiceState(
            version=__version__,
            instance=self.instance,
            uptime_s=round(time.monotonic() - self._started_s, 3),
            config_digest=self.digest,
            arrays=arrays,
            active_alerts=active,
        )

    def state_json(self) -> bytes:
        """The state reply as JSON bytes."""
        return encode(self.state())


def run(service: Service, bus: Bus, stop: threading.Event) -> None:
    """Serve until ``stop`` is set, then stop accepting and close the bus."""
    service.attach(bus)
    log.info("ready: instance %s, subscribed to %s/raw/**", service.instance, service.prefix)
    try:
        while not stop.wait(service.tick_period_s):
            service.tick()
    finally:
        service.stop_accepting()
        bus.close()
        log.info("stopped")
