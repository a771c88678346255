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

    @property
    def serving(self) -> bool:
        """Whether this instance serves its shard now."""
        return self.role.since_ns is not None

    def attach(self, bus: Bus) -> None:
        """Learn the shard's serving tokens (those present now first, so that a standby
        does not serve for a moment beside an active instance), then watch them."""
        self._bus = bus
        pattern = tokens_of(self.prefix, self.shard)
        for key in bus.alive(pattern, timeout_s=0.5):
            self.role.heard(key, True)
        bus.watch_liveliness(pattern, lambda key, alive: self._changes.append((key, alive)))

    def decide(self) -> str | None:
        """``"serve"``, ``"step down"`` or None (see ``ShardRole.decide``); declares or
        undeclares this instance's serving token accordingly. On the worker's thread."""
        while self._changes:
            self.role.heard(*self._changes.popleft())
        decision = self.role.decide(time.time_ns())
        if decision == "serve":
            assert self._bus is not None and self.role.since_ns is not None
            key = token_key(self.prefix, self.instance, self.shard, self.role.since_ns)
            self._undeclare = self._bus.liveliness_token(key)
        elif decision == "step down" and self._undeclare is not None:
            self._undeclare()
            self._undeclare = None
        return decision
