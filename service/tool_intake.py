"""Tool definitions as the service hears them: queued on Zenoh's thread, judged on the
worker's (``tools.ToolBook``), counted and logged (rate-limited)."""

from __future__ import annotations

from collections import deque

from .ratelimit import RateLimitedLog
from .telemetry import Metrics
from .tools import ToolBook
from .wire import KeyExpressionError, parse_stream_key

#: Definitions waiting for the worker at most (a few per tracker; the oldest go beyond).
TOOL_QUEUE = 256


class ToolIntake:
    """The definitions heard on ``{prefix}/geometry/**``, waiting for the worker.

    Args:
        prefix: the key prefix.
        book: where definitions are judged and kept.
        metrics: for ``kf_tool_definitions_total``.
        accepted_log, refused_log: where accepted and refused ones are logged.
    """

    def __init__(
        self,
        prefix: str,
        book: ToolBook,
        metrics: Metrics,
        accepted_log: RateLimitedLog,
        refused_log: RateLimitedLog,
    ) -> None:
        self._prefix = prefix
        self.book = book
        self._metrics = metrics
        self._accepted_log = accepted_log
        self._refused_log = refused_log
        self._waiting: deque[tuple[str, bytes]] = deque(maxlen=TOOL_QUEUE)

    def heard(self, key: str, payload: bytes) -> None:
        """A definition arrived (Zenoh's thread, a subscription or a query's reply)."""
        self._waiting.append((key, payload))

    @property
    def pending(self) -> bool:
        """Whether definitions wait for ``take``."""
        return bool(self._waiting)

    def take(self) -> list[tuple[str, str]]:
        """Judge the waiting definitions; the (tracker, array) whose geometry changed."""
        changed = []
        while self._waiting:
            key, payload = self._waiting.popleft()
            try:
                tracker, array = parse_stream_key(self._prefix, "geometry", key)
            except KeyExpressionError as exc:
                self._metrics.tool_definitions.labels(outcome="refused").inc()
                self._refused_log.warning("tool", str(exc))
                continue
            heard = self.book.offer(tracker, array, payload)
            outcome = "accepted" if heard.accepted else "refused"
            self._metrics.tool_definitions.labels(outcome=outcome).inc()
            if heard.accepted:
                self._accepted_log.info("tool", heard.message)
            else:
                self._refused_log.warning("tool", heard.message)
            if heard.changed:
                changed.append((tracker, array))
        return changed
