"""Side loads for ``benchmarks/timeliness.py``: each runs until SIGTERM.

    python benchmarks/load.py busy                         # one core at 100 %
    python benchmarks/load.py slow-subscriber EP [--sleep-s 0.3]
    python benchmarks/load.py flood EP [--array flood]     # one array, as fast as possible
    python benchmarks/load.py arrays EP... --names a0,a1 --duration S [--rate 200]

``slow-subscriber`` is a UI that subscribes to ``kf/**`` and sleeps in every callback,
so its link fills; ``flood`` publishes valid RawFrames of one array (seq +1, t_ns its send
time) as fast as one Python thread can (tens of thousands per second); ``arrays`` is a
tracker: the named arrays of ``bench`` at ``--rate`` for ``--duration`` s, four fiducials
with the paper's noise, ``t_ns`` the frame's scheduled time on this host's clock (so a
receiver on the same host reads each frame's age from it), starting at ``--start-ns``
(shared by several senders, so their frames go out together). Each prints ``ready``;
``arrays`` prints ``sent N`` at the end.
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
    parser.add_argument("role", choices=["busy", "slow-subscriber", "flood", "arrays"])
    parser.add_argument("endpoint", nargs="*", default=[])
    parser.add_argument("--sleep-s", type=float, default=0.3)
    parser.add_argument("--array", default="flood")
    parser.add_argument("--names", default="", help="arrays (comma-separated), for arrays")
    parser.add_argument("--rate", type=float, default=200.0)
    parser.add_argument("--duration", type=float, default=5.0)
    parser.add_argument("--start-ns", type=int, default=0, help="time.time_ns() of frame 0")
    args = parser.parse_args()
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    if args.role == "busy":
        print("ready", flush=True)
        while not stop.is_set():
            sum(range(10_000))
        return 0
    settings = BusSettings(connect=tuple(args.endpoint), multicast_scouting=False)
    with Bus(settings) as bus:
        if args.role == "arrays":
            return send_arrays(bus, args.names.split(","), args.rate, args.duration,
                               args.start_ns, stop)  # fmt: skip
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


def send_arrays(
    bus: Bus, names: list[str], rate_hz: float, duration_s: float, start_ns: int,
    stop: threading.Event,
) -> int:  # fmt: skip
    """Publish ``names`` at ``rate_hz`` for ``duration_s``; print ``sent N``."""
    import numpy as np

    rng = np.random.default_rng(abs(hash(tuple(names))) % 2**32)
    fiducials = np.array([[-180.0, 180.0, 1230.0], [170.0, -150.0, 1230.0],
                          [50.0, -130.0, 1230.0], [70.0, -110.0, 1230.0]])  # fmt: skip
    noisy = (fiducials + rng.normal(size=(1000, 4, 3)) * (0.15, 0.15, 0.21)).tolist()
    frames = [[RawFiducial(i + 1, tuple(xyz)) for i, xyz in enumerate(f)] for f in noisy]
    puts = [bus.publisher(stream_key("kf", "raw", "bench", n)) for n in names]
    print("ready", flush=True)
    period_ns = round(1e9 / rate_hz)
    start_ns = start_ns or time.time_ns() + 500_000_000
    sent = 0
    for k in range(int(duration_s * rate_hz)):
        if stop.is_set():
            break
        due_ns = start_ns + k * period_ns
        pause = (due_ns - time.time_ns()) * 1e-9
        if pause > 0:
            time.sleep(pause)
        for put in puts:
            put(encode(RawFrame(seq=k, t_ns=due_ns, fiducials=frames[k % 1000])))
            sent += 1
    print(f"sent {sent}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
