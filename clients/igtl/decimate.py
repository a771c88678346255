"""``--rate``: at most ``rate_hz`` frames per second per stream, always the newest.

A frame that arrives when its stream may send goes at once. One that arrives too soon
is held, replacing any frame held before it (the newest wins), and goes when the
stream may send again, unless a newer one arrives first. The allowed times advance by
one period from the previous one, not from the arrival, so that 200 fps decimated to
60 Hz gives 60 frames a second rather than every fourth frame (50 Hz); after a pause
the schedule starts again from the next frame, so a pause is never followed by a burst.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Generic, TypeVar

T = TypeVar("T")
K = TypeVar("K")


@dataclass
class _Slot(Generic[T]):
    next_ns: int
    held: T | None = None


@dataclass
class Decimator(Generic[K, T]):
    """Per-key rate limit with newest-wins holding. ``rate_hz`` None forwards everything.

    ``skipped`` counts the frames replaced while held (never sent).
    """

    rate_hz: float | None = None
    skipped: int = 0
    _slots: dict[K, _Slot[T]] = field(default_factory=dict)

    @property
    def period_ns(self) -> int:
        """The interval between two frames of a stream, ns (0 without a rate)."""
        return 0 if self.rate_hz is None else round(1e9 / self.rate_hz)

    def offer(self, key: K, item: T, now_ns: int) -> T | None:
        """``item`` if it goes now; None if it is held (or there is no rate, see above)."""
        period = self.period_ns
        if not period:
            return item
        slot = self._slots.get(key)
        if slot is None:
            self._slots[key] = _Slot(now_ns + period)
            return item
        if now_ns < slot.next_ns:
            if slot.held is not None:
                self.skipped += 1
            slot.held = item
            return None
        if slot.held is not None:  # a held frame older than this one is never sent
            self.skipped += 1
            slot.held = None
        self._advance(slot, now_ns)
        return item

    def _advance(self, slot: _Slot[T], now_ns: int) -> None:
        period = self.period_ns
        slot.next_ns = slot.next_ns + period if now_ns < slot.next_ns + period else now_ns + period

    def due(self, now_ns: int) -> list[T]:
        """The held items whose time has come (call at ``next_due_ns`` or later)."""
        out = []
        for slot in self._slots.values():
            if slot.held is not None and now_ns >= slot.next_ns:
                out.append(slot.held)
                slot.held = None
                self._advance(slot, now_ns)
        return out

    def next_due_ns(self) -> int | None:
        """When the earliest held item goes, or None if nothing is held."""
        times = [slot.next_ns for slot in self._slots.values() if slot.held is not None]
        return min(times) if times else None

    def forget(self, key: K) -> None:
        """Drop a key's schedule and held item."""
        self._slots.pop(key, None)
