"""One client's messages waiting to be written: bounded, the newest state wins.

While a client reads as fast as the bridge writes, nothing waits here: each batch goes
straight to its socket. When it falls behind (its socket is full), what it has not been
sent yet waits here, at most one message per device name for states (a newer pose
replaces the one waiting: a stale pose is worth nothing) and at most ``max_events``
alert messages, which are all sent unless that many pile up (the oldest go first).
Memory per client is therefore bounded whatever the client does.
"""

from __future__ import annotations

from collections import deque

from .messages import Outgoing


class SendQueue:
    """What one client has not been sent yet.

    Attributes:
        replaced: states replaced by a newer one before being sent.
        events_dropped: events dropped because ``max_events`` were waiting.
    """

    def __init__(self, max_events: int = 256) -> None:
        self._states: dict[str, Outgoing] = {}
        self._events: deque[Outgoing] = deque()
        self._max_events = max_events
        self.replaced = 0
        self.events_dropped = 0

    def put(self, message: Outgoing) -> None:
        """Queue ``message`` (replacing a waiting state of the same device name)."""
        if message.coalesce:
            if self._states.pop(message.device, None) is not None:
                self.replaced += 1
            self._states[message.device] = message  # last: the order of arrival is kept
        else:
            if len(self._events) >= self._max_events:
                self._events.popleft()
                self.events_dropped += 1
            self._events.append(message)

    def take(self) -> list[Outgoing]:
        """Everything waiting, events first (an alert's STRING before its STATUS)."""
        out = [*self._events, *self._states.values()]
        self._events.clear()
        self._states.clear()
        return out

    def __len__(self) -> int:
        return len(self._events) + len(self._states)
