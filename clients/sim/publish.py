"""Scenario frames as wire payloads, and the paced loop that publishes them.

The loop is shared by the simulator and the replay: both turn their source into a
stream of ``Message(offset_s, channel, payload)`` in send order, where ``offset_s`` is
the message's time after the first one at speed 1. Frame ``k`` is due at
``start + offset_s / speed`` on ``time.perf_counter`` and the loop sleeps until then:
every due time is computed from the start, so sleep overshoots never add up and the
rate does not drift, however long the run.

Payloads are encoded just in time (about 4 µs per RawFrame of four fiducials on the
development machine, against a 5 ms frame period), so memory stays flat on long runs.
Pre-building them all does not pace better: 16 arrays × 200 fps for 4 s, three
alternating runs each, sent messages late by p50 0.48–0.52 ms and p99 1.1–1.3 ms just
in time against p50 0.44–0.52 ms and p99 1.1–1.8 ms pre-built. That lateness is the
16 publishes of a frame going out one after the other, not the encoding.
"""

from __future__ import annotations

import math
import signal
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from kf_service.transport import Bus
from kf_service.wire import RawFiducial, RawFrame, encode, stream_key

from .scenarios.base import Scenario

#: The longest single sleep, s: a stop request is noticed at least this often.
MAX_SLEEP_S = 0.05


def frame_t_ns(t0_ns: int, k: int, rate_hz: float) -> int:
    """Capture time of frame ``k``, ns: ``t0_ns + ⌊k · 1e9 / rate_hz⌋`` in exact arithmetic.

    Exact (a Fraction of the float rate) so that ``t_ns`` spacing is the same integer
    frame after frame at rates that divide 1e9 (200 fps: 5,000,000 ns), even after hours.
    """
    return t0_ns + math.floor(k * Fraction(10**9) / Fraction(rate_hz))


def due_s(start_s: float, offset_s: float, speed: float) -> float:
    """When a message ``offset_s`` after the first is due on the monotonic clock, s.

    ``speed`` > 0 runs the clock that many times faster; 0 means now (no pacing).
    """
    if speed == 0.0:
        return start_s
    return start_s + offset_s / speed


def raw_frame(seq: int, t_ns: int, ids: Sequence[int], xyz_mm: NDArray[np.float64]) -> RawFrame:
    """The RawFrame of one array: ``xyz_mm`` (N, 3) mm, a row with any NaN sent as null."""
    fiducials = []
    for fid, row in zip(ids, xyz_mm.tolist(), strict=True):
        x, y, z = row
        seen = not (math.isnan(x) or math.isnan(y) or math.isnan(z))
        fiducials.append(RawFiducial(id=fid, xyz=(x, y, z) if seen else None))
    return RawFrame(seq=seq, t_ns=t_ns, fiducials=fiducials)


class Message(NamedTuple):
    """One payload to publish: ``offset_s`` after the first message (at speed 1)."""

    offset_s: float
    channel: int
    payload: bytes


def scenario_messages(
    scenarios: Sequence[Scenario], t0_ns: int, *, truth: bool, n_frames: int | None = None
) -> Iterator[Message]:
    """Frame by frame, each array's RawFrame (and truth frame) in send order.

    Array ``i`` publishes raw on channel ``2·i`` and truth on ``2·i + 1``. ``seq`` is
    the frame index: frames with ``frame_sent`` False are skipped, raw and truth alike,
    so they show as seq gaps. ``n_frames`` stops early (default: the longest scenario).
    """
    rate_hz = scenarios[0].rate_hz
    ids = [s.fiducial_ids.tolist() for s in scenarios]
    total = max(s.n_frames for s in scenarios) if n_frames is None else n_frames
    for k in range(total):
        t_ns = frame_t_ns(t0_ns, k, rate_hz)
        offset_s = k / rate_hz
        for i, scenario in enumerate(scenarios):
            if k >= scenario.n_frames or not scenario.frame_sent[k]:
                continue
            frame = raw_frame(k, t_ns, ids[i], scenario.raw_mm[k])
            yield Message(offset_s, 2 * i, encode(frame))
            if truth:
                frame = raw_frame(k, t_ns, ids[i], scenario.truth_mm[k])
                yield Message(offset_s, 2 * i + 1, encode(frame))


