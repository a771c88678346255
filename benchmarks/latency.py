"""End-to-end latency of kf-service against a bare relay, in one run, on loopback.

Starts the real ``kf-service`` twice, with the built-in defaults (no array geometry) and
with every benchmark array's geometry configured (pose, occlusion tests,
reconstruction), and ``benchmarks/relay.py`` (decode + republish, no filtering), as
subprocesses with the same Zenoh settings, then drives each in turn from this process:
N arrays × 200 fps of 4 fiducials with the paper's noise, ``t_ns`` the scheduled capture
time with 20 µs of jitter (a tracker's clock), latency = receive time of the filtered
frame − the time its raw frame was sent (one host, one clock). Runs
alternate between the targets so that drift in the machine's load hits all alike.
Prints p50/p99 latency and loss for each and the services' ratios to the relay, the
p50/p99 of each one's ``kf_processing_seconds`` histogram (arrival in the callback to
put returned; the relay times itself the same way), and the
largest number of arrays the default service holds at 200 fps with no loss and p99
under 5 ms.

    python benchmarks/latency.py                 # default transport
    python benchmarks/latency.py --low-latency   # Zenoh low-latency unicast
    python benchmarks/latency.py --quick         # shorter runs, for a smoke check
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from dataclasses import dataclass
from pathlib import Path

import msgspec
import numpy as np

from kf_service.transport import Bus, BusSettings
from kf_service.wire import RawFiducial, RawFrame, encode, stream_key

HERE = Path(__file__).resolve().parent
FIDUCIALS_MM = np.array(
    [
        [-180.0, 180.0, 1230.0],
        [170.0, -150.0, 1230.0],
        [50.0, -130.0, 1230.0],
        [70.0, -110.0, 1230.0],
    ]
)
NOISE_STD_MM = (0.15, 0.15, 0.21)
#: Distinct noisy frames cycled through by the sender (5 s at 200 fps).
NOISY_FRAMES = 1000
#: Jitter of the capture timestamps (uniform ±, s): a tracker stamping frames in
#: software; hardware stamps jitter far less.
T_NS_JITTER_S = 20e-6
#: Arrays the geometry-configured service knows (a0 … a15).
GEOMETRY_ARRAYS = 16


def noisy_frames(seed: int = 0) -> list[list[RawFiducial]]:
    """A still array with the paper's noise, as RawFrame fiducial lists."""
    rng = np.random.default_rng(seed)
    z = FIDUCIALS_MM + rng.normal(size=(NOISY_FRAMES, 4, 3)) * np.array(NOISE_STD_MM)
    return [
        [RawFiducial(i + 1, (x, y, w)) for i, (x, y, w) in enumerate(frame)] for frame in z.tolist()
    ]


def zenoh_yaml(low_latency: bool = False) -> str:
    """The ``zenoh`` section every benchmarked service gets: no scouting, on loopback."""
    return f"zenoh:\n  multicast_scouting: false\n  low_latency: {str(low_latency).lower()}\n"


def geometry_yaml() -> str:
    """The ``arrays`` section giving every benchmark array its (centred) geometry."""
    centred = FIDUCIALS_MM - FIDUCIALS_MM.mean(axis=0)
    fiducials = "".join(
        f"      {i + 1}: [{x:.3f}, {y:.3f}, {z:.3f}]\n" for i, (x, y, z) in enumerate(centred)
    )
    return "arrays:\n" + "".join(
        f"  - name: a{k}\n    fiducials:\n{fiducials}" for k in range(GEOMETRY_ARRAYS)
    )


class _Stamp(msgspec.Struct):
    """Just what the receiver needs of a FilteredFrame (the rest is skipped)."""

    seq: int
    t_ns: int


STAMP_DECODER = msgspec.json.Decoder(_Stamp)
FRAMES = noisy_frames()


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@dataclass
class Run:
    """One drive of one target."""

    sent: int
    received: int
    latencies_s: list[float]
    send_rate_ratio: float

    @property
    def loss(self) -> float:
        return 1.0 - self.received / self.sent if self.sent else 0.0

    def percentile(self, q: float) -> float:
        if not self.latencies_s:
            return float("nan")
        ordered = sorted(self.latencies_s)
        return ordered[min(len(ordered) - 1, int(q * len(ordered)))]


class Target:
    """A subprocess listening on its own loopback endpoint."""

    def __init__(self, name: str, argv: list[str], endpoint: str, ready_text: str) -> None:
        self.name = name
        self.endpoint = endpoint
        fd, log_name = tempfile.mkstemp(prefix=f"kf-{name}-", suffix=".log")
        self.log_path = Path(log_name)
        with os.fdopen(fd, "w") as log:  # the child keeps its own copy of the descriptor
            self.proc = subprocess.Popen(argv, stdout=log, stderr=log)
        deadline = time.monotonic() + 15
        while ready_text not in self.log_path.read_text():
            if time.monotonic() > deadline or self.proc.poll() is not None:
                raise RuntimeError(f"{name} did not start:\n{self.log_path.read_text()}")
            time.sleep(0.05)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            self.proc.wait(timeout=10)
        self.log_path.unlink()


