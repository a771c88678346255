"""10,000+ random and hostile payloads over real Zenoh: no crash, no non-finite output,
every payload counted exactly once."""

from __future__ import annotations

import json
import math
import random
import threading
import time
from collections.abc import Callable

import zenoh

from kf_service.wire import FILTERED_DECODER, STATE_DECODER, RawFiducial, RawFrame, encode

from .conftest import RunningService, send_in_lockstep, wait_until

N_PAYLOADS = 10_500
SEED = 20261214
TRACKERS = ("cam0", "cam1")
ARRAYS = ("femur", "tibia", "probe")


def hostile_payloads(rng: random.Random, t0: int) -> list[tuple[str, bytes]]:
    """A reproducible mix of good frames, near-misses and garbage on good and bad keys."""
    seqs = {(t, a): 0 for t in TRACKERS for a in ARRAYS}
    out: list[tuple[str, bytes]] = []
    for _ in range(N_PAYLOADS):
        tracker, array = rng.choice(TRACKERS), rng.choice(ARRAYS)
        key = f"kf/raw/{tracker}/{array}"
        roll = rng.random()
        seq = seqs[(tracker, array)]
        if roll < 0.45:  # a good frame, sometimes with a gap, a missing fiducial
            seq += rng.choice((1, 1, 1, 2, 7))
            seqs[(tracker, array)] = seq
            fids = [
                RawFiducial(i, None if rng.random() < 0.1 else
                            (rng.uniform(-500, 500), rng.uniform(-500, 500),
                             rng.uniform(500, 2500)))
                for i in range(1, 5)
            ]  # fmt: skip
            out.append((key, encode(RawFrame(seq=seq, t_ns=t0 + seq * 5_000_000, fiducials=fids))))
        elif roll < 0.55:  # stale seq: duplicate or out of order
            back = rng.choice((0, 1, 3))
            frame = RawFrame(seq=max(seq - back, 0) if seq else 0, t_ns=t0,
                             fiducials=[RawFiducial(1, (0.0, 0.0, 1000.0))])  # fmt: skip
            out.append((key, encode(frame)))
        elif roll < 0.70:  # hostile numbers in a well-formed shape
            value = rng.choice(
                ("1e309", "-1e309", "1e300", "123456789012345678901234567890", "-0.0",
                 "10000.0001", "NaN", "Infinity", "true", "null", '"1.0"', "[]")
            )  # fmt: skip
            text = (
                f'{{"v":1,"seq":{seq + 1},"t_ns":{t0 + (seq + 1) * 5_000_000},'
                f'"fiducials":[{{"id":1,"xyz":[{value},0,1000]}}]}}'
            )
            out.append((key, text.encode()))
        elif roll < 0.80:  # wrong structures and types
            doc = rng.choice(
                (
                    {"v": 1, "seq": -5, "t_ns": t0, "fiducials": [{"id": 1, "xyz": [1, 2, 3]}]},
                    {"v": 1, "seq": seq + 1, "t_ns": t0, "fiducials": [{"id": 1, "xyz": [1, 2]}]},
                    {"v": 1, "seq": seq + 1, "t_ns": "soon", "fiducials": []},
                    {"v": 99, "seq": seq + 1, "t_ns": t0, "fiducials": []},
                    {"v": 1, "seq": seq + 1, "t_ns": t0,
                     "fiducials": [{"id": 1, "xyz": None}, {"id": 1, "xyz": None}]},
                    {"seq": 2**70, "t_ns": t0, "fiducials": [{"id": 1, "xyz": [1, 2, 3]}]},
                    {"v": 1, "seq": seq + 10**12, "t_ns": t0 + (seq + 1) * 5_000_000,
                     "fiducials": [{"id": 1, "xyz": [1, 2, 3]}]},
                    {"v": 1, "seq": seq + 1, "t_ns": t0 + 10**15,
                     "fiducials": [{"id": 1, "xyz": [1, 2, 3]}]},
                    {"v": 1, "seq": seq + 1, "t_ns": t0,
                     "fiducials": [{"id": i, "xyz": [1, 2, 3]} for i in range(100)]},
                    [1, 2, 3],
                    "a string",
                    {"fiducials": {"id": 1}},
                )
            )  # fmt: skip
            out.append((key, json.dumps(doc).encode()))
        elif roll < 0.90:  # bytes that are not JSON
            out.append((key, bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 64)))))
        else:  # a key of the wrong depth
            bad_key = rng.choice(("kf/raw/x", "kf/raw/x/y/z", "kf/raw/x/y/z/w"))
            out.append((bad_key, encode(RawFrame(seq=1, t_ns=t0, fiducials=[]))))
    return out


