"""The daemon's wiring: bus in, ingest, one worker, pipelines, bus out, metrics.

Two kinds of thread touch a frame, and only the first is Zenoh's:

* Zenoh's callback stamps the raw sample's arrival and files it in its stream's inbox
  (``ingest.Ingest``), replacing any frame still waiting there, and returns.
* The worker (``Service.run``, the main thread) takes streams in turn: a frame older
  than ``overload.max_age_ms`` is shed; otherwise it is decoded, given to the stream's
  ``ArrayPipeline``, and its filtered frame and alert edges are published, unless the
  step itself took the frame past its age bound. Between frames, at most every
  ``tick_period_s``, the worker raises ``stale`` and clears ``overload``, repeats active
  alerts every ``alerts.repeat_s``, answers state queries within their rate, drops
  evicted streams and refreshes the gauges.

Every put is congestion control DROP, so no consumer can stall the worker; only the
worker touches a stream's pipeline, so no lock guards it. Bad input is counted and
logged (rate-limited), never raised.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from collections.abc import Callable
from functools import partial

import msgspec

from .alert_out import AlertSender
from .config import LoadedConfig
from .ingest import Inbox, Ingest, Taken
from .pipeline import ArrayPipeline
from .ratelimit import RateLimitedLog
from .serving import Serving
from .shard import EVERY_STREAM, Shard
from .state import ReplyBudget, service_state
from .streams import Stream, StreamPublisher, new_pipeline
from .telemetry import Metrics, StreamCounts
from .tool_intake import ToolIntake
from .tools import ToolBook
from .transport import Bus, QueryInbox
from .wire import (
    RAW_DECODER,
    Alert,
    RejectReason,
    ServiceState,
    encode,
    liveliness_key,
    state_key,
    stream_key,
)

log = logging.getLogger("kf_service")

#: Queries on the state key held for the worker at most (Zenoh's ring drops the oldest).
QUERY_RING = 16
#: How often the gauges are refreshed, s.
GAUGE_PERIOD_S = 0.5
#: Lines per window (10 s) that a kind of normal event may log: alert edges, restarts,
#: new streams. A stream that restarts 10,000 times prints a handful of lines.
LOG_BURST = 20


class Service:
    """kf-service on an open bus.

    Args:
        loaded: the validated configuration.
        instance: this instance's name (liveliness and state keys, ``instance`` fields).
        metrics: the metric families to record into.
        clock: monotonic ns (the service's own clock for ages and silences).
        shard: the streams this instance serves (``--shard K/N``; all by default).
        standby: serve only while no other instance serves the shard (``--standby``).
    """

    def __init__(
        self,
        loaded: LoadedConfig,
        instance: str,
        metrics: Metrics,
        clock: Callable[[], int] = time.monotonic_ns,
        shard: Shard = EVERY_STREAM,
        standby: bool = False,
    ) -> None:
        config = self.config = loaded.service
        self.digest = loaded.digest
        self.instance = instance
        self.prefix = config.zenoh.prefix
        self.metrics = metrics
        self._clock = clock
        self._log = RateLimitedLog(log)
        self._events = RateLimitedLog(log, burst=LOG_BURST)
        self._max_age_ns = round(config.overload.max_age_ms * 1e6)
        self.ingest = Ingest(
            self.prefix,
            metrics.stream_counts,
            metrics.unassigned,
            self._refused,
            config.limits.max_streams,
            round(config.limits.forget_after_s * 1e9),
            clock,
            owns=shard.owns if shard.count > 1 else None,
        )
        self.serving = Serving(self.prefix, instance, shard, standby)
        self.ingest.serving = False  # until the role says so (at the first tick)
        self._streams: dict[str, Stream] = {}
        self._intake = ToolIntake(
            self.prefix,
            ToolBook(config.arrays, config.limits.max_streams),
            metrics,
            self._events,
            self._log,
        )
        self._bus: Bus | None = None
        self._alerts_out: AlertSender | None = None
        self._queries: QueryInbox | None = None
        self._started_ns = clock()
        stale_s = config.alerts.stale_after_s
        #: How often the worker looks for stale streams: a fifth of the stale limit, and
        #: at least every 20 ms.
        self.tick_period_s = min(0.02, stale_s / 5.0)
        self._next_repeat_ns = self._next_gauges_ns = self._started_ns
        self._replies = ReplyBudget(config.limits.state_replies_per_s, self._started_ns)

    # -- life cycle ---------------------------------------------------------------------

    def attach(self, bus: Bus) -> None:
        """Subscribe to raw frames and declare the liveliness token and state queryable."""
        self._bus = bus
        self._alerts_out = AlertSender(bus, self.prefix, self.metrics, self._events)
        limit = self.config.limits.max_payload_bytes
        bus.subscribe(
            f"{self.prefix}/raw/**",
            self.ingest.offer,
            max_bytes=limit,
            on_oversize=lambda key, size: self.ingest.refuse(
                key, "malformed", f"payload of {size} bytes (> {limit})"
            ),
        )
        self._queries = bus.query_inbox(state_key(self.prefix, self.instance), QUERY_RING)
        # Tool definitions: those published from now on, and those published before
        # (their trackers answer queries). Both wait in a small queue for the worker.
        tools = f"{self.prefix}/geometry/**"
        bus.subscribe(tools, self._intake.heard, max_bytes=limit)
        bus.ask(tools, self._intake.heard)
        bus.liveliness_token(liveliness_key(self.prefix, self.instance))
        self.serving.attach(bus)
        self._serve_or_step_down()

    def _serve_or_step_down(self) -> None:
        """Begin or stop serving the shard, as the serving tokens say."""
        decision = self.serving.decide()
        if decision == "serve":
            self.ingest.serving = True
            self.metrics.serving.set(1)
            log.info("serving shard %s of the streams", self.serving.shard)
        elif decision == "step down":
            # Another instance began serving the shard after this one: it wins. This
            # one's streams go silently (their alerts are the other's to publish now).
            self.ingest.serving = False
            self.metrics.serving.set(0)
            for inbox in self.ingest.clear():
                self.metrics.retire_stream_counts(inbox.counts)
                stream: Stream | None = inbox.stream
                if stream is not None:
                    stream.publish.close()
            self._streams.clear()
            log.warning("stepped down: another instance serves shard %s", self.serving.shard)

    def serve(self, stop: threading.Event) -> None:
        """The worker: frames in turn, the timer's work between them, until ``stop``."""
        next_tick_ns = self._clock()
        period_ns = round(self.tick_period_s * 1e9)
        while not stop.is_set():
            wait_s = max(0.0, (next_tick_ns - self._clock()) * 1e-9)
            self.process(wait_s)
            now_ns = self._clock()
            if now_ns >= next_tick_ns:
                self.tick(now_ns)
                next_tick_ns = now_ns + period_ns
        self.ingest.close()

    def process(self, wait_s: float = 0.0) -> bool:
        """Process the next waiting frame, waiting up to ``wait_s`` for one; whether
        there was one. Never raises."""
        taken = self.ingest.take(wait_s)
        # Tool definitions before the frame: a tracker sends its tools first, and Zenoh
        # delivered them first (they may have come while the worker waited for this).
        if self._intake.pending:
            self._take_tools()
        if taken is None:
            return False
        try:
            self._frame(taken)
        except Exception:  # a bug must not take the theatre's tracking down with it
            self.metrics.internal_errors.inc()
            key = taken.inbox.key
            if self._log.warning("internal", f"{key}: error while processing a frame"):
                log.exception("internal error on %s", key)
        return True

    # -- one frame ------------------------------------------------------------------------

    def _frame(self, taken: Taken) -> None:
        inbox, counts = taken.inbox, taken.inbox.counts
        stream: Stream | None = inbox.stream
        now_ns = self._clock()
        if stream is not None and taken.shed:
            stream.shed_pending += taken.shed
            self._publish_alerts(stream, stream.pipeline.on_shed(now_ns, taken.shed))
        if now_ns - taken.arrival_ns > self._max_age_ns:
            counts.shed_late += 1
            if stream is not None:
                stream.shed_pending += 1
                self._publish_alerts(stream, stream.pipeline.on_shed(now_ns, 1))
            return
        try:
            frame = RAW_DECODER.decode(taken.payload)
        except msgspec.DecodeError as exc:
            self._refused(counts, "malformed", inbox.key, str(exc))
            if stream is None:
                self._discard(inbox)
            return
        if stream is None:
            stream = self._new_stream(inbox)
        outcome = stream.pipeline.on_frame(frame, taken.arrival_ns, shed=stream.shed_pending)
        if outcome.rejected is not None:
            rejected = outcome.rejected
            self._refused(counts, rejected.reason, inbox.key, rejected.detail)
            if inbox.stream is None:
                self._discard(inbox)
            return
        if inbox.stream is None:  # its first accepted frame makes the stream
            inbox.stream = stream
            self._streams[inbox.key] = stream
            self._events.info("tracking", f"tracking {inbox.tracker}/{inbox.array}")
        stream.shed_pending = 0
        self.metrics.count_dropped(outcome.dropped)
        if outcome.restarted:
            self.metrics.stream_restarts.inc()
            self._events.info(
                "restart",
                f"{inbox.key}: stream restarted at seq {frame.seq}: filters re-initialised",
            )
        if outcome.ignored_ids:
            self._log.warning(
                "unknown_fiducial",
                f"{inbox.key}: ids {outcome.ignored_ids} are not in the array's geometry: ignored",
            )
        assert outcome.filtered is not None
        alerts = outcome.alerts
        t_pub_ns = time.time_ns()
        payload = encode(msgspec.structs.replace(outcome.filtered, t_pub_ns=t_pub_ns))
        # The age bound is checked at the last moment before the put.
        if self._clock() - taken.arrival_ns > self._max_age_ns:
            # The step itself took the frame past its bound: not published (the filter
            # keeps what it learned from it).
            counts.shed_late += 1
            alerts = alerts + stream.pipeline.on_shed(self._clock(), 1)
        else:
            stream.publish(payload)
            counts.published += 1
            counts.processing.observe((self._clock() - taken.arrival_ns) * 1e-9)
            counts.latency.observe((t_pub_ns - frame.t_ns) * 1e-9)
        self._publish_alerts(stream, alerts)

    def _new_stream(self, inbox: Inbox) -> Stream:
        """The state of a stream about to get its first frame (kept only if accepted)."""
        assert self._bus is not None
        publish = StreamPublisher(
            self._bus, stream_key(self.prefix, "filtered", inbox.tracker, inbox.array)
        )
        return Stream(self._pipeline(inbox.tracker, inbox.array), publish, inbox.counts)

    def _pipeline(self, tracker: str, array: str) -> ArrayPipeline:
        """A new pipeline for ``tracker/array``, with the geometry the tool book gives."""
        geometry, _source = self._intake.book.geometry(tracker, array)
        return new_pipeline(self.config, tracker, array, geometry, self.instance)

    def _take_tools(self) -> None:
        """Take the tool definitions heard; a stream whose geometry changes restarts."""
        for tracker, array in self._intake.take():
            stream = self._streams.get(stream_key(self.prefix, "raw", tracker, array))
            if stream is not None:
                self._publish_alerts(stream, stream.pipeline.forget("tool definition changed"))
                stream.pipeline = self._pipeline(tracker, array)
                stream.shed_pending = 0

    def _discard(self, inbox: Inbox) -> None:
        """Forget an inbox whose first frame was refused: garbage holds no place."""
        if self.ingest.discard(inbox):
            self.metrics.retire_stream_counts(inbox.counts)

    def _refused(self, counts: StreamCounts, reason: RejectReason, key: str, detail: str) -> None:
        self.metrics.count_rejected(counts, reason)
        self._log.warning(reason, f"{key[:200]}: {detail}")

    def _publish_alerts(self, stream: Stream, alerts: list[Alert]) -> None:
        if alerts:
            assert self._alerts_out is not None
            self._alerts_out.send(stream.pipeline, alerts)

    # -- between frames ------------------------------------------------------------------

    def tick(self, now_ns: int) -> None:
        """Raise ``stale``, clear ``overload``, repeat alerts, answer queries, drop
        evicted streams, refresh the gauges. Never raises."""
        self._guarded_call(self._serve_or_step_down)
        for inbox in self.ingest.evictions():
            self._guarded_call(partial(self._drop, inbox, now_ns))
        repeat = now_ns >= self._next_repeat_ns
        if repeat:
            self._next_repeat_ns = now_ns + round(self.config.alerts.repeat_s * 1e9)
        for stream in list(self._streams.values()):
            self._guarded_call(partial(self._tick_stream, stream, now_ns, repeat))
        self._guarded_call(partial(self._answer_queries, now_ns))
        if now_ns >= self._next_gauges_ns:
            self._next_gauges_ns = now_ns + round(GAUGE_PERIOD_S * 1e9)
            self._refresh_gauges()

    def _guarded_call(self, work: Callable[[], None]) -> None:
        try:
            work()
        except Exception:  # as for frames: one stream's bug must not stop the timer
            self.metrics.internal_errors.inc()
            if self._log.warning("internal", "error in the service's timer"):
                log.exception("internal error in the service's timer")

    def _tick_stream(self, stream: Stream, now_ns: int, repeat: bool) -> None:
        alerts = stream.pipeline.on_tick(now_ns)
        if repeat:
            alerts += stream.pipeline.repeats()
        self._publish_alerts(stream, alerts)

    def _drop(self, inbox: Inbox, now_ns: int) -> None:
        """Drop an evicted stream: clear its alerts, undeclare its publisher."""
        stream: Stream | None = inbox.stream
        self.metrics.retire_stream_counts(inbox.counts)
        if stream is None:
            return
        del self._streams[inbox.key]
        silent_s = (now_ns - inbox.last_arrival_ns) * 1e-9
        self._publish_alerts(
            stream, stream.pipeline.forget(f"stream dropped after {silent_s:.1f} s of silence")
        )
        stream.publish.close()
        self._events.info("forgot", f"forgot {inbox.key}: silent for {silent_s:.1f} s")

    def _answer_queries(self, now_ns: int) -> None:
        """Answer waiting state queries, at most ``limits.state_replies_per_s``."""
        assert self._queries is not None
        allowed = self._replies.allowance(now_ns)
        if allowed:
            answered = self._queries.answer(self.state_json, allowed)
            self._replies.spend(answered)
            if answered:
                self.metrics.state_replies.inc(answered)

    def _refresh_gauges(self) -> None:
        streams = list(self._streams.values())
        self.metrics.tracked_fiducials.set(sum(s.pipeline.live_filters for s in streams))
        self.metrics.arrays.set(len(streams))
        self.metrics.open_publishers.set(sum(s.publish.open for s in streams))
        kinds = Counter(kind for s in streams for kind, _ in s.pipeline.active)
        self.metrics.set_active_alerts(dict(kinds))

    # -- the state reply ---------------------------------------------------------------

    def state(self) -> ServiceState:
        """The state reply now (``state.service_state``)."""
        return service_state(
            [s.pipeline for s in self._streams.values()],
            self._intake.book,
            instance=self.instance,
            uptime_s=(self._clock() - self._started_ns) * 1e-9,
            config_digest=self.digest,
            max_arrays=self.config.limits.state_max_arrays,
            shard=str(self.serving.shard),
            serving_since_ns=self.serving.role.since_ns,
        )

    def state_json(self) -> bytes:
        """The state reply as JSON bytes."""
        return encode(self.state())


def run(service: Service, bus: Bus, stop: threading.Event) -> None:
    """Serve until ``stop`` is set, then stop accepting and close the bus."""
    service.attach(bus)
    log.info("ready: instance %s, subscribed to %s/raw/**", service.instance, service.prefix)
    try:
        service.serve(stop)
    finally:
        service.ingest.close()
        bus.close()
        log.info("stopped")