class Lateness:
    """How late messages went out after their due time: a 10 µs histogram to 50 ms.

    Bounded memory however long the run; percentiles are read to the bin's upper edge.
    """

    BIN_S = 1e-5
    N_BINS = 5000

    def __init__(self) -> None:
        self.counts = np.zeros(self.N_BINS + 1, dtype=np.int64)  # last bin: ≥ 50 ms
        self.max_s = 0.0

    def add(self, late_s: float) -> None:
        """Count one message sent ``late_s`` after its due time (negative counts as 0)."""
        self.counts[min(self.N_BINS, max(0, int(late_s / self.BIN_S)))] += 1
        self.max_s = max(self.max_s, late_s)

    def percentile_s(self, q: float) -> float:
        """The upper edge of the bin holding the ``q``-quantile (0 < q ≤ 1), s; 0 if empty."""
        total = int(self.counts.sum())
        if total == 0:
            return 0.0
        index = int(np.searchsorted(np.cumsum(self.counts), math.ceil(q * total)))
        return min((index + 1) * self.BIN_S, self.max_s) if index < self.N_BINS else self.max_s


def scenario_publishers(
    bus: Bus, prefix: str, tracker: str, arrays: Sequence[str], *, truth: bool
) -> dict[int, Callable[[bytes], None]]:
    """The publishers of ``scenario_messages``' channels, declared once before the loop.

    They block rather than drop on a congested link (see ``kf_clients.sim.cli``).
    """
    publishers: dict[int, Callable[[bytes], None]] = {}
    for i, array in enumerate(arrays):
        key = stream_key(prefix, "raw", tracker, array)
        publishers[2 * i] = bus.publisher(key, drop_when_congested=False)
        if truth:
            key = stream_key(prefix, "truth", tracker, array)
            publishers[2 * i + 1] = bus.publisher(key, drop_when_congested=False)
    return publishers


@dataclass
class PaceReport:
    """What the paced loop did.

    Attributes:
        sent: messages published per channel.
        elapsed_s: monotonic time from the start to the last message, s.
        last_offset_s: the last message's scheduled offset at speed 1, s; with
            ``elapsed_s`` it gives the pace achieved.
        lateness: how late the messages went out after their due times.
        stopped: a stop request ended the loop before the source ran out.
    """

    sent: dict[int, int] = field(default_factory=dict)
    elapsed_s: float = 0.0
    last_offset_s: float = 0.0
    lateness: Lateness = field(default_factory=Lateness)
    stopped: bool = False


def pace(
    messages: Iterable[Message],
    publishers: Mapping[int, Callable[[bytes], None]],
    *,
    speed: float,
    should_stop: Callable[[], bool],
    on_sent: Callable[[Message], None] | None = None,
    clock: Callable[[], float] = time.perf_counter,
    sleep: Callable[[float], None] = time.sleep,
) -> PaceReport:
    """Publish ``messages`` on ``publishers[channel]``, each at its due time.

    Sleeps at most ``MAX_SLEEP_S`` at a time so that ``should_stop`` (checked before
    every message and between sleeps) ends a long wait promptly. ``on_sent`` runs after
    each publish, on this thread (the demo's live line).
    """
    report = PaceReport()
    start_s = clock()
    for message in messages:
        due = due_s(start_s, message.offset_s, speed)
        while True:
            if should_stop():
                report.stopped = True
                break
            wait = due - clock()
            if wait <= 0.0:
                break
            sleep(min(wait, MAX_SLEEP_S))
        if report.stopped:
            break
        publishers[message.channel](message.payload)
        now = clock()
        report.lateness.add(now - due)
        report.sent[message.channel] = report.sent.get(message.channel, 0) + 1
        report.elapsed_s = now - start_s
        report.last_offset_s = message.offset_s
        if on_sent is not None:
            on_sent(message)
    return report


class StopFlag:
    """Set by SIGINT or SIGTERM once installed; the paced loop polls it.

    The handlers only set a flag: the loop notices within ``MAX_SLEEP_S`` and the
    command then closes the bus and prints its summary as on a normal end.
    """

    def __init__(self) -> None:
        self.signal: int | None = None

    def install(self) -> StopFlag:
        """Route SIGINT and SIGTERM here (main thread only)."""
        for signum in (signal.SIGINT, signal.SIGTERM):
            signal.signal(signum, self._handle)
        return self

    def _handle(self, signum: int, _frame: object) -> None:
        self.signal = signum

    def __call__(self) -> bool:
        """True once a stop was requested."""
        return self.signal is not None