def test_hostile_stream_is_counted_and_never_crashes(kf_service: RunningService) -> None:
    rng = random.Random(SEED)
    payloads = hostile_payloads(rng, time.time_ns())
    published: list[bytes] = []
    lock = threading.Lock()

    def on_filtered(_key: str, payload: bytes) -> None:
        with lock:
            published.append(payload)

    with kf_service.client() as bus:
        bus.subscribe("kf/filtered/**", on_filtered)
        time.sleep(0.3)
        publishers = {}
        for key, payload in payloads:
            if key not in publishers:
                publishers[key] = bus.publisher(key, drop_when_congested=False)
            publishers[key](payload)
        assert wait_until(
            lambda: kf_service.sample("kf_frames_received_total") == len(payloads), 30.0
        ), kf_service.log()[-2000:]

        def processed() -> tuple[float, float, float]:
            rejected = sum(
                kf_service.sample("kf_frames_rejected_total", f'reason="{reason}"')
                for reason in ("malformed", "invalid", "duplicate", "out_of_order")
            )
            published = kf_service.sample("kf_frames_published_total")
            return rejected, published, kf_service.sample("kf_frames_shed_total")

        # received is counted on arrival; wait until the last frames are through too
        assert wait_until(lambda: sum(processed()) == len(payloads), 10.0)
        rejected, published_count, shed = processed()
        received = kf_service.sample("kf_frames_received_total")
        # The service publishes with congestion control DROP (a late pose is useless),
        # so a burst of 10,000 may lose a few on the way to this subscriber.
        wait_until(lambda: len(published) == published_count, 10.0)
    assert kf_service.proc.poll() is None, "the daemon died"
    assert kf_service.sample("kf_internal_errors_total") == 0
    # Every payload is accounted for once. Sent as fast as the test can, most frames of
    # a stream are overtaken by the next before their turn and shed (the newest wins);
    # a payload on a key of the wrong depth is refused before any stream has it.
    assert received == len(payloads) == rejected + published_count + shed
    bad_keys = sum(key.count("/") != 3 for key, _ in payloads)
    assert rejected >= bad_keys > 0.05 * len(payloads)
    assert published_count > 0  # the good frames still go through
    assert len(published) > 0.9 * published_count
    for payload in published:
        frame = FILTERED_DECODER.decode(payload)
        for fid in frame.fiducials:
            numbers = (fid.xyz or ()) + (fid.vel or ()) + (fid.std or ())
            assert all(math.isfinite(x) for x in numbers)
            assert fid.nis is None or math.isfinite(fid.nis)
    assert kf_service.stop() == 0
    log_lines = [line for line in kf_service.log().splitlines() if "WARNING" in line]
    assert len(log_lines) < 20  # rate-limited: one per reason per 10 s


def test_payload_limits_refuse_big_frames_and_the_link_stays_up(
    kf_service: RunningService,
) -> None:
    heard: list[int] = []
    with kf_service.client() as bus:
        bus.subscribe("kf/filtered/**", lambda _k, p: heard.append(FILTERED_DECODER.decode(p).seq))
        put = bus.publisher("kf/raw/cam/femur", drop_when_congested=False)
        time.sleep(0.3)
        t0 = time.time_ns()
        good = [RawFiducial(1, (0.0, 0.0, 1000.0))]
        first = encode(RawFrame(seq=0, t_ns=t0, fiducials=good))
        send_in_lockstep(put, [first], lambda: len(heard))
        # 70 kB of valid JSON: over limits.max_payload_bytes, refused before decoding.
        padding = [RawFiducial(1, (0.0, 0.0, 1000.0))] + [RawFiducial(i) for i in range(2, 3000)]
        big = encode(RawFrame(seq=1, t_ns=t0 + 5_000_000, fiducials=padding))
        assert 65_536 < len(big) < 65_536 + 4096 + 65_536
        send_in_lockstep(put, [big], kf_service.handled)
        assert kf_service.sample("kf_frames_rejected_total", 'reason="malformed"') == 1
        # 2 MB, twice: past Zenoh's own limit (a little above ours). Zenoh 1.10.2 drops
        # the first such message of a link before the service sees it (uncounted), and
        # lets later ones through (measured: docs/benchmarks.md); the service's own check
        # then refuses them before decoding. Either way the link stays up.
        huge = b"[" + b" " * 2_000_000 + b"]"
        put(huge)
        put(huge)
        frames = [encode(RawFrame(seq=k, t_ns=t0 + k * 5_000_000, fiducials=good)) for k in (2, 3)]
        send_in_lockstep(put, frames, lambda: len(heard))
    assert heard == [0, 2, 3]
    received = kf_service.sample("kf_frames_received_total")
    assert 4 <= received <= 6
    assert kf_service.sample("kf_frames_rejected_total", 'reason="malformed"') == received - 3
    assert kf_service.sample("kf_frames_published_total") == 3
    assert "payload of" in kf_service.log()


