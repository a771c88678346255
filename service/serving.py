"""Whether this instance serves its shard now: the bus side of ``shard.ShardRole``.

It declares the shard's serving token while this instance serves, watches the other
instances' tokens of the same shard (their changes arrive on Zenoh's thread and wait in
a queue for the worker), and tells the worker when to begin or stop serving.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable

from .shard import Shard, ShardRole, token_key, tokens_of
from .transport import Bus

#: Token changes waiting for the worker at most (a few per instance: rare).
_CHANGES = 1024


class Serving:
    """The serving state of one instance for its shard.

    Args:
        prefix: the key prefix.
        instance: this instance's name.
        shard: its shard.
        standby: start as a standby.
    """

    def __init__(self, prefix: str, instance: str, shard: Shard, standby: bool) -> None:
        self.prefix = prefix
        self.instance = instance
        self.shard = shard
        self.role = ShardRole(instance, standby)
        self._changes: deque[tuple[str, bool]] = deque(maxlen=_CHANGES)
        self._bus: Bus | None = None
        self._undeclare: Callable[[], None] | None = None
        #: Serve again no sooner than this (ns since the epoch), after a stall.
        self._hold_until_ns = 0

    def attach(self, bus: Bus) -> None:
        """Learn the shard's serving tokens (those present now first, so that a standby
        does not serve for a moment beside an active instance), then watch them."""
        self._bus = bus
        self.resync()
        pattern = tokens_of(self.prefix, self.shard)
        bus.watch_liveliness(pattern, lambda key, alive: self._changes.append((key, alive)))

    def resync(self) -> None:
        """Ask which serving tokens of the shard exist now (blocks up to 0.5 s)."""
        assert self._bus is not None
        self._changes.clear()
        self.role.others.clear()
        for key in self._bus.alive(tokens_of(self.prefix, self.shard), timeout_s=0.5):
            self.role.heard(key, True)

    def hold(self, hold_ns: int) -> bool:
        """After a stall longer than the lease: stop serving (if it did: True) and stand
        by for ``hold_ns`` before serving again, whatever the tokens say meanwhile.

        While this process was paused its links may have been closed as dead and a
        standby have taken over; its links come back only after it resumes, and with
        them the news. Serving at once would publish beside that standby until then.
        """
        was_serving = self.role.since_ns is not None
        if self._undeclare is not None:
            self._undeclare()
            self._undeclare = None
        self.role.since_ns = None
        self.role.standby = True
        self._hold_until_ns = time.time_ns() + hold_ns
        return was_serving

    def decide(self) -> str | None:
        """``"serve"``, ``"step down"`` or None (see ``ShardRole.decide``); declares or
        undeclares this instance's serving token accordingly. On the worker's thread."""
        while self._changes:
            self.role.heard(*self._changes.popleft())
        now_ns = time.time_ns()
        if now_ns < self._hold_until_ns:
            return None
        decision = self.role.decide(now_ns)
        if decision == "serve":
            assert self._bus is not None and self.role.since_ns is not None
            key = token_key(self.prefix, self.instance, self.shard, self.role.since_ns)
            self._undeclare = self._bus.liveliness_token(key)
        elif decision == "step down" and self._undeclare is not None:
            self._undeclare()
            self._undeclare = None
        return decision
