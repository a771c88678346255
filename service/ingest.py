"""The cheap first step of a raw frame: stamp its arrival, keep the newest per stream.

Zenoh's callback calls ``Ingest.offer`` and returns at once, so that no backlog builds up
in Zenoh's buffers or in TCP, where nobody could see or bound its age. Each (tracker,
array) stream has an ``Inbox`` holding at most one frame: a newer frame replaces the one
waiting, which is *shed* (counted; the newest wins). The service's worker takes the
streams that have a frame, one at a time, in the order they got one (``take``), so an
array that floods replaces only its own frames and never delays another's by more than
one frame of each.

A stream is taken at most once every ``min_interval_ns`` (the contract's fastest frame
rate, 1000 fps): a frame that comes sooner after the last one taken waits in its inbox,
parked, where a newer one still replaces it. So an array that floods sheds its own
frames and costs the worker no more than an array at 1000 fps; the others wait for it
no longer than for such an array.

The table of inboxes is bounded (``max_streams``): a new stream takes the place of the
one silent longest if that one has been silent ``forget_after_ns``; the worker is told
(``evictions``) so that it drops the stream's state too. Inboxes are kept in order of
their last arrival, so that one is found in O(1).

No decoding happens here (the worker does it), and nothing here waits for anything but
its own short lock.
"""

from __future__ import annotations

import heapq
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from typing import TYPE_CHECKING, NamedTuple

from .telemetry import StreamCounts
from .wire import KeyExpressionError, RejectReason, parse_stream_key

if TYPE_CHECKING:  # the worker's record of a stream, kept here for it
    from .streams import Stream

#: ``reject(reason, key, detail)``: what to do of a frame refused (the metric by reason,
#: the log); its stream's count is already taken, under the ingest's lock.
Reject = Callable[[RejectReason, str, str], None]
#: Keys of other shards' streams remembered at most (each costs a parse and a hash once).
FOREIGN_KEYS = 65_536


class Inbox:
    """One stream's waiting frame and its counts (fields guarded by the ingest's lock,
    except ``stream``, which only the worker touches)."""

    __slots__ = (
        "array",
        "arrival_ns",
        "counts",
        "evicted",
        "key",
        "last_arrival_ns",
        "not_before_ns",
        "parked",
        "payload",
        "queued",
        "shed_waiting",
        "stream",
        "tracker",
    )  # fmt: skip

    def __init__(self, key: str, tracker: str, array: str, counts: StreamCounts) -> None:
        self.key = key
        self.tracker = tracker
        self.array = array
        self.counts = counts
        #: The frame waiting for its turn and its arrival (monotonic ns), or None.
        self.payload: bytes | None = None
        self.arrival_ns = 0
        #: Arrival of the newest frame received, accepted or not, ns.
        self.last_arrival_ns = 0
        #: Frames replaced since the worker last took one.
        self.shed_waiting = 0
        #: In the ready queue.
        self.queued = False
        #: Not to be taken before this (monotonic ns): the stream's rate cap.
        self.not_before_ns = 0
        #: Its frame waits for ``not_before_ns`` among the parked ones.
        self.parked = False
        #: Taken out of the table to make room; the worker drops its stream.
        self.evicted = False
        #: The worker's state of this stream (None until its first accepted frame).
        self.stream: Stream | None = None


class Taken(NamedTuple):
    """A frame the worker took: its stream, bytes, arrival (monotonic ns) and how many
    frames of the stream were replaced (shed) since the previous one taken."""

    inbox: Inbox
    payload: bytes
    arrival_ns: int
    shed: int


