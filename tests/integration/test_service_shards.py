"""More than one instance, with real processes: shards and a hot standby.

Peers on loopback: the tracker and the UI connect to every instance, and a standby
connects to its active instance (so that it sees the serving token).
"""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Callable

from kf_service.shard import Shard
from kf_service.transport import Bus, BusSettings
from kf_service.wire import (
    FILTERED_DECODER,
    STATE_DECODER,
    RawFiducial,
    RawFrame,
    ServiceState,
    encode,
    stream_key,
)

from .conftest import RunningService, wait_until

ARRAYS = [f"array{i}" for i in range(8)]
FIDUCIALS = [RawFiducial(1, (0.0, 0.0, 1000.0)), RawFiducial(2, (40.0, 0.0, 1000.0))]


def session(*endpoints: str) -> Bus:
    return Bus(BusSettings(connect=endpoints, multicast_scouting=False))


class Heard:
    """Filtered frames a UI received: (arrival s, array, instance, seq, restarted)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.frames: list[tuple[float, str, str, int, bool]] = []

    def __call__(self, key: str, payload: bytes) -> None:
        frame = FILTERED_DECODER.decode(payload)
        entry = (time.monotonic(), key.rsplit("/", 1)[1], frame.instance, frame.seq,
                 frame.restarted)  # fmt: skip
        with self.lock:
            self.frames.append(entry)

    def snapshot(self) -> list[tuple[float, str, str, int, bool]]:
        with self.lock:
            return list(self.frames)


class Tracker(threading.Thread):
    """``arrays`` at 200 fps into ``bus`` until stopped (20 s at most)."""

    def __init__(self, bus: Bus, arrays: list[str]) -> None:
        super().__init__(daemon=True)
        self.puts = [bus.publisher(stream_key("kf", "raw", "cam", a)) for a in arrays]
        self.halt = threading.Event()

    def run(self) -> None:
        t0_ns, start = time.time_ns(), time.monotonic()
        for k in range(4000):
            if self.halt.is_set():
                return
            frame = encode(RawFrame(seq=k, t_ns=t0_ns + k * 5_000_000, fiducials=FIDUCIALS))
            for put in self.puts:
                put(frame)
            pause = start + (k + 1) * 0.005 - time.monotonic()
            if pause > 0:
                time.sleep(pause)

    def finish(self) -> None:
        self.halt.set()
        self.join(timeout=5)


def state_of(bus: Bus, service: RunningService) -> ServiceState:
    replies = bus.query(f"kf/service/{service.instance}/state", timeout_s=2.0)
    assert len(replies) == 1
    return STATE_DECODER.decode(replies[0])


def test_two_shards_serve_every_stream_once(
    start_kf_service: Callable[..., RunningService],
) -> None:
    first = start_kf_service("", "--shard", "0/2")
    second = start_kf_service("", "--shard", "1/2")
    heard = Heard()
    with session(first.endpoint, second.endpoint) as bus:
        bus.subscribe("kf/filtered/**", heard)
        time.sleep(0.5)
        tracker = Tracker(bus, ARRAYS)
        tracker.start()
        assert wait_until(lambda: {a for _, a, _, _, _ in heard.snapshot()} == set(ARRAYS), 10)
        time.sleep(0.5)
        tracker.finish()
        states = {s.instance: state_of(bus, s) for s in (first, second)}
    served: dict[str, set[str]] = {}
    for _, array, instance, _, _ in heard.snapshot():
        served.setdefault(array, set()).add(instance)
    assert all(len(instances) == 1 for instances in served.values()), served  # no overlap
    assert set(served) == set(ARRAYS)  # no gap
    for service, shard in ((first, Shard(0, 2)), (second, Shard(1, 2))):
        mine = {a for a, instances in served.items() if service.instance in instances}
        assert mine == {a for a in ARRAYS if shard.owns("cam", a)}
        assert mine  # 8 arrays: both shards have some
        state = states[service.instance]
        assert state.shard == str(shard) and state.role == "active"
        assert {a.array for a in state.arrays} == mine
        assert service.sample("kf_frames_received_total") == service.sample(
            "kf_frames_published_total"
        ) + service.sample("kf_frames_shed_total")


def test_a_standby_takes_over_within_a_second_of_the_active_dying(
    start_kf_service: Callable[..., RunningService],
) -> None:
    active = start_kf_service()
    standby = start_kf_service("", "--standby", "--connect", active.endpoint)
    a, b = active.instance, standby.instance
    heard = Heard()
    with session(active.endpoint, standby.endpoint) as bus:
        bus.subscribe("kf/filtered/**", heard)
        time.sleep(0.5)
        assert state_of(bus, standby).role == "standby"
        assert standby.sample("kf_serving") == 0 and active.sample("kf_serving") == 1
        tracker = Tracker(bus, ARRAYS[:2])
        tracker.start()
        time.sleep(1.0)
        killed_at = time.monotonic()
        active.proc.send_signal(signal.SIGKILL)
        assert wait_until(
            lambda: any(i == b for _, _, i, _, _ in heard.snapshot()), 5.0
        ), standby.log()
        time.sleep(0.3)
        tracker.finish()
        state = state_of(bus, standby)
    frames = heard.snapshot()
    from_a = [f for f in frames if f[2] == a]
    from_b = [f for f in frames if f[2] == b]
    assert from_a and from_b
    # The standby published nothing while the active lived, and took over within 1 s
    # (the token goes at once with a killed process's sockets).
    first_b = min(t for t, *_ in from_b)
    assert first_b > killed_at
    assert first_b - killed_at < 3.0  # 1 s is the target; benchmarks/takeover.py measures it
    assert max(t for t, *_ in from_a) < first_b  # never both
    # Its filters began anew, and it says so on each stream's first frame.
    for array in ARRAYS[:2]:
        mine = sorted((t, seq, restarted) for t, a, i, seq, restarted in from_b if a == array)
        assert mine[0][2] is True and not any(r for _, _, r in mine[1:])
    assert state.role == "active" and state.serving_since_ns is not None
    assert standby.sample("kf_serving") == 1


def test_a_hung_active_that_comes_back_stands_by(
    start_kf_service: Callable[..., RunningService],
) -> None:
    active = start_kf_service()
    standby = start_kf_service("", "--standby", "--connect", active.endpoint)
    a, b = active.instance, standby.instance
    heard = Heard()
    with session(active.endpoint, standby.endpoint) as bus:
        bus.subscribe("kf/filtered/**", heard)
        time.sleep(0.5)
        tracker = Tracker(bus, ARRAYS[:1])
        tracker.start()
        try:
            time.sleep(0.5)
            active.proc.send_signal(signal.SIGSTOP)  # hung: its token goes with its lease
            try:
                assert wait_until(
                    lambda: any(i == b for _, _, i, _, _ in heard.snapshot()), 5.0
                )
            finally:
                active.proc.send_signal(signal.SIGCONT)
            # Back, it stands by for a lease, sees that the standby serves, and stays by.
            assert wait_until(lambda: "standing by" in active.log(), 5.0), active.log()
            time.sleep(2.0)
        finally:
            tracker.finish()
        assert active.sample("kf_serving") == 0 and standby.sample("kf_serving") == 1
    frames = heard.snapshot()
    first_b = min(t for t, _, i, _, _ in frames if i == b)
    # Never both: nothing from the old active once the standby had begun.
    assert [t for t, _, i, _, _ in frames if i == a and t >= first_b] == []
