"""Capacity: how many arrays at 200 fps each target carries, measured in one run.

A target carries N arrays when, with N arrays of four fiducials at 200 fps for
``--duration`` s, at most 0.1 % of the frames are not answered and the p99 age of the
answers is at most 10 ms. The load comes from ``--senders`` processes
(``benchmarks/load.py arrays``), each a tracker with its share of the arrays, so that
no single Python process is the bottleneck; this process only receives and measures
(age = receive time − the frame's ``t_ns``, its scheduled capture time on this host's
clock). Targets, started once and swept in turn, N = 2, 4, 8, 12, 16, 24, 32, 48, 64
until one fails twice in a row:

* ``relay``: ``benchmarks/relay.py``, decode and republish (the baseline);
* ``service``: ``kf-service`` with ``deploy/or.yaml``'s defaults;
* ``service+geometry``: the same with every array's geometry configured;
* ``2 shards``: two ``kf-service`` processes with ``--shard 0/2`` and ``1/2``.

    python benchmarks/capacity.py [--duration 4] [--senders 2] [--targets relay,service]

It prints each run and, at the end, the largest N each target carried, with the
services' ratios to the relay.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from latency import FIDUCIALS_MM, HERE, STAMP_DECODER, Target, free_port, zenoh_yaml

from kf_service.transport import Bus, BusSettings

SWEEP = (2, 4, 8, 12, 16, 24, 32, 48, 64)
MAX_LOSS = 0.001
MAX_P99_S = 0.010


def geometry_yaml(n_arrays: int) -> str:
    """``arrays:`` giving a0 … a{n−1} the benchmark array's (centred) geometry."""
    centred = FIDUCIALS_MM - FIDUCIALS_MM.mean(axis=0)
    rows = "".join(
        f"      {i + 1}: [{x:.3f}, {y:.3f}, {z:.3f}]\n" for i, (x, y, z) in enumerate(centred)
    )
    return "arrays:\n" + "".join(f"  - name: a{k}\n    fiducials:\n{rows}" for k in range(n_arrays))


@dataclass
class Result:
    arrays: int
    sent: int
    received: int
    p99_s: float

    @property
    def loss(self) -> float:
        return 1.0 - self.received / self.sent if self.sent else 1.0

    @property
    def carried(self) -> bool:
        return self.loss <= MAX_LOSS and self.p99_s <= MAX_P99_S


def drive(endpoints: list[str], n_arrays: int, senders: int, duration_s: float) -> Result:
    """N arrays from ``senders`` processes into ``endpoints``; what came back."""
    names = [f"a{i}" for i in range(n_arrays)]
    ages: list[float] = []
    seen: set[tuple[str, int]] = set()
    lock = threading.Lock()
    warmup = 100  # frames per array before the measurement (0.5 s)

    def on_filtered(key: str, payload: bytes) -> None:
        now_ns = time.time_ns()
        stamp = STAMP_DECODER.decode(payload)
        if stamp.seq >= warmup:
            with lock:
                ages.append((now_ns - stamp.t_ns) * 1e-9)
                seen.add((key, stamp.seq))

    settings = BusSettings(connect=tuple(endpoints), multicast_scouting=False)
    with Bus(settings) as bus:
        bus.subscribe("kf/filtered/bench/**", on_filtered)
        time.sleep(0.5)
        start_ns = time.time_ns() + 1_000_000_000
        procs = []
        for k in range(min(senders, n_arrays)):
            share = names[k::senders]
            argv = [sys.executable, str(HERE / "load.py"), "arrays", *endpoints,
                    "--names", ",".join(share), "--duration", str(duration_s + 0.5),
                    "--start-ns", str(start_ns)]  # fmt: skip
            procs.append(
                subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
            )
        sent = 0
        for proc in procs:
            out, _ = proc.communicate(timeout=duration_s + 60)
            sent += int(out.split("sent ")[-1]) if "sent " in out else 0
        time.sleep(0.5)  # the last answers
    measured = sent - warmup * n_arrays
    with lock:
        ordered = sorted(ages)
    p99 = ordered[min(len(ordered) - 1, int(0.99 * len(ordered)))] if ordered else float("inf")
    return Result(n_arrays, measured, len(seen), p99)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=4.0, help="measured seconds per run")
    parser.add_argument("--senders", type=int, default=2, help="sender processes")
    parser.add_argument(
        "--targets", default="relay,service,service+geometry,2 shards", help="comma-separated"
    )
    args = parser.parse_args()
    chosen = [t.strip() for t in args.targets.split(",")]
    kf_service = str(Path(sys.executable).parent / "kf-service")
    plain = Path(tempfile.mkstemp(suffix=".yaml")[1])
    plain.write_text(zenoh_yaml())
    geometry = Path(tempfile.mkstemp(suffix=".yaml")[1])
    geometry.write_text(zenoh_yaml() + geometry_yaml(max(SWEEP)))

    def service(name: str, config: Path, *extra: str) -> Target:
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        argv = [kf_service, "--config", str(config), "--listen", endpoint,
                "--metrics-port", str(free_port()), "--instance", name.replace(" ", "-"),
                *extra]  # fmt: skip
        return Target(name, argv, endpoint, "ready:")

    print(f"# {args.duration:g} s per run, {args.senders} sender processes, 200 fps, "
          f"4 fiducials; carried: loss ≤ {MAX_LOSS:.1%} and p99 ≤ "
          f"{MAX_P99_S * 1e3:g} ms")  # fmt: skip
    print("\n| target | arrays | loss | p99 age ms | carried |")
    print("|---|---:|---:|---:|---|")
    best: dict[str, int] = {}
    try:
        for name in chosen:
            if name == "relay":
                ep = f"tcp/127.0.0.1:{free_port()}"
                argv = [sys.executable, str(HERE / "relay.py"), "--listen", ep,
                        "--metrics-port", str(free_port())]  # fmt: skip
                targets = [Target("relay", argv, ep, "ready")]
            elif name == "service":
                targets = [service(name, plain)]
            elif name == "service+geometry":
                targets = [service(name, geometry)]
            elif name == "2 shards":
                targets = [service("shard-0", plain, "--shard", "0/2"),
                           service("shard-1", plain, "--shard", "1/2")]  # fmt: skip
            else:
                raise SystemExit(f"unknown target {name!r}")
            try:
                best[name] = 0
                failures = 0
                for n in SWEEP:
                    result = drive([t.endpoint for t in targets], n, args.senders, args.duration)
                    print(f"| {name} | {n} | {result.loss:.2%} | {result.p99_s * 1e3:.1f} | "
                          f"{'yes' if result.carried else 'no'} |", flush=True)  # fmt: skip
                    if result.carried:
                        best[name], failures = n, 0
                    else:
                        failures += 1
                        if failures == 2:
                            break
            finally:
                for target in targets:
                    target.stop()
    finally:
        plain.unlink()
        geometry.unlink()
    print("\n| target | arrays carried | ratio to the relay |")
    print("|---|---:|---:|")
    relay = best.get("relay")
    for name, n in best.items():
        ratio = f"{n / relay:.2f}" if relay else "—"
        print(f"| {name} | {n} | {ratio} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