def drive(target: Target, n_arrays: int, rate_hz: float, duration_s: float, low: bool) -> Run:
    """Publish to ``target`` for ``duration_s`` and measure what comes back.

    ``t_ns`` is the frame's capture time as a tracker's camera clock gives it: the
    frame's scheduled time, with ``T_NS_JITTER_S`` of uniform jitter, so that a late
    send does not shorten the next interval. Latency is measured from the actual send.
    """
    latencies: list[float] = []
    seen: set[tuple[str, int]] = set()
    sent_ns: dict[tuple[str, int], int] = {}
    lock = threading.Lock()
    warmup = int(0.5 * rate_hz)  # frames before this seq are not measured

    def on_filtered(key: str, payload: bytes) -> None:
        now = time.time_ns()
        stamp = STAMP_DECODER.decode(payload)
        if stamp.seq >= warmup:
            with lock:
                sent = sent_ns.get((key.rsplit("/", 1)[1], stamp.seq))
                if sent is None:
                    return  # a straggler of an earlier run, not sent by this one
                latencies.append((now - sent) * 1e-9)
                seen.add((key, stamp.seq))

    settings = BusSettings(connect=(target.endpoint,), multicast_scouting=False, low_latency=low)
    rng = np.random.default_rng(n_arrays)
    with Bus(settings) as bus:
        bus.subscribe("kf/filtered/bench/**", on_filtered)
        names = [f"a{i}" for i in range(n_arrays)]
        puts = [bus.publisher(stream_key("kf", "raw", "bench", n)) for n in names]
        time.sleep(0.5)
        period = 1.0 / rate_hz
        total = warmup + int(duration_s * rate_hz)
        jitter_ns = (rng.uniform(-1.0, 1.0, total) * T_NS_JITTER_S * 1e9).astype(np.int64)
        capture0_ns = time.time_ns()
        start = t0 = time.perf_counter()
        sent = 0
        for k in range(total):
            if k == warmup:
                t0 = time.perf_counter()
            due = start + k * period
            pause = due - time.perf_counter()
            if pause > 0:
                time.sleep(pause)
            fiducials = FRAMES[k % NOISY_FRAMES]
            t_ns = capture0_ns + round(k * period * 1e9) + int(jitter_ns[k])
            for name, put in zip(names, puts, strict=True):
                payload = encode(RawFrame(seq=k, t_ns=t_ns, fiducials=fiducials))
                with lock:
                    sent_ns[(name, k)] = time.time_ns()
                put(payload)
            if k >= warmup:
                sent += n_arrays
        elapsed = time.perf_counter() - t0
        time.sleep(0.5)  # stragglers
    ratio = (sent / n_arrays / elapsed) / rate_hz if elapsed > 0 else 0.0
    with lock:
        return Run(sent=sent, received=len(seen), latencies_s=latencies, send_rate_ratio=ratio)


def processing_buckets(metrics_url: str) -> list[tuple[float, float]]:
    """``kf_processing_seconds`` from a /metrics page: (upper bound s, cumulative count)."""
    text = urllib.request.urlopen(metrics_url, timeout=5).read().decode()
    buckets: list[tuple[float, float]] = []
    for line in text.splitlines():
        if line.startswith("kf_processing_seconds_bucket"):
            le = line.split('le="')[1].split('"')[0]
            buckets.append((float(le), float(line.split()[-1])))
    return buckets


def bucket_quantile(q: float, buckets: list[tuple[float, float]]) -> tuple[float, float]:
    """The ``q`` quantile of a cumulative histogram: (estimate, upper bound of its bucket), s.

    The estimate interpolates linearly inside the bucket, as Prometheus's
    ``histogram_quantile`` does; the bound is what the buckets alone guarantee.
    """
    rank = q * buckets[-1][1]
    lower, below = 0.0, 0.0
    for upper, count in buckets:
        if count >= rank:
            if math.isinf(upper):
                return lower, upper
            inside = count - below
            return lower + (upper - lower) * ((rank - below) / inside if inside else 1.0), upper
        lower, below = upper, count
    return math.nan, math.inf


