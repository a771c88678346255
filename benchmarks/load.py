"""Side loads for ``benchmarks/timeliness.py``: each runs until SIGTERM.

    python benchmarks/load.py busy                         # one core at 100 %
    python benchmarks/load.py slow-subscriber EP [--sleep-s 0.3]
    python benchmarks/load.py flood EP [--array flood]     # one array, as fast as possible

``slow-subscriber`` is a UI that subscribes to ``kf/**`` and sleeps in every callback,
so its link fills; ``flood`` publishes valid RawFrames of one array (seq +1, t_ns its send
time) as fast as one Python thread can (tens of thousands per second). Each prints ``ready``.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time

from kf_service.transport import Bus, BusSettings
from kf_service.wire import RawFiducial, RawFrame, encode, stream_key


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("role", choices=["busy", "slow-subscriber", "flood"])
    parser.add_argument("endpoint", nargs="?", default=None)
    parser.add_argument("--sleep-s", type=float, default=0.3)
    parser.add_argument("--array", default="flood")
    args = parser.parse_args()
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    if args.role == "busy":
        print("ready", flush=True)
        while not stop.is_set():
            sum(range(10_000))
        return 0
    settings = BusSettings(connect=(args.endpoint,), multicast_scouting=False)
    with Bus(settings) as bus:
        if args.role == "slow-subscriber":
            bus.subscribe("kf/**", lambda _key, _payload: time.sleep(args.sleep_s))
            print("ready", flush=True)
            stop.wait()
            return 0
        # BLOCK: the flood loses nothing on its own link (a seq gap of tens of thousands
        # would be refused as implausible); the service's ingest sets its pace.
        put = bus.publisher(stream_key("kf", "raw", "bench", args.array), drop_when_congested=False)
        fiducials = [RawFiducial(i, (10.0 * i, 0.0, 1000.0)) for i in range(1, 5)]
        seq = 0
        print("ready", flush=True)
        while not stop.is_set():
            put(encode(RawFrame(seq=seq, t_ns=time.time_ns(), fiducials=fiducials)))
            seq += 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
