"""Payload building and the pacing loop of kf-sim, without a bus or a real clock."""

from __future__ import annotations

import json
import signal

import numpy as np
import pytest

from kf_clients.sim.publish import (
    Lateness,
    Message,
    StopFlag,
    due_s,
    frame_t_ns,
    pace,
    raw_frame,
    scenario_messages,
)
from kf_clients.sim.scenarios import dropout, paper
from kf_service.wire import RAW_DECODER, encode

T0_NS = 1_765_000_000_123_456_789


def test_raw_frame_sends_nan_rows_as_null_and_floats_exactly() -> None:
    xyz = np.array([[1.0, 2.5, -3.25], [np.nan, np.nan, np.nan], [0.1, np.nan, 0.3]])
    xyz[0, 0] = 0.1 + 0.2  # a float whose shortest repr has 17 digits
    payload = encode(raw_frame(7, T0_NS, [4, 5, 6], xyz))
    doc = json.loads(payload)
    assert doc["seq"] == 7 and doc["t_ns"] == T0_NS and doc["v"] == 1
    assert [f["id"] for f in doc["fiducials"]] == [4, 5, 6]
    assert doc["fiducials"][1]["xyz"] is None
    assert doc["fiducials"][2]["xyz"] is None  # one NaN coordinate: not seen
    decoded = RAW_DECODER.decode(payload)
    assert decoded.fiducials[0].xyz == (0.1 + 0.2, 2.5, -3.25)


@pytest.mark.parametrize(
    ("rate_hz", "k", "expected"),
    [
        (200.0, 1, 5_000_000),
        (200.0, 720_000_000, 3_600_000_000_000_000),  # 1000 hours, still exact
        (3.0, 1, 333_333_333),
        (3.0, 2, 666_666_666),
        (3.0, 3, 1_000_000_000),
        (250.0, 4, 16_000_000),
    ],
)
def test_frame_t_ns_is_exact_integer_arithmetic(rate_hz: float, k: int, expected: int) -> None:
    assert frame_t_ns(T0_NS, k, rate_hz) == T0_NS + expected


def test_due_time_scales_with_speed_and_zero_means_now() -> None:
    assert due_s(100.0, 2.0, 1.0) == 102.0
    assert due_s(100.0, 2.0, 4.0) == 100.5
    assert due_s(100.0, 2.0, 0.5) == 104.0
    assert due_s(100.0, 123.0, 0.0) == 100.0


def test_scenario_messages_skip_unsent_frames_but_keep_seq_and_t_ns() -> None:
    scenario = dropout.generate(seed=2, duration_s=3.0)
    messages = list(scenario_messages([scenario], T0_NS, truth=False))
    frames = [RAW_DECODER.decode(m.payload) for m in messages]
    sent = np.flatnonzero(scenario.frame_sent)
    assert [f.seq for f in frames] == sent.tolist()
    assert len(sent) < scenario.n_frames  # the scenario does have gaps
    assert all(f.t_ns == T0_NS + 5_000_000 * f.seq for f in frames)
    assert [m.offset_s for m in messages] == [k / 200.0 for k in sent]
    for frame in frames:
        missing = np.isnan(scenario.raw_mm[frame.seq]).any(axis=1)
        assert [f.xyz is None for f in frame.fiducials] == missing.tolist()
        for f, row in zip(frame.fiducials, scenario.raw_mm[frame.seq], strict=True):
            if f.xyz is not None:
                assert f.xyz == tuple(row.tolist())


def test_scenario_messages_interleave_arrays_and_truth_frame_by_frame() -> None:
    scenarios = [paper.generate(seed=s, n_frames=5) for s in (0, 1)]
    messages = list(scenario_messages(scenarios, T0_NS, truth=True))
    assert [m.channel for m in messages] == [0, 1, 2, 3] * 5
    for k in range(5):
        group = messages[4 * k : 4 * k + 4]
        decoded = [RAW_DECODER.decode(m.payload) for m in group]
        assert {f.seq for f in decoded} == {k}
        assert decoded[1].fiducials[2].xyz == tuple(scenarios[0].truth_mm[k, 2].tolist())
        assert decoded[2].fiducials[2].xyz == tuple(scenarios[1].raw_mm[k, 2].tolist())
    assert len(list(scenario_messages(scenarios, T0_NS, truth=False, n_frames=3))) == 6


