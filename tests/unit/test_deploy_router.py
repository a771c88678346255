"""kf-router's bounded close: SIGTERM stops it even if Zenoh's close hangs."""

from __future__ import annotations

import threading

from kf_clients.router import closed_within


class _Bus:
    """Stands in for a Bus whose close takes ``close_s`` (pure: no Zenoh)."""

    def __init__(self, close_s: float) -> None:
        self.close_s = close_s
        self.closed = threading.Event()

    def close(self) -> None:
        if not self.closed.wait(self.close_s):
            self.closed.set()


def test_a_close_that_finishes_in_time_is_reported_so() -> None:
    bus = _Bus(close_s=0.0)
    assert closed_within(bus, timeout_s=5.0)  # type: ignore[arg-type]
    assert bus.closed.is_set()


def test_a_close_that_hangs_is_given_up_on_after_the_timeout() -> None:
    bus = _Bus(close_s=30.0)
    assert not closed_within(bus, timeout_s=0.05)  # type: ignore[arg-type]
    bus.closed.set()  # let the helper thread end
