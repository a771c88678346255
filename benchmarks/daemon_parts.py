"""Where a frame's time goes inside the running daemon, beside the relay's, in one run.

The real ``kf-service`` (built-in defaults, no geometry) and ``benchmarks/relay.py`` are
started as children of this script with a few of their functions wrapped in timers
(the child mode below), driven in turn at 1 array × 200 fps (``latency.drive``) for
two runs of ``--duration`` s each, and stopped; each then prints the median, p90 and p99 of
every timed part over the second run's frames (the first run builds the shared start
paths, as a fresh daemon's first stream does). ``in callback`` is the whole Zenoh
callback of each, the figure to compare: it runs on a cold cache, once every 5 ms,
which ``benchmarks/frame_cost.py`` (the same work back to back) does not show.

    python benchmarks/daemon_parts.py
"""

from __future__ import annotations

import argparse
import json
import signal
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from latency import Target, drive, free_port, zenoh_yaml  # benchmarks/, beside this script

MARK = "PARTS "

_times: dict[str, list[int]] = {}


def _timer(label: str, inner: Callable[..., Any]) -> Callable[..., Any]:
    """``inner``, with each call's duration (ns) kept under ``label``."""
    _times.setdefault(label, [])  # the report lists parts in the order they were wrapped

    def timed(*args: Any, **kwargs: Any) -> Any:
        start = time.perf_counter_ns()
        try:
            return inner(*args, **kwargs)
        finally:
            _times.setdefault(label, []).append(time.perf_counter_ns() - start)

    return timed


def _timed(owner: Any, name: str, label: str) -> None:
    """Time every call of ``owner.name`` under ``label``."""
    setattr(owner, name, _timer(label, getattr(owner, name)))


def _time_publish(label: str) -> None:
    """Time every put of the publishers that ``Bus.publisher`` hands out."""
    from kf_service import transport

    declare = transport.Bus.publisher

    def publisher(self: transport.Bus, key: str, **kwargs: Any) -> Callable[[bytes], None]:
        put: Callable[[bytes], None] = _timer(label, declare(self, key, **kwargs))
        return put

    transport.Bus.publisher = publisher  # type: ignore[method-assign]


def _report(skip: int) -> None:
    """Print the parts' figures, without each part's first ``skip`` calls."""
    parts = {label: sorted(ns[skip:]) for label, ns in _times.items()}
    summary = {
        label: (
            statistics.median(ns) * 1e-3,
            ns[int(0.9 * len(ns))] * 1e-3,
            ns[int(0.99 * len(ns))] * 1e-3,
            len(ns),
        )
        for label, ns in parts.items()
        if ns
    }
    print(MARK + json.dumps(summary), flush=True)


def child(kind: str, skip: int, argv: list[str]) -> int:
    """Run the service or the relay with its parts timed; report them when it stops."""
    if kind == "service":
        from kf_service import app, cli, pipeline
        from kf_service.core import adaptive, tracker

        _timed(app.Service, "on_raw", "in callback")
        _timed(pipeline.ArrayPipeline, "on_frame", "pipeline.on_frame")
        _timed(tracker.ArrayTracker, "step", "tracker.step")
        _timed(adaptive.MotionAdaptiveFilter, "propose", "two banks: propose")
        _timed(adaptive.MotionAdaptiveFilter, "take", "two banks: take")
        _timed(pipeline.ArrayPipeline, "_filtered", "FilteredFrame built")
        _time_publish("publish (Zenoh put)")
        try:
            return cli.main(argv)
        finally:
            _report(skip)
    import relay

    from kf_service import transport

    subscribe = transport.Bus.subscribe

    def timed_subscribe(
        self: transport.Bus, key_expr: str, on_message: Callable[[str, bytes], None]
    ) -> None:
        subscribe(self, key_expr, _timer("in callback", on_message))

    transport.Bus.subscribe = timed_subscribe  # type: ignore[method-assign]
    _time_publish("publish (Zenoh put)")
    sys.argv = ["relay.py", *argv]
    try:
        return relay.main()
    finally:
        _report(skip)


def measured(target: Target, duration_s: float) -> tuple[float, dict[str, list[float]]]:
    """Drive ``target`` twice, stop it; its p50 latency (s) of the second run and parts."""
    drive(target, 1, 200.0, duration_s, False)
    run = drive(target, 1, 200.0, duration_s, False)
    target.proc.send_signal(signal.SIGTERM)
    target.proc.wait(timeout=10)
    lines = [line for line in target.log_path.read_text().splitlines() if line.startswith(MARK)]
    target.stop()
    parts: dict[str, list[float]] = json.loads(lines[-1][len(MARK) :]) if lines else {}
    return run.percentile(0.5), parts


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=5.0, help="seconds per run")
    parser.add_argument("--child", choices=["service", "relay"], help=argparse.SUPPRESS)
    parser.add_argument("--skip", type=int, default=0, help=argparse.SUPPRESS)
    args, rest = parser.parse_known_args()
    if args.child:
        return child(args.child, args.skip, rest)
    # The first run's frames (its warm-up and timed part) are left out.
    skip = int(0.5 * 200) + int(args.duration * 200)
    me = [sys.executable, str(Path(__file__).resolve()), "--skip", str(skip)]
    with tempfile.TemporaryDirectory() as tmp:
        config = Path(tmp) / "bench.yaml"
        config.write_text(zenoh_yaml())
        service_ep, relay_ep = (f"tcp/127.0.0.1:{free_port()}" for _ in range(2))
        service_argv = [*me, "--child", "service", "--config", str(config),
                        "--listen", service_ep, "--metrics-port", str(free_port())]  # fmt: skip
        relay_argv = [*me, "--child", "relay", "--listen", relay_ep]
        results = {}
        for name, argv, endpoint, ready in (
            ("service", service_argv, service_ep, "ready:"),
            ("relay", relay_argv, relay_ep, "ready"),
        ):
            results[name] = measured(Target(name, argv, endpoint, ready), args.duration)
    print("| process | part | median µs | p90 µs | p99 µs | calls |")
    print("|---|---|---:|---:|---:|---:|")
    for name, (p50_s, parts) in results.items():
        for label, (median, p90, p99, calls) in parts.items():
            print(f"| {name} | {label} | {median:.0f} | {p90:.0f} | {p99:.0f} | {calls:.0f} |")
        print(f"| {name} | end-to-end latency p50 | {p50_s * 1e6:.0f} | | | |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