def test_stream_churn_undeclares_the_publishers_of_dropped_streams(
    start_kf_service: Callable[..., RunningService],
) -> None:
    live = 100
    service = start_kf_service(f"limits:\n  max_streams: {live}\n  forget_after_s: 0.2\n")
    good = [RawFiducial(1, (0.0, 0.0, 1000.0))]
    with service.client() as bus:
        for round_ in range(10):  # 1,000 distinct names, at most `live` at once
            for i in range(live):
                frame = encode(RawFrame(0, time.time_ns(), good))
                # BLOCK: the test's own link must not drop a burst of first frames
                bus.session.put(
                    f"kf/raw/churn/a{round_}x{i}", frame,
                    congestion_control=zenoh.CongestionControl.BLOCK,
                )  # fmt: skip
                time.sleep(0.001)  # a stream's first frame costs a new filter: pace them
            assert wait_until(lambda: service.handled() >= (round_ + 1) * live, 10.0)  # noqa: B023
            time.sleep(0.25)  # the round falls silent: the next may take its places
    assert service.sample("kf_frames_received_total") == 10 * live
    assert service.sample("kf_frames_rejected_total", 'reason="invalid"') == 0
    # Streams dropped from the table took their publishers and series with them.
    service.metrics()  # (a scrape: the gauges refresh every 0.5 s meanwhile)
    time.sleep(0.6)
    arrays = service.sample("kf_arrays")
    assert 0 < arrays <= live
    # None left behind. (A stream declares its publisher at its first put: one whose
    # every frame was shed by age on a loaded host has none yet, so "at most".)
    assert 0 < service.sample("kf_open_publishers") <= arrays
    series = [line for line in service.metrics().splitlines()
              if line.startswith("kf_stream_frames_received_total{")]  # fmt: skip
    assert len(series) <= live
    assert service.log().count("forgot ") <= 25  # rate-limited


def test_ten_thousand_restarts_print_a_bounded_log(kf_service: RunningService) -> None:
    with kf_service.client() as bus:
        put = bus.publisher("kf/raw/cam/flaky", drop_when_congested=False)
        t_ns = time.time_ns()
        one = [RawFiducial(1, (0.0, 0.0, 1000.0))]
        for k in range(20_000):  # seq 0, 1, 0, 1, ... with t_ns always later: restarts
            t_ns += 5_000_000
            put(encode(RawFrame(seq=k % 2, t_ns=t_ns, fiducials=one)))
            if k % 20 == 19:
                time.sleep(0.002)
        assert wait_until(lambda: kf_service.handled() == 20_000, 20.0)
    restarts = kf_service.sample("kf_stream_restarts_total")
    assert restarts > 200  # hundreds at least (frames that overtook each other were shed)
    assert len(kf_service.log().splitlines()) <= 100


def test_a_query_flood_neither_starves_frames_nor_grows_the_reply(
    start_kf_service: Callable[..., RunningService],
) -> None:
    service = start_kf_service("limits:\n  state_max_arrays: 3\n  state_replies_per_s: 20\n")
    heard: list[int] = []
    with service.client() as bus:
        bus.subscribe("kf/filtered/**", lambda _k, _p: heard.append(1))
        puts = [bus.publisher(f"kf/raw/cam/a{i}") for i in range(5)]
        time.sleep(0.3)
        replies: list[bytes] = []
        stop = threading.Event()

        def ask() -> None:
            while not stop.is_set():
                replies.extend(bus.query(f"kf/service/{service.instance}/state", 0.05))

        askers = [threading.Thread(target=ask) for _ in range(8)]
        for asker in askers:
            asker.start()
        t0, one = time.time_ns(), [RawFiducial(1, (0.0, 0.0, 1000.0))]
        start = time.monotonic()
        for k in range(400):  # 5 arrays × 200 fps for 2 s while 8 threads keep asking
            for put in puts:
                put(encode(RawFrame(seq=k, t_ns=t0 + k * 5_000_000, fiducials=one)))
            pause = start + (k + 1) * 0.005 - time.monotonic()
            if pause > 0:
                time.sleep(pause)
        stop.set()
        for asker in askers:
            asker.join(timeout=5)
        time.sleep(0.2)
    elapsed_s = time.monotonic() - start
    answered = service.sample("kf_state_replies_total")
    assert 0 < answered <= 20 * elapsed_s + 20  # the rate holds, plus a burst
    assert len(heard) >= 0.9 * 5 * 400  # frames went on being published
    last = STATE_DECODER.decode(replies[-1])
    assert len(last.arrays) == 3 and last.arrays_total == 5  # bounded, and says so
