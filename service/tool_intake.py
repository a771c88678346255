"""Tool definitions as the service hears them: queued on Zenoh's thread, judged on the
worker's (``tools.ToolBook``), counted and logged (rate-limited)."""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable

from .ratelimit import RateLimitedLog
from .telemetry import Metrics
from .tools import ToolBook
from .wire import KeyExpressionError, parse_stream_key

#: Definitions waiting for the worker at most: more are refused, counted and logged (a
#: service that starts among 4096 trackers hears them all at once, by its query).
TOOL_QUEUE = 4096


class ToolIntake:
    """The definitions heard on ``{prefix}/geometry/**``, waiting for the worker.

    Args:
        prefix: the key prefix.
        book: where definitions are judged and kept.
        metrics: for ``kf_tool_definitions_total``.
        accepted_log, refused_log: where accepted and refused ones are logged.
        owns: whether a (tracker, array) is this instance's: other shards' definitions
            are ignored (not kept, not counted).
    """

    def __init__(
        self,
        prefix: str,
        book: ToolBook,
        metrics: Metrics,
        accepted_log: RateLimitedLog,
        refused_log: RateLimitedLog,
        owns: Callable[[str, str], bool] | None = None,
    ) -> None:
        self._prefix = prefix
        self.book = book
        self._metrics = metrics
        self._accepted_log = accepted_log
        self._refused_log = refused_log
        self._owns = owns
        self._lock = threading.Lock()
        self._waiting: deque[tuple[str, bytes | None]] = deque()

    def heard(self, key: str, payload: bytes) -> None:
        """A definition arrived (Zenoh's threads: a subscription or a query's reply)."""
        self._file(key, payload)

    def too_large(self, key: str, size: int) -> None:
        """A definition larger than the payload limit arrived (not copied): refused."""
        self._file(key, None)

    def _file(self, key: str, payload: bytes | None) -> None:
        with self._lock:
            if len(self._waiting) < TOOL_QUEUE:
                self._waiting.append((key, payload))
                return
        self._metrics.tool_definitions.labels(outcome="refused").inc()
        self._refused_log.warning("tool", f"{key[:200]}: refused, {TOOL_QUEUE} waiting already")

    @property
    def pending(self) -> bool:
        """Whether definitions wait for ``take``."""
        return bool(self._waiting)

    def take(self) -> list[tuple[str, str]]:
        """Judge the waiting definitions; the (tracker, array) whose geometry changed."""
        changed = []
        while True:
            with self._lock:
                if not self._waiting:
                    break
                key, payload = self._waiting.popleft()
            try:
                tracker, array = parse_stream_key(self._prefix, "geometry", key)
            except KeyExpressionError as exc:
                self._metrics.tool_definitions.labels(outcome="refused").inc()
                self._refused_log.warning("tool", str(exc))
                continue
            if self._owns is not None and not self._owns(tracker, array):
                continue  # another shard's array
            if payload is None:
                self._metrics.tool_definitions.labels(outcome="refused").inc()
                self._refused_log.warning("tool", f"definition of {tracker}/{array} refused:"
                                          " larger than limits.max_payload_bytes")  # fmt: skip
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
