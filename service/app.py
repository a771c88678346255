"""The daemon's wiring: bus in, ingest, one worker, pipelines, bus out, metrics.

Two kinds of thread touch a frame, and only the first is Zenoh's:

* Zenoh's callback stamps the raw sample's arrival and files it in its stream's inbox
  (``ingest.Ingest``), replacing any frame still waiting there, and returns.
* The worker (``Service.serve``, the main thread) takes streams in turn and hands each
  frame to ``frames.FramePath``: shed if too old, else filtered and published. Between
  frames, at most every ``tick_period_s``, it raises ``stale`` and clears ``overload``,
  repeats active alerts every ``alerts.repeat_s`` (``stream_table``: only the streams
  due), answers state queries within their rate, drops evicted streams, decides whether
  this instance serves its shard (``serving``) and refreshes the gauges.

Every put the service makes is congestion control DROP, so no consumer can stall the
worker; only the worker touches a stream's pipeline, so no lock guards it. Bad input is
counted and logged (rate-limited), never raised.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from collections.abc import Callable
from functools import partial

from .acceptance import MAX_FRAME_RATE_HZ
from .config import LoadedConfig
from .frames import FramePath
from .ingest import Ingest
from .ratelimit import RateLimitedLog
from .serving import Serving
from .shard import EVERY_STREAM, Shard
from .state import ReplyBudget, service_state
from .streams import Stream
from .telemetry import Metrics
from .tool_intake import ToolIntake
from .tools import ToolBook
from .transport import Bus, QueryInbox
from .wire import RejectReason, ServiceState, encode, liveliness_key, state_key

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
        owns = shard.owns if shard.count > 1 else None
        self.frames = FramePath(
            config,
            instance,
            metrics,
            Ingest(
                self.prefix,
                metrics.stream_counts,
                metrics.unassigned,
                self._report_refused,
                config.limits.max_streams,
                round(config.limits.forget_after_s * 1e9),
                clock,
                owns=owns,
                min_interval_ns=round(1e9 / MAX_FRAME_RATE_HZ),
            ),
            ToolIntake(
                self.prefix,
                ToolBook(config.arrays, config.limits.max_streams),
                metrics,
                self._events,
                self._log,
                owns=owns,
            ),
            clock,
            self._log,
            self._events,
        )
        self.ingest = self.frames.ingest
        self.shard_role = Serving(self.prefix, instance, shard, standby)
        self.ingest.serving = False  # until the role says so (in attach)
        self._queries: QueryInbox | None = None
        self._started_ns = clock()
        stale_s = config.alerts.stale_after_s
        #: How often the worker looks for stale streams: a fifth of the stale limit, and
        #: at least every 20 ms.
        self.tick_period_s = min(0.02, stale_s / 5.0)
        self._next_gauges_ns = self._started_ns
        self._replies = ReplyBudget(config.limits.state_replies_per_s, self._started_ns)
        self._max_age_ns = round(config.overload.max_age_ms * 1e6)
        #: A pause of the worker longer than this makes it stand by before it publishes
        #: again (``_after_stall``), ns: half the lease, since others may declare it
        #: dead after the lease from its last keep-alive, up to a quarter lease before.
        self._stall_ns = config.zenoh.lease_ms * 500_000
        self._hold_ns = config.zenoh.lease_ms * 1_000_000
        self._stalls = 0

    def _report_refused(self, reason: RejectReason, key: str, detail: str) -> None:
        self.frames.report_refused(reason, key, detail)

    # -- life cycle ---------------------------------------------------------------------

    def attach(self, bus: Bus) -> None:
        """Subscribe to raw frames and tool definitions, declare the liveliness token
        and the state queryable, and learn whether to serve the shard."""
        self.frames.attach(bus)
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
        # (their trackers answer queries). Both wait in a queue for the worker.
        tools, intake = f"{self.prefix}/geometry/**", self.frames.intake
        bus.subscribe(tools, intake.heard, max_bytes=limit, on_oversize=intake.too_large)
        bus.ask(tools, intake.heard)
        bus.liveliness_token(liveliness_key(self.prefix, self.instance))
        self.shard_role.attach(bus)
        self._serve_or_step_down()

    def serve(self, stop: threading.Event) -> None:
        """The worker: frames in turn, the timer's work between them, until ``stop``."""
        next_tick_ns = self._clock()
        period_ns = round(self.tick_period_s * 1e9)
        while not stop.is_set():
            before_ns, stalls = self._clock(), self._stalls
            wait_s = max(0.0, (next_tick_ns - before_ns) * 1e-9)
            self.process(wait_s)  # (a pause while it waits is caught there)
            now_ns = self._clock()
            overrun_ns = now_ns - before_ns - round(wait_s * 1e9)
            if overrun_ns > self._stall_ns and stalls == self._stalls:
                self._after_stall(overrun_ns)  # paused while it worked
            if now_ns >= next_tick_ns:
                self.tick(now_ns)
                next_tick_ns = now_ns + period_ns
        self.ingest.close()

    def process(self, wait_s: float = 0.0) -> bool:
        """Process the next waiting frame, waiting up to ``wait_s`` for one; whether
        there was one. Never raises."""
        started_ns = self._clock()
        taken = self.ingest.take(wait_s)
        stalled_ns = self._clock() - started_ns - round(wait_s * 1e9)
        if stalled_ns > self._max_age_ns:  # the process was paused while it waited
            # What the socket held meanwhile comes in now, stamped late, for about as
            # long as the pause: judge those frames by their stream's cadence.
            self.frames.suspect_until_ns = self._clock() + stalled_ns
            if stalled_ns > self._stall_ns:  # long enough for a standby to take over
                self._guarded_call(partial(self._after_stall, stalled_ns))
        # Tool definitions before the frame: a tracker sends its tools first, and Zenoh
        # delivered them first (they may have come while the worker waited for this).
        if self.frames.intake.pending:
            self._guarded_call(self.frames.take_tools)
        if taken is None:
            return False
        if not self.ingest.serving:
            # Taken before the stall, and the instance stood down since: its stream is
            # forgotten and a standby may serve it now. Nothing of it is published here.
            return True
        try:
            self.frames.handle(taken)
        except Exception:  # a bug must not take the theatre's tracking down with it
            self.metrics.internal_errors.inc()
            key = taken.inbox.key
            if self._log.warning("internal", f"{key}: error while processing a frame"):
                log.exception("internal error on %s", key)
        return True

    # -- serving the shard --------------------------------------------------------------

    def _serve_or_step_down(self) -> None:
        """Begin or stop serving the shard, as the serving tokens say."""
        decision = self.shard_role.decide()
        if decision == "serve":
            self.ingest.serving = True
            self.metrics.serving.set(1)
            log.info("serving shard %s of the streams", self.shard_role.shard)
        elif decision == "step down":
            # Another instance began serving the shard after this one: it wins.
            self._stand_down()
            log.warning("stepped down: another instance serves shard %s", self.shard_role.shard)

    def _stand_down(self) -> None:
        """Publish nothing more: withdraw the alerts (clear edges: a UI must not keep a
        raise the serving instance never made) and forget the streams."""
        self.ingest.serving = False
        self.metrics.serving.set(0)
        for inbox in self.ingest.clear():
            self.frames.drop(inbox, "this instance no longer serves the stream")
        self.frames.table.clear()

    def _after_stall(self, stalled_ns: int) -> None:
        """The worker did not run for longer than half the lease (the process was
        paused, the host starved): others may have taken it for dead and a standby taken
        over. It stands by for a lease, learns who serves the shard, and serves again
        only if no other instance does (``Serving.hold``)."""
        log.warning("the worker did not run for %.1f s: standing by for %.1f s, then serving"
                    " shard %s again unless another instance does", stalled_ns * 1e-9,
                    self._hold_ns * 1e-9, self.shard_role.shard)  # fmt: skip
        self._stalls += 1
        if self.shard_role.hold(self._hold_ns):
            self._stand_down()

    # -- between frames ------------------------------------------------------------------

    def tick(self, now_ns: int) -> None:
        """Serve or step down, drop evicted streams, raise ``stale``, clear ``overload``,
        repeat alerts, answer queries, refresh the gauges. Never raises."""
        self._guarded_call(self._serve_or_step_down)
        for inbox in self.ingest.evictions():
            silent_s = (now_ns - inbox.last_arrival_ns) * 1e-9
            message = f"stream dropped after {silent_s:.1f} s of silence"
            self._guarded_call(partial(self.frames.drop, inbox, message))
            self._events.info("forgot", f"forgot {inbox.key}: silent for {silent_s:.1f} s")
        table = self.frames.table
        for stream, repeat in table.due(now_ns):
            self._guarded_call(partial(self._tick_stream, stream, now_ns, repeat))
        self._guarded_call(partial(self._answer_queries, now_ns))
        if now_ns >= self._next_gauges_ns:
            self._next_gauges_ns = now_ns + round(GAUGE_PERIOD_S * 1e9)
            self._refresh_gauges()

    def _tick_stream(self, stream: Stream, now_ns: int, repeat: bool) -> None:
        alerts = stream.pipeline.on_tick(now_ns)
        if repeat:
            alerts += stream.pipeline.repeats()
        self.frames.publish_alerts(stream, alerts)
        self.frames.table.ticked(stream)

    def _guarded_call(self, work: Callable[[], None]) -> None:
        try:
            work()
        except Exception:  # as for frames: one stream's bug must not stop the timer
            self.metrics.internal_errors.inc()
            if self._log.warning("internal", "error in the service's timer"):
                log.exception("internal error in the service's timer")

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
        streams = self.frames.table.values()
        self.metrics.tracked_fiducials.set(sum(s.pipeline.live_filters for s in streams))
        self.metrics.arrays.set(len(streams))
        self.metrics.open_publishers.set(sum(s.publish.open for s in streams))
        kinds = Counter(kind for s in streams for kind, _ in s.pipeline.active)
        self.metrics.set_active_alerts(dict(kinds))

    # -- the state reply ---------------------------------------------------------------

    def state(self) -> ServiceState:
        """The state reply now (``state.service_state``)."""
        return service_state(
            [s.pipeline for s in self.frames.table.values()],
            self.frames.intake.book,
            instance=self.instance,
            uptime_s=(self._clock() - self._started_ns) * 1e-9,
            config_digest=self.digest,
            max_arrays=self.config.limits.state_max_arrays,
            shard=str(self.shard_role.shard),
            serving_since_ns=self.shard_role.role.since_ns,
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
