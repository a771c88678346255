"""The latency baseline: a bare relay that does only what any bridge must do.

It subscribes to ``kf/raw/**``, decodes each RawFrame with msgspec, and republishes a
FilteredFrame-shaped message (positions copied, no filtering) on
``kf/filtered/{tracker}/{array}``, over the same transport code and Zenoh settings as
kf-service. It times each frame as kf-service does, from the sample's arrival in the
callback to the put's return, into a ``kf_processing_seconds`` histogram with the
service's buckets, served on ``--metrics-port``: the baseline for the service's own.
``benchmarks/latency.py`` starts it; it runs until SIGTERM.

    python benchmarks/relay.py --listen tcp/127.0.0.1:7450 [--metrics-port N] [--low-latency]
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from collections.abc import Callable

from prometheus_client import CollectorRegistry

from kf_service.telemetry import Metrics, serve
from kf_service.transport import Bus, BusSettings
from kf_service.wire import (
    RAW_DECODER,
    FilteredFiducial,
    FilteredFrame,
    RawFrame,
    encode,
    parse_stream_key,
    stream_key,
)


def relayed(frame: RawFrame) -> FilteredFrame:
    """The FilteredFrame-shaped copy the relay sends: positions copied, no filtering."""
    return FilteredFrame(
        seq=frame.seq,
        t_ns=frame.t_ns,
        t_pub_ns=time.time_ns(),
        fiducials=[
            FilteredFiducial(f.id, f.xyz, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), "tracking")
            for f in frame.fiducials
        ],
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--listen", required=True)
    parser.add_argument("--metrics-port", type=int, default=0, help="0: any free port")
    parser.add_argument("--low-latency", action="store_true")
    args = parser.parse_args()
    registry = CollectorRegistry()
    # The service's own per-stream counts, under a lock as the service's are.
    counts, lock = Metrics(registry).stream_counts(), threading.Lock()
    serve(registry, args.metrics_port, "127.0.0.1")
    settings = BusSettings(
        listen=(args.listen,), multicast_scouting=False, low_latency=args.low_latency
    )
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with Bus(settings) as bus:
        publishers: dict[str, Callable[[bytes], None]] = {}

        def on_raw(key: str, payload: bytes) -> None:
            arrival_ns = time.perf_counter_ns()
            tracker, array = parse_stream_key("kf", "raw", key)
            out = relayed(RAW_DECODER.decode(payload))
            target = stream_key("kf", "filtered", tracker, array)
            put = publishers.get(target)
            if put is None:
                put = publishers[target] = bus.publisher(target)
            put(encode(out))
            with lock:
                counts.processing.observe((time.perf_counter_ns() - arrival_ns) * 1e-9)

        bus.subscribe("kf/raw/**", on_raw)
        print("ready", flush=True)
        stop.wait()
    return 0


if __name__ == "__main__":
    sys.exit(main())
