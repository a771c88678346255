"""End-to-end latency of kf-service against a bare relay, in one run, on loopback.

Starts the real ``kf-service`` and ``benchmarks/relay.py`` (decode + republish, no
filtering) as subprocesses with the same Zenoh settings, then drives each in turn from
this process: N arrays × 200 fps of 4 fiducials, ``t_ns`` stamped at send, latency =
receive time − ``t_ns`` of the filtered frame (one host, one clock). Runs alternate
service/relay so that drift in the machine's load hits both alike. Prints p50/p99
latency and loss for both and their ratio, the service's own ``kf_processing_seconds``
p99 (from its /metrics histogram), and the largest number of arrays the service holds
at 200 fps with no loss and p99 under 5 ms.

    python benchmarks/latency.py                 # default transport
    python benchmarks/latency.py --low-latency   # Zenoh low-latency unicast
    python benchmarks/latency.py --quick         # shorter runs, for a smoke check
"""

from __future__ import annotations

import argparse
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

from kf_service.transport import Bus, BusSettings
from kf_service.wire import RawFiducial, RawFrame, encode, stream_key

HERE = Path(__file__).resolve().parent
FIDUCIALS = [
    RawFiducial(1, (-180.0, 180.0, 1230.0)),
    RawFiducial(2, (170.0, -150.0, 1230.0)),
    RawFiducial(3, (50.0, -130.0, 1230.0)),
    RawFiducial(4, (70.0, -110.0, 1230.0)),
]


class _Stamp(msgspec.Struct):
    """Just what the receiver needs of a FilteredFrame (the rest is skipped)."""

    seq: int
    t_ns: int


STAMP_DECODER = msgspec.json.Decoder(_Stamp)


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
    """Publish to ``target`` for ``duration_s`` and measure what comes back."""
    latencies: list[float] = []
    seen: set[tuple[str, int]] = set()
    lock = threading.Lock()
    warmup = int(0.5 * rate_hz)  # frames before this seq are not measured

    def on_filtered(key: str, payload: bytes) -> None:
        now = time.time_ns()
        stamp = STAMP_DECODER.decode(payload)
        if stamp.seq >= warmup:
            with lock:
                latencies.append((now - stamp.t_ns) * 1e-9)
                seen.add((key, stamp.seq))

    settings = BusSettings(connect=(target.endpoint,), multicast_scouting=False, low_latency=low)
    with Bus(settings) as bus:
        bus.subscribe("kf/filtered/bench/**", on_filtered)
        names = [f"a{i}" for i in range(n_arrays)]
        puts = [bus.publisher(stream_key("kf", "raw", "bench", n)) for n in names]
        time.sleep(0.5)
        period = 1.0 / rate_hz
        total = warmup + int(duration_s * rate_hz)
        start = t0 = time.perf_counter()
        sent = 0
        for k in range(total):
            if k == warmup:
                t0 = time.perf_counter()
            due = start + k * period
            pause = due - time.perf_counter()
            if pause > 0:
                time.sleep(pause)
            for put in puts:
                put(encode(RawFrame(seq=k, t_ns=time.time_ns(), fiducials=FIDUCIALS)))
            if k >= warmup:
                sent += n_arrays
        elapsed = time.perf_counter() - t0
        time.sleep(0.5)  # stragglers
    ratio = (sent / n_arrays / elapsed) / rate_hz if elapsed > 0 else 0.0
    with lock:
        return Run(sent=sent, received=len(seen), latencies_s=latencies, send_rate_ratio=ratio)


def processing_p99_s(metrics_url: str) -> tuple[float, int]:
    """p99 upper bound of kf_processing_seconds from its buckets, and the sample count."""
    text = urllib.request.urlopen(metrics_url, timeout=5).read().decode()
    buckets: list[tuple[float, float]] = []
    for line in text.splitlines():
        if line.startswith("kf_processing_seconds_bucket"):
            le = line.split('le="')[1].split('"')[0]
            buckets.append((float(le), float(line.split()[-1])))
    total = buckets[-1][1]
    for upper, count in buckets:
        if count >= 0.99 * total:
            return upper, int(total)
    return float("inf"), int(total)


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

    config = Path(tempfile.mkstemp(suffix=".yaml")[1])
    config.write_text(f"zenoh:\n  multicast_scouting: false\n  low_latency: {str(low).lower()}\n")
    svc_ep, relay_ep, metrics_port = (
        f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}", free_port(),
    )  # fmt: skip
    service = Target(
        "service",
        [str(Path(sys.executable).parent / "kf-service"), "--config", str(config),
         "--listen", svc_ep, "--metrics-port", str(metrics_port)],
        svc_ep,
        "ready:",
    )  # fmt: skip
    relay_argv = [sys.executable, str(HERE / "relay.py"), "--listen", relay_ep]
    relay = Target("relay", relay_argv + (["--low-latency"] if low else []), relay_ep, "ready")
    metrics_url = f"http://127.0.0.1:{metrics_port}/metrics"
    transport = "low-latency unicast" if low else "default"
    print(f"# transport: {transport}; {args.repeats} × {args.duration:g} s per target and load;"
          " 200 fps, 4 fiducials")  # fmt: skip
    try:
        print("\n| arrays | target | p50 µs | p99 µs | loss | sender rate |")
        print("|---:|---|---:|---:|---:|---:|")
        summary = []
        for n_arrays in (1, 16):
            runs: dict[str, list[Run]] = {"service": [], "relay": []}
            for _ in range(args.repeats):
                for target in (service, relay):
                    runs[target.name].append(drive(target, n_arrays, 200.0, args.duration, low))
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
        print("\n| arrays | p50 ratio service/relay | p99 ratio service/relay |")
        print("|---:|---:|---:|")
        for n_arrays, m in summary:
            print(f"| {n_arrays} | {m['service'][0] / m['relay'][0]:.2f} | "
                  f"{m['service'][1] / m['relay'][1]:.2f} |")  # fmt: skip
        p99, count = processing_p99_s(metrics_url)
        print(f"\nkf_processing_seconds p99 ≤ {p99 * 1e6:.0f} µs (bucket bound, {count} frames)")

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
        service.stop()
        relay.stop()
        config.unlink()
    return 0


if __name__ == "__main__":
    sys.exit(main())
