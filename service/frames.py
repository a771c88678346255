"""One raw frame's way through the worker: shed or decode, its stream's pipeline, publish.

``FramePath.handle`` takes a frame the ingest kept (``ingest.Taken``). A frame older
than ``overload.max_age_ms`` at its turn is shed; otherwise it is decoded and given to
its stream's ``ArrayPipeline`` (a stream is made by its first accepted frame, never by
garbage), and its filtered frame is published unless the step itself took it past its
age bound. Every frame is counted once: published, rejected or shed.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

import msgspec

from .alert_out import AlertSender
from .config import ServiceConfig
from .core import FilterCache
from .ingest import Inbox, Ingest, Taken
from .pipeline import ArrayPipeline
from .ratelimit import RateLimitedLog
from .stream_table import StreamTable
from .streams import Stream, StreamPublisher, new_pipeline
from .telemetry import Metrics, StreamCounts
from .tool_intake import ToolIntake
from .transport import Bus
from .wire import RAW_DECODER, Alert, RejectReason, encode, stream_key

log = logging.getLogger("kf_service")


class FramePath:
    """The worker's handling of frames, and of the streams they make.

    Args:
        config: the service configuration.
        instance: the publishing instance's name.
        metrics: the metric families.
        ingest: where frames come from (and whose lock guards the rejection counts).
        intake: the tool definitions heard (each stream's geometry).
        clock: monotonic ns.
        warnings, events: rate-limited logs for bad input and for normal events.
    """

    def __init__(
        self,
        config: ServiceConfig,
        instance: str,
        metrics: Metrics,
        ingest: Ingest,
        intake: ToolIntake,
        clock: Callable[[], int],
        warnings: RateLimitedLog,
        events: RateLimitedLog,
    ) -> None:
        self.config = config
        self.instance = instance
        self.prefix = config.zenoh.prefix
        self.metrics = metrics
        self.ingest = ingest
        self.intake = intake
        self._clock = clock
        self._log = warnings
        self._events = events
        self._max_age_ns = round(config.overload.max_age_ms * 1e6)
        self.table = StreamTable(
            round(config.alerts.stale_after_s * 1e9), round(config.alerts.repeat_s * 1e9)
        )
        self._bus: Bus | None = None
        self._alerts_out: AlertSender | None = None
        #: What every stream's filters share: one budget of kept start-path steps for
        #: the instance (one per stream let 8 streams keep 8 × 16,000 steps, ~4 KB each).
        self.cache = FilterCache()
        #: Until then (the worker's clock), frames may be a paused socket's backlog.
        self.suspect_until_ns = 0

    def attach(self, bus: Bus) -> None:
        """Publish on ``bus`` from now on."""
        self._bus = bus
        self._alerts_out = AlertSender(bus, self.prefix, self.metrics, self._events)

    # -- one frame ------------------------------------------------------------------------

    def handle(self, taken: Taken) -> None:
        """Shed, reject, or filter and publish one frame."""
        inbox, counts = taken.inbox, taken.inbox.counts
        stream = inbox.stream
        if stream is not None and taken.shed:  # overtaken in the inbox (counted there)
            stream.shed_pending += taken.shed
            self._shed(stream, taken.shed)
        if self._clock() - taken.arrival_ns > self._max_age_ns:  # too old at its turn
            self._shed_late(inbox, stream)
            return
        try:
            frame = RAW_DECODER.decode(taken.payload)
        except msgspec.DecodeError as exc:
            self.refused(counts, "malformed", inbox.key, str(exc))
            if stream is None:
                self._discard(inbox)
            return
        if stream is None:
            stream = self._new_stream(inbox)
        elif self._clock() < self.suspect_until_ns and self._clock() - taken.arrival_ns + (
            stream.pipeline.waited_ns(frame, taken.arrival_ns)
        ) > self._max_age_ns:
            # Just after the process was paused, frames read from the socket were stamped
            # late: one that came later than its stream's cadence says waited outside the
            # service, and its age counts from when it should have come.
            self._shed_late(inbox, stream)
            return
        outcome = stream.pipeline.on_frame(frame, taken.arrival_ns, shed=stream.shed_pending)
        if outcome.rejected is not None:
            rejected = outcome.rejected
            self.refused(counts, rejected.reason, inbox.key, rejected.detail)
            if inbox.stream is None:
                self._discard(inbox)
            return
        if inbox.stream is None:  # its first accepted frame makes the stream
            inbox.stream = stream
            self.table.add(inbox.key, stream)
            self._events.info("tracking", f"tracking {inbox.tracker}/{inbox.array}")
        else:
            self.table.accepted(inbox.key, stream)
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
        t_pub_ns = time.time_ns()
        payload = encode(msgspec.structs.replace(outcome.filtered, t_pub_ns=t_pub_ns))
        # The age bound is checked at the last moment before the put.
        if self._clock() - taken.arrival_ns > self._max_age_ns:
            # The step itself took the frame past its bound: not published (the filter
            # keeps what it learned from it; it is not in the next seq gap).
            counts.shed_late += 1
            self._shed(stream, 1)
        else:
            stream.publish(payload)
            stream.pipeline.published()
            counts.published += 1
            counts.processing.observe((self._clock() - taken.arrival_ns) * 1e-9)
            counts.latency.observe((t_pub_ns - frame.t_ns) * 1e-9)
        self.publish_alerts(stream, outcome.alerts)

    def _shed_late(self, inbox: Inbox, stream: Stream | None) -> None:
        """A frame taken but too old to filter: shed, in the stream's next seq gap."""
        inbox.counts.shed_late += 1
        if stream is None:
            self._discard(inbox)  # a stream begins with a frame it filters
            return
        stream.shed_pending += 1
        self._shed(stream, 1)

    def _shed(self, stream: Stream, frames: int) -> None:
        """``frames`` of ``stream`` were shed now (counted by the caller): ``overload``."""
        self.table.shedding(stream.key, stream)
        self.publish_alerts(stream, stream.pipeline.on_shed(self._clock(), frames))

    # -- streams ------------------------------------------------------------------------

    def _new_stream(self, inbox: Inbox) -> Stream:
        """The state of a stream about to get its first frame (kept only if accepted)."""
        assert self._bus is not None
        publish = StreamPublisher(
            self._bus, stream_key(self.prefix, "filtered", inbox.tracker, inbox.array)
        )
        return Stream(inbox.key, self.pipeline(inbox.tracker, inbox.array), publish)

    def pipeline(self, tracker: str, array: str) -> ArrayPipeline:
        """A new pipeline for ``tracker/array``, with the geometry the tool book gives."""
        geometry, _source = self.intake.book.geometry(tracker, array)
        return new_pipeline(self.config, tracker, array, geometry, self.instance, self.cache)

    def take_tools(self) -> None:
        """Take the tool definitions heard; a stream whose geometry changes restarts."""
        for tracker, array in self.intake.take():
            stream = self.table.get(stream_key(self.prefix, "raw", tracker, array))
            if stream is not None:
                self.publish_alerts(stream, stream.pipeline.forget("tool definition changed"))
                stream.pipeline = self.pipeline(tracker, array)
                stream.shed_pending = 0

    def drop(self, inbox: Inbox, message: str) -> None:
        """Forget an inbox taken out of the ingest (its counts retired) and its stream:
        its alerts cleared with ``message``, its publisher undeclared."""
        self.metrics.retire_stream_counts(inbox.counts)
        stream = inbox.stream
        if stream is None:
            return
        self.table.remove(inbox.key, stream)  # (not if the key came back as a new one)
        self.publish_alerts(stream, stream.pipeline.forget(message))
        stream.publish.close()

    def _discard(self, inbox: Inbox) -> None:
        """Forget an inbox that made no stream: garbage, or shed, holds no place."""
        if self.ingest.discard(inbox):
            self.metrics.retire_stream_counts(inbox.counts)

    def refused(self, counts: StreamCounts, reason: RejectReason, key: str, detail: str) -> None:
        """A frame the worker refused: its stream's count, the metric, the log."""
        self.ingest.count_rejected(counts)
        self.report_refused(reason, key, detail)

    def report_refused(self, reason: RejectReason, key: str, detail: str) -> None:
        """The metric and the (rate-limited) log of a refused frame."""
        self.metrics.frames_rejected.labels(reason=reason).inc()
        self._log.warning(reason, f"{key[:200]}: {detail}")

    def publish_alerts(self, stream: Stream, alerts: list[Alert]) -> None:
        """Put ``alerts`` of ``stream``, and schedule its active ones' repetition."""
        if alerts:
            assert self._alerts_out is not None
            self._alerts_out.send(stream.pipeline, alerts)
            self.table.alerting(stream.key, stream, self._clock())
