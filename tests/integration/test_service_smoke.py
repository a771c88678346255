"""The daemon starts, answers on the bus and on /metrics, and stops cleanly."""

from __future__ import annotations

import time

from kf_service.wire import FILTERED_DECODER, RawFiducial, RawFrame, encode, stream_key

from .conftest import RunningService, send_in_lockstep


def test_frames_in_equal_frames_out(kf_service: RunningService) -> None:
    received: list[bytes] = []
    with kf_service.client() as bus:
        bus.subscribe("kf/filtered/**", lambda _key, payload: received.append(payload))
        # BLOCK, not DROP: this test counts every frame, and a loaded CI machine can
        # congest even loopback when 50 frames are sent back to back.
        put = bus.publisher(stream_key("kf", "raw", "t", "a"), drop_when_congested=False)
        time.sleep(0.3)  # let the subscription reach the daemon
        t0 = time.time_ns()
        frames = [
            encode(RawFrame(seq=seq, t_ns=t0 + seq * 5_000_000,
                            fiducials=[RawFiducial(1, (1.0, 2.0, 3.0))]))
            for seq in range(50)
        ]  # fmt: skip
        # One at a time: a frame overtaken by a newer one of its array is shed.
        send_in_lockstep(put, frames, lambda: len(received))
    frames = [FILTERED_DECODER.decode(p) for p in received]
    assert [f.seq for f in frames] == list(range(50))
    assert frames[0].fiducials[0].status == "init"
    assert kf_service.sample("kf_frames_published_total") == 50.0
    assert kf_service.stop() == 0
