"""Repeated bad input is logged once per reason per window, with the count suppressed."""

from __future__ import annotations

import logging

import pytest

from kf_service.ratelimit import RateLimitedLog


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_one_line_per_reason_per_window(caplog: pytest.LogCaptureFixture) -> None:
    clock = Clock()
    log = RateLimitedLog(logging.getLogger("test.ratelimit"), window_s=10.0, clock=clock)
    with caplog.at_level(logging.WARNING, logger="test.ratelimit"):
        assert log.warning("malformed", "first")
        for _ in range(5):
            clock.now += 1.0
            assert not log.warning("malformed", "again")
        assert log.warning("invalid", "another reason is its own")
        clock.now += 5.0  # 10 s after the first malformed line
        assert log.warning("malformed", "later")
    lines = [record.getMessage() for record in caplog.records]
    assert lines == [
        "malformed: first",
        "invalid: another reason is its own",
        "malformed: later (5 more malformed suppressed in the last window)",
    ]
