"""The worker's streams, and which of them its timer must look at now.

The timer runs every few ms; with thousands of streams (``limits.max_streams``) it must
not visit them all each time. A stream needs the timer for three reasons only:

* it may fall silent (``stale``): the streams not stale yet are kept in the order of
  their last accepted frame, so the silent ones are at the front;
* it has shed frames (``overload`` clears a second after the last): a set of them;
* it has active alerts to repeat: a heap of when each repeats next.

So a tick costs what is due, not the size of the table.
"""

from __future__ import annotations

import heapq
from collections import OrderedDict

from .streams import Stream


class StreamTable:
    """The streams by raw key, with the timer's three schedules.

    Args:
        stale_after_ns: silence after which a stream's ``stale`` is due, ns.
        repeat_ns: the period of an active alert's repetition, ns.
    """

    def __init__(self, stale_after_ns: int, repeat_ns: int) -> None:
        self._stale_after_ns = stale_after_ns
        self._repeat_ns = repeat_ns
        self._streams: dict[str, Stream] = {}
        #: Streams not stale, oldest accepted frame first.
        self._fresh: OrderedDict[str, Stream] = OrderedDict()
        #: Streams that shed since their last ``overload`` clear.
        self._shedding: dict[str, Stream] = {}
        #: (when, order, key): a stream's next repetition; stale entries are skipped.
        self._repeats: list[tuple[int, int, str]] = []
        self._scheduled: dict[str, int] = {}
        self._order = 0

    def __len__(self) -> int:
        return len(self._streams)

    def get(self, key: str) -> Stream | None:
        """The stream of ``key``, if tracked."""
        return self._streams.get(key)

    def values(self) -> list[Stream]:
        """Every stream (a copy of the list)."""
        return list(self._streams.values())

    def add(self, key: str, stream: Stream) -> None:
        """A new stream: its first frame was just accepted."""
        self._streams[key] = stream
        self._fresh[key] = stream

    def remove(self, key: str, stream: Stream) -> bool:
        """Forget ``stream`` if it is still the one of ``key`` (a key may come back as a
        new stream); whether it was."""
        if self._streams.get(key) is not stream:
            return False
        del self._streams[key]
        self._fresh.pop(key, None)
        self._shedding.pop(key, None)
        self._scheduled.pop(key, None)
        return True

    def clear(self) -> None:
        """Forget every stream."""
        self._streams.clear()
        self._fresh.clear()
        self._shedding.clear()
        self._repeats.clear()
        self._scheduled.clear()

    def accepted(self, key: str, stream: Stream) -> None:
        """A frame of ``stream`` was accepted now: it is the newest of the fresh ones."""
        self._fresh[key] = stream
        self._fresh.move_to_end(key)

    def shedding(self, key: str, stream: Stream) -> None:
        """``stream`` shed frames: the timer clears its ``overload`` later."""
        self._shedding[key] = stream

    def alerting(self, key: str, stream: Stream, now_ns: int) -> None:
        """``stream`` may have active alerts now: schedule their repetition a period on
        (at most one schedule per stream)."""
        if key in self._scheduled or not stream.pipeline.active:
            return
        self._schedule(key, now_ns + self._repeat_ns)

    def _schedule(self, key: str, when_ns: int) -> None:
        self._order += 1
        self._scheduled[key] = self._order
        heapq.heappush(self._repeats, (when_ns, self._order, key))

    def due(self, now_ns: int) -> list[tuple[Stream, bool]]:
        """The streams the timer must look at now, each once, with whether its active
        alerts are due for repetition. Streams found silent leave the fresh order (the
        tick raises their ``stale``; their next accepted frame puts them back)."""
        due: dict[str, bool] = {}
        while self._fresh:
            key, stream = next(iter(self._fresh.items()))
            last = stream.pipeline.last_arrival_ns
            if last is not None and now_ns - last < self._stale_after_ns:
                break
            del self._fresh[key]
            due[key] = False
        for key in self._shedding:
            due.setdefault(key, False)
        while self._repeats and self._repeats[0][0] <= now_ns:
            when_ns, order, key = heapq.heappop(self._repeats)
            if self._scheduled.get(key) != order:
                continue  # forgotten or rescheduled since
            del self._scheduled[key]
            repeating = self._streams.get(key)
            if repeating is not None and repeating.pipeline.active:
                # The next one a period on, from when this one was due (no drift).
                late = (now_ns - when_ns) // self._repeat_ns
                self._schedule(key, when_ns + (late + 1) * self._repeat_ns)
                due[key] = True
        # (A key forgotten meanwhile is skipped: the tick must never raise.)
        return [(self._streams[key], r) for key, r in due.items() if key in self._streams]

    def ticked(self, stream: Stream) -> None:
        """The timer looked at ``stream``: it leaves the shedding set once its
        ``overload`` is clear."""
        if not stream.pipeline.shedding:
            self._shedding.pop(stream.key, None)
