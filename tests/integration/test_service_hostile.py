"""10,000+ random and hostile payloads over real Zenoh: no crash, no non-finite output,
every payload counted exactly once."""

from __future__ import annotations

import json
import math
import random
import threading
import time

from kf_service.wire import FILTERED_DECODER, RawFiducial, RawFrame, encode

from .conftest import RunningService, wait_until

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
