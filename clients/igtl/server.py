"""The bridge's loop: one thread, one ``selectors`` wait, no polling.

The loop sleeps in ``select`` until a client connects, sends or becomes writable, or
the Zenoh callbacks wake it (``intake.Intake``), or a deadline comes: a frame held by
``--rate``, and, while clients are connected, a once-a-second check for stalled clients
and expired alerts. With no client connected and no alert it has no deadline at all.

Each wake-up drains the intake, decodes with the contract's own decoders, translates
(``translate.Translator``), decimates (``decimate.Decimator``) and writes each batch to
every client with one non-blocking ``send`` (``client.ClientConnection``).
"""

from __future__ import annotations

import logging
import selectors
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import msgspec

from kf_service.ratelimit import RateLimitedLog
from kf_service.wire import ALERT_DECODER, FILTERED_DECODER, KeyExpressionError, parse_stream_key

from .client import ClientConnection
from .decimate import Decimator
from .inbound import GarbageError
from .intake import Intake, Sample
from .messages import Outgoing
from .metrics import BridgeMetrics
from .streams import Stream, StreamGate
from .translate import Translator

log = logging.getLogger("kf_igtl")
#: How often stalled clients and expired alerts are looked for while clients are
#: connected, s.
HOUSEKEEPING_S = 1.0

Trace = Callable[[Outgoing, int], None]


@dataclass(frozen=True)
class BridgeOptions:
    """How the bridge behaves (the command line's ``--`` options).

    Attributes:
        prefix: the contract's key prefix.
        rate_hz: frames per second per stream at most (None: every frame).
        trackers: bridge only these trackers (empty: all).
        max_clients: clients served at once; more are closed on accept.
        stall_timeout_s: a client whose socket takes no byte for this long while
            messages wait is disconnected.
        max_events: alert messages a stalled client's queue holds.
    """

    prefix: str = "kf"
    rate_hz: float | None = None
    trackers: frozenset[str] = field(default_factory=frozenset)
    max_clients: int = 16
    stall_timeout_s: float = 10.0
    max_events: int = 256


def alert_stream(prefix: str, key: str) -> Stream:
    """(tracker, array) of ``{prefix}/alerts/{tracker}/{array}[/{fiducial}]``.

    Raises:
        KeyExpressionError: another shape.
    """
    head = f"{prefix}/alerts/"
    parts = key[len(head) :].split("/") if key.startswith(head) else []
    if len(parts) == 3:
        key = head + "/".join(parts[:2])
    return parse_stream_key(prefix, "alerts", key)