class Ingest:
    """Newest-wins inboxes of the raw streams under ``{prefix}/raw/**``.

    Args:
        prefix: the key prefix.
        new_counts: makes the counts of a new stream (tracker, array) -> StreamCounts.
        unassigned: the counts of frames that belong to no stream.
        reject: reports a frame refused here (malformed key, full table, oversize
            payload) once its stream's count is taken; called outside the lock.
        max_streams: inboxes kept at most.
        forget_after_ns: silence after which an inbox may give its place to a new one.
        clock: monotonic ns (injected so that unit tests need not sleep).
        owns: whether a (tracker, array) is this instance's (its shard); frames of the
            other shards' streams are ignored, not counted.
        min_interval_ns: a stream is taken at most this often, ns (0: no cap).
    """

    def __init__(
        self,
        prefix: str,
        new_counts: Callable[[str, str], StreamCounts],
        unassigned: StreamCounts,
        reject: Reject,
        max_streams: int,
        forget_after_ns: int,
        clock: Callable[[], int] = time.monotonic_ns,
        owns: Callable[[str, str], bool] | None = None,
        min_interval_ns: int = 0,
    ) -> None:
        self._prefix = prefix
        self._new_counts = new_counts
        self._unassigned = unassigned
        self._reject = reject
        self._max_streams = max_streams
        self._forget_after_ns = forget_after_ns
        self._clock = clock
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._inboxes: OrderedDict[str, Inbox] = OrderedDict()
        self._ready: deque[Inbox] = deque()
        self._evicted: list[Inbox] = []
        self._min_interval_ns = min_interval_ns
        #: (not before, order, inbox) of the parked inboxes, soonest first.
        self._parked: list[tuple[int, int, Inbox]] = []
        self._parked_order = 0
        self._owns = owns
        #: Keys of other shards' streams seen (bounded: cleared when full).
        self._foreign: set[str] = set()
        self.accepting = True
        #: Frames are filed only while this instance serves its shard (a standby's
        #: ingest files nothing, and counts nothing).
        self.serving = True

    # -- Zenoh's threads ------------------------------------------------------------------

    def offer(self, key: str, payload: bytes) -> None:
        """File one raw sample (Zenoh's callback): never raises, never waits."""
        arrival_ns = self._clock()
        refused: tuple[RejectReason, str] | None = None
        with self._lock:
            if not (self.accepting and self.serving) or key in self._foreign:
                return
            inbox = self._inboxes.get(key)
            if inbox is not None:
                self._inboxes.move_to_end(key)
            else:
                inbox, refused = self._new_inbox(key, arrival_ns)
            if inbox is not None:
                inbox.counts.received += 1
                inbox.last_arrival_ns = arrival_ns
                if inbox.payload is not None:  # the waiting frame is shed: the newest wins
                    inbox.shed_waiting += 1
                    inbox.counts.shed_replaced += 1
                inbox.payload, inbox.arrival_ns = payload, arrival_ns
                if inbox.queued or inbox.parked:
                    pass  # it waits already: the newer frame has its place
                elif arrival_ns < inbox.not_before_ns:  # faster than the cap: it waits
                    inbox.parked = True
                    self._parked_order += 1
                    entry = (inbox.not_before_ns, self._parked_order, inbox)
                    heapq.heappush(self._parked, entry)
                    self._wake.notify()  # the worker's wait ends in time for it
                else:
                    inbox.queued = True
                    self._ready.append(inbox)
                    self._wake.notify()
        if refused is not None:
            self._reject(refused[0], key, refused[1])

    def refuse(self, key: str, reason: RejectReason, detail: str) -> None:
        """Count a sample refused before it was copied (e.g. too large) against its
        stream if it has one, else as unassigned (another shard's: ignored)."""
        with self._lock:
            if not (self.accepting and self.serving) or key in self._foreign:
                return
            inbox = self._inboxes.get(key)
            if inbox is None and self._owns is not None:
                try:
                    if not self._owns(*parse_stream_key(self._prefix, "raw", key)):
                        return
                except KeyExpressionError:
                    pass  # malformed: counted as unassigned below
            counts = self._unassigned if inbox is None else inbox.counts
            counts.received += 1
            counts.rejected += 1
        self._reject(reason, key, detail)

    def count_rejected(self, counts: StreamCounts) -> None:
        """One more frame of ``counts``' stream rejected (the worker's refusals: counted
        under the same lock as the ones refused here, which Zenoh's threads count)."""
        with self._lock:
            counts.rejected += 1

    def _new_inbox(
        self, key: str, arrival_ns: int
    ) -> tuple[Inbox | None, tuple[RejectReason, str] | None]:
        """A new inbox for ``key`` (under the lock), or None with why it was refused (its
        count taken) or None, None for another shard's key."""
        try:
            tracker, array = parse_stream_key(self._prefix, "raw", key)
        except KeyExpressionError as exc:
            self._unassigned.received += 1
            self._unassigned.rejected += 1
            return None, ("malformed", str(exc))
        if self._owns is not None and not self._owns(tracker, array):
            if len(self._foreign) >= FOREIGN_KEYS:
                self._foreign.clear()
            self._foreign.add(key)  # another shard's: ignored, not counted
            return None, None
        if len(self._inboxes) >= self._max_streams:
            oldest = next(iter(self._inboxes.values()))
            if arrival_ns - oldest.last_arrival_ns < self._forget_after_ns:
                self._unassigned.received += 1
                self._unassigned.rejected += 1
                return None, ("invalid", "too many streams")
            del self._inboxes[oldest.key]
            oldest.evicted = True
            if oldest.payload is not None:  # received, never to be published: shed
                oldest.counts.shed_replaced += 1
                oldest.payload = None
            self._evicted.append(oldest)
        inbox = Inbox(key, tracker, array, self._new_counts(tracker, array))
        self._inboxes[key] = inbox
        return inbox, None

    # -- the worker --------------------------------------------------------------------

    def take(self, timeout_s: float) -> Taken | None:
        """The next stream's waiting frame, waiting up to ``timeout_s`` for one."""
        with self._lock:
            self._unpark(self._clock())
            if not self._ready and timeout_s > 0:
                if self._parked:  # wake in time for the first parked frame
                    due_s = (self._parked[0][0] - self._clock()) * 1e-9
                    timeout_s = min(timeout_s, max(due_s, 0.0))
                self._wake.wait(timeout_s)
                self._unpark(self._clock())
            while self._ready:
                inbox = self._ready.popleft()
                inbox.queued = False
                payload = inbox.payload
                if payload is None:  # evicted meanwhile
                    continue
                shed, inbox.shed_waiting, inbox.payload = inbox.shed_waiting, 0, None
                inbox.not_before_ns = self._clock() + self._min_interval_ns
                return Taken(inbox, payload, inbox.arrival_ns, shed)
        return None

    def _unpark(self, now_ns: int) -> None:
        """Queue the parked inboxes whose time has come (under the lock)."""
        parked = self._parked
        while parked and parked[0][0] <= now_ns:
            _, _, inbox = heapq.heappop(parked)
            inbox.parked = False
            if inbox.payload is not None and not inbox.queued:
                inbox.queued = True
                self._ready.append(inbox)

    def clear(self) -> list[Inbox]:
        """Empty the table (this instance stopped serving its shard); the inboxes it held.

        A frame still waiting is counted shed: it was received and is not published.
        """
        with self._lock:
            inboxes = list(self._inboxes.values())
            self._inboxes.clear()
            self._ready.clear()
            self._parked.clear()
            for inbox in inboxes:
                if inbox.payload is not None:
                    inbox.counts.shed_replaced += 1
                inbox.evicted, inbox.payload = True, None
            inboxes += self._evicted
            self._evicted = []
        return inboxes

    def evictions(self) -> list[Inbox]:
        """The inboxes taken out of the table since the last call (their streams must go)."""
        with self._lock:
            evicted, self._evicted = self._evicted, []
        return evicted

    def discard(self, inbox: Inbox) -> bool:
        """Remove ``inbox`` if nothing waits in it (a stream whose first frame was
        refused: garbage never holds a place); True if it was removed."""
        with self._lock:
            if inbox.payload is not None or inbox.evicted:
                return False
            if self._inboxes.get(inbox.key) is inbox:
                del self._inboxes[inbox.key]
            inbox.evicted = True
        return True

    def inboxes(self) -> list[Inbox]:
        """Every inbox now, oldest last arrival first (a copy)."""
        with self._lock:
            return list(self._inboxes.values())

    def close(self) -> None:
        """Take no more frames (the bus is about to close)."""
        with self._lock:
            self.accepting = False
            self._wake.notify_all()
