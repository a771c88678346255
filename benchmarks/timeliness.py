"""Never stale: frame age at a healthy UI under overload, slow consumers and floods.

Starts the real ``kf-service`` (``deploy/or.yaml``'s defaults, scouting off) and the
bare relay (``benchmarks/relay.py``: decode and republish, no filtering, no shedding)
and drives each from this process, in turn, under each condition:

* ``idle``: 16 arrays × 200 fps, nothing else running;
* ``cpu-bound neighbour``: the same with one process spinning a core beside it;
* ``slow UI``: 4 arrays, with a second UI subscribed to ``kf/**`` whose callback
  sleeps 0.3 s (its link fills);
* ``flood``: 4 arrays at 200 fps beside a fifth array flooding as fast as one Python
  publisher can (tens of thousands of frames per second).

Age is receive time at this process's UI minus the raw frame's send time (one host, one
clock): p50 and p99 over the measured arrays, and loss = measured frames sent but never
received. For the service it also prints frames shed (``kf_frames_shed_total``) and the
``overload`` alerts raised. The relay has no age bound: it shows what queueing does.

    python benchmarks/timeliness.py [--duration 5] [--repeats 1] [--quick] [--only flood]
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from faults import scrape, total
from latency import HERE, Run, Target, drive, free_port, zenoh_yaml


@contextmanager
def side_load(*args: str) -> Iterator[None]:
    """Run ``benchmarks/load.py ARGS`` for the duration of the block (stopped by PID)."""
    proc = subprocess.Popen(
        [sys.executable, str(HERE / "load.py"), *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    try:
        assert proc.stdout is not None
        if proc.stdout.readline().strip() != "ready":
            raise RuntimeError(f"load.py {args} did not start")
        time.sleep(0.5)  # a subscriber's declaration reaches the target
        yield
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=3)
        except subprocess.TimeoutExpired:  # a subscriber deep in its sleeping callbacks
            proc.kill()
            proc.wait(timeout=10)


def metric(url: str, name: str) -> float:
    """The sum of every series of ``name`` on a /metrics page."""
    total = 0.0
    text = urllib.request.urlopen(url, timeout=5).read().decode()
    for line in text.splitlines():
        if line.startswith(name + " ") or line.startswith(name + "{"):
            total += float(line.split()[-1])
    return total


def measured_shed(url: str, n_arrays: int) -> float:
    """Frames shed of the measured arrays (bench/a0 …), not of a flood beside them."""
    series = scrape(url)
    return sum(
        total(series, "kf_stream_frames_shed_total", tracker="bench", array=f"a{k}")
        for k in range(n_arrays)
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=5.0, help="seconds per run")
    parser.add_argument("--repeats", type=int, default=1, help="runs per target and condition")
    parser.add_argument("--quick", action="store_true", help="2 s runs")
    parser.add_argument(
        "--only",
        default="idle,busy,slow-subscriber,flood",
        help="comma-separated conditions: idle, busy, slow-subscriber, flood",
    )
    args = parser.parse_args()
    chosen = set(args.only.split(","))
    if args.quick:
        args.duration = 2.0

    config = Path(tempfile.mkstemp(suffix=".yaml")[1])
    config.write_text(zenoh_yaml())
    endpoint, metrics_port = f"tcp/127.0.0.1:{free_port()}", free_port()
    service = Target(
        "service",
        [str(Path(sys.executable).parent / "kf-service"), "--config", str(config),
         "--listen", endpoint, "--metrics-port", str(metrics_port)],
        endpoint,
        "ready:",
    )  # fmt: skip
    metrics_url = f"http://127.0.0.1:{metrics_port}/metrics"
    relay_ep = f"tcp/127.0.0.1:{free_port()}"
    relay = Target(
        "relay",
        [sys.executable, str(HERE / "relay.py"), "--listen", relay_ep,
         "--metrics-port", str(free_port())],
        relay_ep,
        "ready",
    )  # fmt: skip
    conditions = [
        ("idle", 16, ()),
        ("cpu-bound neighbour", 16, ("busy",)),
        ("slow UI (sleeps 0.3 s)", 4, ("slow-subscriber",)),
        ("flood beside 4 arrays", 4, ("flood",)),
    ]
    conditions = [c for c in conditions if (c[2][0] if c[2] else "idle") in chosen]
    print(f"# {args.repeats} × {args.duration:g} s per target and condition; 200 fps, 4 fiducials")
    print("\n| condition | arrays | target | p50 age ms | p99 age ms | lost | shed"
          " (of the measured arrays) | overload raised |")  # fmt: skip
    print("|---|---:|---|---:|---:|---:|---:|---:|")
    try:
        for name, n_arrays, load in conditions:
            for target in (service, relay):
                runs: list[Run] = []
                shed = own = raised = 0.0
                for _ in range(args.repeats):
                    extra = (target.endpoint,) if load and load[0] != "busy" else ()
                    before = (metric(metrics_url, "kf_frames_shed_total"),
                              metric(metrics_url, 'kf_alerts_total{kind="overload"}'),
                              measured_shed(metrics_url, n_arrays))  # fmt: skip
                    with side_load(*load, *extra) if load else _nothing():
                        runs.append(drive(target, n_arrays, 200.0, args.duration, False))
                    if target is service:
                        shed += metric(metrics_url, "kf_frames_shed_total") - before[0]
                        raised += (
                            metric(metrics_url, 'kf_alerts_total{kind="overload"}') - before[1]
                        )
                        own += measured_shed(metrics_url, n_arrays) - before[2]
                p50 = statistics.median(r.percentile(0.50) for r in runs)
                p99 = statistics.median(r.percentile(0.99) for r in runs)
                lost = sum(r.sent - r.received for r in runs)
                sent = sum(r.sent for r in runs)
                shed_text = f"{shed:.0f} ({own:.0f})" if target is service else "—"
                raised_text = f"{raised:.0f}" if target is service else "—"
                print(f"| {name} | {n_arrays} | {target.name} | {p50 * 1e3:.1f} | "
                      f"{p99 * 1e3:.1f} | {lost} of {sent} | {shed_text} "
                      f"| {raised_text} |")  # fmt: skip
                time.sleep(1.0)  # a relay's backlog drains before the next run
    finally:
        service.stop()
        relay.stop()
        config.unlink()
    return 0


@contextmanager
def _nothing() -> Iterator[None]:
    yield


if __name__ == "__main__":
    sys.exit(main())
