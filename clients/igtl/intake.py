"""The hand-off from Zenoh's callbacks to the bridge's loop.

A callback stamps the sample's arrival, files it and returns: the newest filtered frame
per key (a frame the loop had not read yet is superseded, and counted), every alert in
order (at most ``max_alerts`` waiting). It wakes the loop with one byte on a socket
pair, only if the loop is not already awake, so a burst costs one system call. While
no client is connected, frames are counted and dropped at once and nothing wakes the
loop: an idle bridge costs nothing. Alerts are always filed, so that a client that
connects later is told the state of every array.
"""

from __future__ import annotations

import contextlib
import socket
import threading
import time
from collections import deque
from collections.abc import Callable

Sample = tuple[str, bytes, int]  # key, payload, arrival (time.time_ns)


class Intake:
    """Samples waiting for the loop, and the loop's wake-up socket.

    Attributes:
        wake_socket: the loop's end of the socket pair; readable when there is work.
        superseded: frames replaced by a newer one of the same key before the loop read
            them (the loop adds them to ``kf_igtl_frames_skipped``).
        alerts_overflowed: alerts dropped because ``max_alerts`` were waiting.

    Args:
        max_alerts: alerts held for the loop at most (the oldest go first).
        count_frame, count_alert: called for every sample received (the metrics).
    """

    def __init__(
        self,
        max_alerts: int = 4096,
        count_frame: Callable[[], None] = lambda: None,
        count_alert: Callable[[], None] = lambda: None,
    ) -> None:
        self._count_frame, self._count_alert = count_frame, count_alert
        self.wake_socket, self._wake_writer = socket.socketpair()
        self.wake_socket.setblocking(False)
        self._wake_writer.setblocking(False)
        self._lock = threading.Lock()
        self._frames: dict[str, Sample] = {}
        self._alerts: deque[Sample] = deque(maxlen=max_alerts)
        self._awake = False
        self.superseded = 0
        self.alerts_overflowed = 0
        #: Whether frames are wanted (a client is connected); set by the loop.
        self.frames_wanted = False

    def frame(self, key: str, payload: bytes) -> None:
        """Zenoh callback of ``{prefix}/filtered/**``."""
        arrival_ns = time.time_ns()
        self._count_frame()
        if not self.frames_wanted:
            return
        with self._lock:
            if self._frames.pop(key, None) is not None:
                self.superseded += 1
            self._frames[key] = (key, payload, arrival_ns)
            self._wake_locked()

    def alert(self, key: str, payload: bytes) -> None:
        """Zenoh callback of ``{prefix}/alerts/**``."""
        arrival_ns = time.time_ns()
        self._count_alert()
        with self._lock:
            if len(self._alerts) == self._alerts.maxlen:
                self.alerts_overflowed += 1
            self._alerts.append((key, payload, arrival_ns))
            self._wake_locked()

    def wake(self) -> None:
        """Wake the loop (from a signal handler or another thread).

        Takes no lock: a signal handler runs on the loop's thread, which may hold it.
        """
        with contextlib.suppress(OSError):  # full: awake already; closed: stopping
            self._wake_writer.send(b"\0")

    def _wake_locked(self) -> None:
        if not self._awake:
            self._awake = True
            with contextlib.suppress(OSError):  # full: awake already; closed: stopping
                self._wake_writer.send(b"\0")

    def drain(self) -> tuple[list[Sample], list[Sample]]:
        """(frames, alerts) filed since the last drain, in arrival order.

        Reads the wake byte first, then clears the flag, so that a sample filed while
        the loop works wakes it again.
        """
        try:
            while self.wake_socket.recv(4096):
                pass
        except (BlockingIOError, InterruptedError):
            pass
        with self._lock:
            self._awake = False
            frames = list(self._frames.values())
            self._frames.clear()
            alerts = list(self._alerts)
            self._alerts.clear()
        return frames, alerts

    def close(self) -> None:
        """Close both ends of the socket pair."""
        self._wake_writer.close()
        self.wake_socket.close()