class Bridge:
    """The OpenIGTLink server of the bridge.

    Args:
        listener: a bound, listening TCP socket.
        intake: where the Zenoh callbacks file their samples.
        translator: contract messages to OpenIGTLink messages.
        metrics: the bridge's Prometheus families.
        options: see ``BridgeOptions``.
        trace: called with each message and the ``time.time_ns`` when it was written
            in full to a client (the latency benchmark).
    """

    def __init__(
        self,
        listener: socket.socket,
        intake: Intake,
        translator: Translator,
        metrics: BridgeMetrics,
        options: BridgeOptions,
        trace: Trace | None = None,
    ) -> None:
        listener.setblocking(False)
        self.listener = listener
        self.intake = intake
        self.translator = translator
        self.metrics = metrics
        self.options = options
        self.trace = trace
        self.decimator: Decimator[Stream, tuple[Stream, Sample]] = Decimator(options.rate_hz)
        self.clients: dict[int, ClientConnection] = {}
        self._selector = selectors.DefaultSelector()
        self._selector.register(listener, selectors.EVENT_READ, "listen")
        self._selector.register(intake.wake_socket, selectors.EVENT_READ, "wake")
        self._stopping = False
        self._next_housekeeping_s = 0.0
        self._superseded = 0
        self._gate = StreamGate(options.trackers)
        self._rate_log = RateLimitedLog(log, window_s=10.0)

    def stop(self) -> None:
        """Ask the loop to end (safe from a signal handler)."""
        self._stopping = True
        self.intake.wake()

    def run(self) -> None:
        """Serve until ``stop``; then close every client and the listener."""
        try:
            while not self._stopping:
                for key, mask in self._selector.select(self._timeout()):
                    self._event(key, mask)
                self._work()
        finally:
            for client in list(self.clients.values()):
                self._close(client)
            self._selector.close()
            self.listener.close()

    # -- waiting -------------------------------------------------------------------------

    def _timeout(self) -> float | None:
        deadlines = []
        due_ns = self.decimator.next_due_ns()
        if due_ns is not None:
            deadlines.append((due_ns - time.time_ns()) / 1e9)
        if self.clients:
            deadlines.append(self._next_housekeeping_s - time.monotonic())
        return max(0.0, min(deadlines)) if deadlines else None

    def _event(self, key: selectors.SelectorKey, mask: int) -> None:
        if key.data == "listen":
            self._accept()
        elif key.data == "wake":
            pass  # _work drains the intake
        else:
            client: ClientConnection = key.data
            if mask & selectors.EVENT_READ:
                self._receive(client)
            if mask & selectors.EVENT_WRITE and client.fileno() in self.clients:
                self._flush(client)

    # -- clients -------------------------------------------------------------------------

    def _accept(self) -> None:
        while True:
            try:
                sock, address = self.listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # out of file descriptors, say: try again later
                self._rate_log.warning("accept", f"cannot accept a client: {exc}")
                return
            peer = f"{address[0]}:{address[1]}"
            if len(self.clients) >= self.options.max_clients:
                sock.close()
                self.metrics.dropped.labels(reason="full").inc()
                self._rate_log.warning(
                    "full", f"refused {peer}: already {self.options.max_clients} clients"
                )
                continue
            client = ClientConnection(sock, peer, self.options.max_events)
            self.clients[client.fileno()] = client
            self._selector.register(client.sock, selectors.EVENT_READ, client)
            self.metrics.connections.inc()
            self.metrics.clients.set(len(self.clients))
            self.intake.frames_wanted = True
            self._next_housekeeping_s = time.monotonic() + HOUSEKEEPING_S
            log.info("client %s connected (%d now)", peer, len(self.clients))
            # the state of every array with alerts, so a new client need not wait for one
            now_ns = time.time_ns()
            snapshot = [self.translator.status(t, a, now_ns) for t, a in sorted(self._alerted())]
            if snapshot:
                self._send(client, snapshot)

    def _alerted(self) -> list[Stream]:
        return [s for s in self.translator.board.streams() if self._gate.served(s)]

    def _receive(self, client: ClientConnection) -> None:
        try:
            open_ = client.receive()
        except GarbageError as exc:
            self.metrics.garbage.labels(reason=exc.reason).inc()
            self.metrics.dropped.labels(reason="garbage").inc()
            self._rate_log.warning("garbage", f"client {client.peer} sent garbage ({exc}): "
                                   "disconnected")  # fmt: skip
            self._close(client)
            return
        if not open_:
            self.metrics.disconnects.inc()
            log.info("client %s disconnected", client.peer)
            self._close(client)

    def _close(self, client: ClientConnection) -> None:
        if self.clients.pop(client.fileno(), None) is None:
            return
        self._selector.unregister(client.sock)
        client.close()
        self.metrics.clients.set(len(self.clients))
        self.intake.frames_wanted = bool(self.clients)

    def _send(self, client: ClientConnection, messages: list[Outgoing]) -> None:
        was_waiting = client.wants_write
        before = (client.queue.replaced, client.queue.events_dropped)
        try:
            written = client.send(messages, time.monotonic())
        except OSError:
            self.metrics.disconnects.inc()
            log.info("client %s went away", client.peer)
            self._close(client)
            return
        self._account(client, written, before, was_waiting)

    def _flush(self, client: ClientConnection) -> None:
        before = (client.queue.replaced, client.queue.events_dropped)
        try:
            written = client.flush(time.monotonic())
        except OSError:
            self.metrics.disconnects.inc()
            self._close(client)
            return
        self._account(client, written, before, True)

    def _account(
        self,
        client: ClientConnection,
        written: list[Outgoing],
        before: tuple[int, int],
        was_waiting: bool,
    ) -> None:
        if written:
            sent_ns = time.time_ns()
            for message in written:
                self.metrics.sent.labels(type=message.type_name).inc()
                if message.arrival_ns:
                    self.metrics.latency.observe(max(0, sent_ns - message.arrival_ns) / 1e9)
                if self.trace is not None:
                    self.trace(message, sent_ns)
        replaced = client.queue.replaced - before[0]
        dropped = client.queue.events_dropped - before[1]
        if replaced:
            self.metrics.replaced.inc(replaced)
        if dropped:
            self.metrics.events_dropped.inc(dropped)
        if client.wants_write != was_waiting:
            events = selectors.EVENT_READ | (selectors.EVENT_WRITE if client.wants_write else 0)
            self._selector.modify(client.sock, events, client)

    def _broadcast(self, messages: list[Outgoing]) -> None:
        for client in list(self.clients.values()):
            self._send(client, messages)

    # -- the work of one wake-up -----------------------------------------------------------

    def _work(self) -> None:
        frames, alerts = self.intake.drain()
        superseded = self.intake.superseded
        if superseded != self._superseded:
            self.metrics.frames_skipped.inc(superseded - self._superseded)
            self._superseded = superseded
        for sample in alerts:
            self._alert(sample)
        now_ns = time.time_ns()
        for sample in frames:
            stream = self._frame_stream(sample[0])
            if stream is not None:
                offered = self.decimator.offer(stream, (stream, sample), now_ns)
                if offered is not None:
                    self._forward(*offered)
        for stream, sample in self.decimator.due(time.time_ns()):
            self._forward(stream, sample)
        skipped = self.decimator.skipped
        if skipped:
            self.metrics.frames_skipped.inc(skipped)
            self.decimator.skipped = 0
        if self.clients and time.monotonic() >= self._next_housekeeping_s:
            self._housekeeping()

    def _frame_stream(self, key: str) -> Stream | None:
        try:
            stream = parse_stream_key(self.options.prefix, "filtered", key)
        except KeyExpressionError as exc:
            self._undecodable("filtered", str(exc))
            return None
        return stream if self._gate.admits(stream) else None

    def _forward(self, stream: Stream, sample: Sample) -> None:
        key, payload, arrival_ns = sample
        try:
            frame = FILTERED_DECODER.decode(payload)
        except msgspec.DecodeError as exc:  # ValidationError is a DecodeError
            self._undecodable("filtered", f"{key}: {exc}")
            return
        messages = self.translator.frame(*stream, frame, arrival_ns)
        self.metrics.frames_forwarded.inc()
        self._broadcast(messages)

    def _alert(self, sample: Sample) -> None:
        key, payload, arrival_ns = sample
        try:
            stream = alert_stream(self.options.prefix, key)
            alert = ALERT_DECODER.decode(payload)
        except (KeyExpressionError, msgspec.DecodeError) as exc:
            self._undecodable("alerts", f"{key}: {exc}")
            return
        if not self._gate.admits(stream):
            return
        messages = self.translator.alert(*stream, alert, arrival_ns, time.monotonic())
        self._broadcast(messages)

    def _undecodable(self, stream: str, why: str) -> None:
        self.metrics.undecodable.labels(stream=stream).inc()
        self._rate_log.warning(f"undecodable-{stream}", f"ignored a {stream} sample: {why[:300]}")

    def _housekeeping(self) -> None:
        now_s = time.monotonic()
        self._next_housekeeping_s = now_s + HOUSEKEEPING_S
        for stream in self.translator.board.expire(now_s):
            if self._gate.served(stream):
                self._broadcast([self.translator.status(*stream, time.time_ns())])
        for client in list(self.clients.values()):
            since = client.progress_s
            if since is not None and now_s - since > self.options.stall_timeout_s:
                self.metrics.dropped.labels(reason="stalled").inc()
                self._rate_log.warning("stalled", f"client {client.peer} read nothing for "
                                       f"{now_s - since:.1f} s: disconnected")  # fmt: skip
                self._close(client)