def fmt_us(seconds: float) -> str:
    return f"{seconds * 1e6:8.0f}"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--low-latency", action="store_true", help="Zenoh low-latency unicast")
    parser.add_argument("--duration", type=float, default=5.0, help="seconds per run")
    parser.add_argument("--repeats", type=int, default=3, help="runs per target and load")
    parser.add_argument("--quick", action="store_true", help="1 s runs, 1 repeat, short sweep")
    args = parser.parse_args()
    if args.quick:
        args.duration, args.repeats = 1.0, 1
    low = args.low_latency

    zenoh = zenoh_yaml(low)
    config = Path(tempfile.mkstemp(suffix=".yaml")[1])
    config.write_text(zenoh)
    geometry_config = Path(tempfile.mkstemp(suffix=".yaml")[1])
    geometry_config.write_text(zenoh + geometry_yaml())
    services = {}
    for name, path in (("service", config), ("service+geometry", geometry_config)):
        endpoint, metrics_port = f"tcp/127.0.0.1:{free_port()}", free_port()
        argv = [str(Path(sys.executable).parent / "kf-service"), "--config", str(path),
                "--listen", endpoint, "--metrics-port", str(metrics_port)]  # fmt: skip
        services[name] = (Target(name, argv, endpoint, "ready:"), metrics_port)
    service = services["service"][0]
    relay_ep, relay_metrics_port = f"tcp/127.0.0.1:{free_port()}", free_port()
    relay_argv = [sys.executable, str(HERE / "relay.py"), "--listen", relay_ep,
                  "--metrics-port", str(relay_metrics_port)]  # fmt: skip
    relay = Target("relay", relay_argv + (["--low-latency"] if low else []), relay_ep, "ready")
    targets = [services["service"][0], services["service+geometry"][0], relay]
    transport = "low-latency unicast" if low else "default"
    print(f"# transport: {transport}; {args.repeats} × {args.duration:g} s per target and load;"
          " 200 fps, 4 fiducials")  # fmt: skip
    try:
        print("\n| arrays | target | p50 µs | p99 µs | loss | sender rate |")
        print("|---:|---|---:|---:|---:|---:|")
        summary = []
        ports = {name: port for name, (_, port) in services.items()} | {"relay": relay_metrics_port}
        metrics_urls = {name: f"http://127.0.0.1:{port}/metrics" for name, port in ports.items()}
        processing: dict[int, dict[str, list[tuple[float, float]]]] = {}
        for n_arrays in (1, 16):
            runs: dict[str, list[Run]] = {target.name: [] for target in targets}
            before = {name: processing_buckets(url) for name, url in metrics_urls.items()}
            for _ in range(args.repeats):
                for target in targets:
                    runs[target.name].append(drive(target, n_arrays, 200.0, args.duration, low))
            processing[n_arrays] = {
                name: [(bound, count - was) for (bound, count), (_, was)
                       in zip(processing_buckets(url), before[name], strict=True)]
                for name, url in metrics_urls.items()
            }  # fmt: skip
            medians = {}
            for name, rs in runs.items():
                p50 = statistics.median(r.percentile(0.50) for r in rs)
                p99 = statistics.median(r.percentile(0.99) for r in rs)
                loss = max(r.loss for r in rs)
                rate = min(r.send_rate_ratio for r in rs)
                medians[name] = (p50, p99, loss)
                print(f"| {n_arrays} | {name} | {fmt_us(p50)} | {fmt_us(p99)} | "
                      f"{loss:.2%} | {rate:.1%} |")  # fmt: skip
            summary.append((n_arrays, medians))
        print("\n| arrays | target | p50 ratio to relay | p99 ratio to relay |")
        print("|---:|---|---:|---:|")
        for n_arrays, m in summary:
            for name in services:
                print(f"| {n_arrays} | {name} | {m[name][0] / m['relay'][0]:.2f} | "
                      f"{m[name][1] / m['relay'][1]:.2f} |")  # fmt: skip
        print()
        # Each target's own histogram over the runs of each load.
        print("| arrays | target | kf_processing_seconds p50 µs | p99 µs | p99 bucket bound µs"
              " | frames | p50 / p99 ratio to relay |")  # fmt: skip
        print("|---:|---|---:|---:|---:|---:|---:|")
        for n_arrays, by_target in processing.items():
            quantiles = {
                name: (bucket_quantile(0.5, b)[0], *bucket_quantile(0.99, b), b[-1][1])
                for name, b in by_target.items()
            }
            relay_p50, relay_p99 = quantiles["relay"][:2]
            for name, (p50, p99, bound, frames) in quantiles.items():
                ratio = "" if name == "relay" else f"{p50 / relay_p50:.2f} / {p99 / relay_p99:.2f}"
                print(f"| {n_arrays} | {name} | {fmt_us(p50)} | {fmt_us(p99)} | {fmt_us(bound)} "
                      f"| {frames:.0f} | {ratio} |")  # fmt: skip

        print("\n| arrays | p99 µs | loss | sender rate | holds |")
        print("|---:|---:|---:|---:|---|")
        best = 0
        sweep = (1, 4, 16) if args.quick else (1, 2, 4, 6, 8, 12, 16, 24, 32, 48, 64, 96, 128)
        for n_arrays in sweep:
            run = drive(service, n_arrays, 200.0, min(args.duration, 3.0), low)
            holds = run.loss == 0 and run.percentile(0.99) < 5e-3 and run.send_rate_ratio > 0.97
            print(f"| {n_arrays} | {fmt_us(run.percentile(0.99))} | {run.loss:.2%} | "
                  f"{run.send_rate_ratio:.1%} | {'yes' if holds else 'no'} |")  # fmt: skip
            if not holds:
                break
            best = n_arrays
        print(
            f"\nsustained: {best} arrays × 200 fps ({best * 200} frames/s) with no loss, p99 < 5 ms"
        )
    finally:
        for target in targets:
            target.stop()
        config.unlink()
        geometry_config.unlink()
    return 0


if __name__ == "__main__":
    sys.exit(main())
