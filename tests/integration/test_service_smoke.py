"""The daemon starts, answers on the bus and on /metrics, and stops cleanly."""

from __future__ import annotations

import time

from kf_service.wire import FILTERED_DECODER, RawFiducial, RawFrame, encode, stream_key

from .conftest import RunningService, wait_until


def test_frames_in_equal_frames_out(kf_service: RunningService) -> None:
    received: list[bytes] = []
    with kf_service.client() as bus:
        bus.subscribe("kf/filtered/**", lambda _key, payload: received.append(payload))
        # BLOCK, not DROP: this test counts every frame, and a loaded CI machine can
        # congest even loopback when 50 frames are sent back to back.
        put = bus.publisher(stream_key("kf", "raw", "t", "a"), drop_when_congested=False)
        time.sleep(0.3)  # let the subscription reach the daemon
        t0 = time.time_ns()
        for seq in range(50):
            frame = RawFrame(seq=seq, t_ns=t0 + seq * 5_000_000,
                             fiducials=[RawFiducial(1, (1.0, 2.0, 3.0))])  # fmt: skip
            put(encode(frame))
            time.sleep(0.002)  # the service publishes with DROP: do not flood it
        assert wait_until(lambda: len(received) == 50, timeout_s=5.0)
    frames = [FILTERED_DECODER.decode(p) for p in received]
    assert [f.seq for f in frames] == list(range(50))
    assert frames[0].fiducials[0].status == "init"
    assert kf_service.sample("kf_frames_published_total") == 50.0
    assert kf_service.stop() == 0
