"""Rate-limited logging of repeated events: one line per reason per window.

A tracker that sends garbage at 200 fps must not flood the log: the first event of a
reason is logged at once, later ones within ``window_s`` are only counted, and the
next line says how many were suppressed.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable


class RateLimitedLog:
    """Log at most one line per reason per ``window_s`` seconds.

    Args:
        logger: where lines go.
        window_s: the window, seconds (the service uses 10 s).
        clock: monotonic seconds; injected so tests need not sleep.
    """

    def __init__(
        self,
        logger: logging.Logger,
        window_s: float = 10.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._logger = logger
        self._window_s = window_s
        self._clock = clock
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}
        self._lock = threading.Lock()

    def warning(self, reason: str, message: str) -> bool:
        """Log ``message`` under ``reason`` unless one was logged within the window.

        Returns:
            True if a line was written.
        """
        now = self._clock()
        with self._lock:
            last = self._last.get(reason)
            if last is not None and now - last < self._window_s:
                self._suppressed[reason] = self._suppressed.get(reason, 0) + 1
                return False
            self._last[reason] = now
            suppressed = self._suppressed.pop(reason, 0)
        if suppressed:
            message = f"{message} ({suppressed} more {reason} suppressed in the last window)"
        self._logger.warning("%s: %s", reason, message)
        return True
