"""Rate-limited logging of repeated events: at most ``burst`` lines per reason per window.

A tracker that sends garbage at 200 fps, or restarts 10,000 times, must not flood the
log: the first ``burst`` events of a reason within ``window_s`` are logged at once,
later ones in the window are only counted, and the next line says how many were
suppressed.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable


class RateLimitedLog:
    """Log at most ``burst`` lines per reason per ``window_s`` seconds.

    Args:
        logger: where lines go.
        window_s: the window, seconds (the service uses 10 s).
        clock: monotonic seconds; injected so tests need not sleep.
        burst: lines a reason may write within one window.
    """

    def __init__(
        self,
        logger: logging.Logger,
        window_s: float = 10.0,
        clock: Callable[[], float] = time.monotonic,
        burst: int = 1,
    ) -> None:
        self._logger = logger
        self._window_s = window_s
        self._clock = clock
        self._burst = burst
        #: Per reason: when its window began and the lines written in it.
        self._windows: dict[str, tuple[float, int]] = {}
        self._suppressed: dict[str, int] = {}
        self._lock = threading.Lock()

    def warning(self, reason: str, message: str) -> bool:
        """Log ``message`` at WARNING under ``reason`` unless the reason's window is full.

        Returns:
            True if a line was written.
        """
        return self.log(logging.WARNING, reason, message)

    def info(self, reason: str, message: str) -> bool:
        """``warning`` at INFO (events that are normal one at a time: alert edges,
        restarts, new streams)."""
        return self.log(logging.INFO, reason, message)

    def log(self, level: int, reason: str, message: str) -> bool:
        """Log ``message`` at ``level`` under ``reason``; True if a line was written."""
        now = self._clock()
        with self._lock:
            began, written = self._windows.get(reason, (now, 0))
            if now - began >= self._window_s:
                began, written = now, 0
            if written >= self._burst:
                self._suppressed[reason] = self._suppressed.get(reason, 0) + 1
                return False
            self._windows[reason] = (began, written + 1)
            suppressed = self._suppressed.pop(reason, 0)
        if suppressed:
            message = f"{message} ({suppressed} more {reason} suppressed in the last window)"
        if level >= logging.WARNING:
            self._logger.log(level, "%s: %s", reason, message)
        else:
            self._logger.log(level, "%s", message)
        return True