class FakeClock:
    """A clock that only moves when slept on, overshooting every sleep by ``overshoot_s``."""

    def __init__(self, overshoot_s: float) -> None:
        self.now = 1000.0
        self.overshoot_s = overshoot_s
        self.sleeps: list[float] = []

    def __call__(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.sleeps.append(seconds)
        self.now += seconds + self.overshoot_s


def _messages(n: int, period_s: float) -> list[Message]:
    return [Message(k * period_s, k % 2, str(k).encode()) for k in range(n)]


def test_pace_sends_each_message_at_its_due_time_without_drift() -> None:
    clock = FakeClock(overshoot_s=0.0003)
    sent_at: list[float] = []
    publishers = {0: lambda _p: sent_at.append(clock()), 1: lambda _p: sent_at.append(clock())}
    report = pace(
        _messages(2000, 0.005),
        publishers,
        speed=1.0,
        should_stop=lambda: False,
        clock=clock,
        sleep=clock.sleep,
    )
    due = 1000.0 + 0.005 * np.arange(2000)
    late = np.array(sent_at) - due
    # Every message is late by the one overshoot at most: errors never accumulate.
    assert late.min() >= 0.0
    assert late.max() <= 0.0003 + 1e-9
    assert report.sent == {0: 1000, 1: 1000}
    assert report.last_offset_s == pytest.approx(0.005 * 1999)
    assert report.elapsed_s == pytest.approx(0.005 * 1999 + 0.0003)
    assert not report.stopped
    assert report.lateness.percentile_s(0.99) <= 0.0003 + 1e-5


def test_pace_at_speed_two_runs_twice_as_fast_and_zero_never_sleeps() -> None:
    clock = FakeClock(overshoot_s=0.0)
    report = pace(
        _messages(101, 0.01), {0: len, 1: len}, speed=2.0, should_stop=lambda: False,
        clock=clock, sleep=clock.sleep,
    )  # fmt: skip
    assert report.elapsed_s == pytest.approx(0.5)
    clock = FakeClock(overshoot_s=0.0)
    report = pace(
        _messages(101, 0.01), {0: len, 1: len}, speed=0.0, should_stop=lambda: False,
        clock=clock, sleep=clock.sleep,
    )  # fmt: skip
    assert clock.sleeps == []
    assert sum(report.sent.values()) == 101


def test_pace_stops_between_sleeps_of_a_long_wait() -> None:
    clock = FakeClock(overshoot_s=0.0)
    calls = {"n": 0}

    def should_stop() -> bool:
        calls["n"] += 1
        return clock() > 1002.0

    messages = [Message(0.0, 0, b"a"), Message(3600.0, 0, b"b")]
    report = pace(
        messages, {0: len}, speed=1.0, should_stop=should_stop, clock=clock, sleep=clock.sleep
    )
    assert report.stopped
    assert report.sent == {0: 1}
    assert max(clock.sleeps) <= 0.05
    assert clock() < 1002.1


def test_lateness_percentiles_read_to_the_bin() -> None:
    lateness = Lateness()
    assert lateness.percentile_s(0.5) == 0.0
    for late_us in range(1, 1001):  # 1 µs .. 1 ms
        lateness.add(late_us * 1e-6)
    assert lateness.percentile_s(0.5) == pytest.approx(0.00051, abs=1e-5)
    assert lateness.percentile_s(0.99) == pytest.approx(0.00099, abs=1e-5)
    assert lateness.percentile_s(1.0) == pytest.approx(0.001)
    lateness.add(0.2)  # beyond the last bin
    assert lateness.max_s == 0.2
    assert lateness.percentile_s(1.0) == 0.2


def test_stop_flag_is_set_by_its_handler() -> None:
    flag = StopFlag()
    assert not flag()
    flag._handle(signal.SIGTERM, None)
    assert flag()
    assert flag.signal == signal.SIGTERM
