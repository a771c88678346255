"""Capacity: how many arrays at 200 fps each target carries, measured in one run.

A target carries N arrays when, with N arrays of four fiducials at 200 fps for
``--duration`` s, at most 0.1 % of the frames are not answered and the p99 age of the
answers is at most 10 ms. The load comes from ``--senders`` processes
(``benchmarks/load.py arrays``), each a tracker with its share of the arrays, so that
no single Python process is the bottleneck; this process only receives and measures
(age = receive time − the frame's ``t_ns``, its scheduled capture time on this host's
clock). Targets, all started first; the sweep, N = 2, 4, 8, 12, 16, 24, 32, 48, 64,
drives each target in turn at each N (so the host's load weighs on all alike) and
drops a target once it fails twice in a row; its capacity is the largest N it carried:

* ``relay``: ``benchmarks/relay.py``, decode and republish (the baseline);
* ``service``: ``kf-service`` with ``deploy/or.yaml``'s defaults;
* ``service+geometry``: the same with every array's geometry configured (the rigid
  fusion on, as in ``deploy/or.yaml``);
* ``geometry no fusion``: the same with ``filter.fusion.enabled: false``;
* ``2 shards``: two ``kf-service`` processes with ``--shard 0/2`` and ``1/2``.

    python benchmarks/capacity.py [--duration 4] [--senders 2] [--targets relay,service]

It prints each run and, at the end, the largest N each target carried, with the
services' ratios to the relay, by two rules: the issue's (loss ≤ 0.1 %, p99 ≤ 10 ms) and
the same with a frame older than 20 ms at the receiver counted as lost, for every target
alike (the service sheds such a frame by its age bound; the relay delivers it late).
"""

from __future__ import annotations

import argparse
import bisect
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
#: A frame older than this at the receiver is late (``overload.max_age_ms``'s default).
MAX_AGE_S = 0.020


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
    timely: int
    p99_s: float

    @property
    def loss(self) -> float:
        """Frames never answered, a fraction of those sent."""
        return 1.0 - self.received / self.sent if self.sent else 1.0

    @property
    def late_or_lost(self) -> float:
        """Frames not answered within ``MAX_AGE_S``, a fraction of those sent."""
        return 1.0 - self.timely / self.sent if self.sent else 1.0

    @property
    def carried(self) -> bool:
        """The issue's rule: loss ≤ 0.1 % and p99 ≤ 10 ms."""
        return self.loss <= MAX_LOSS and self.p99_s <= MAX_P99_S

    @property
    def carried_timely(self) -> bool:
        """The same with a frame later than ``MAX_AGE_S`` counted as lost, for every
        target alike: the service sheds such a frame, the relay delivers it late."""
        return self.late_or_lost <= MAX_LOSS and self.p99_s <= MAX_P99_S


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
    timely = bisect.bisect_right(ordered, MAX_AGE_S)
    return Result(n_arrays, measured, len(seen), timely, p99)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=4.0, help="measured seconds per run")
    parser.add_argument("--senders", type=int, default=2, help="sender processes")
    parser.add_argument(
        "--targets",
        default="relay,service,service+geometry,geometry no fusion,2 shards",
        help="comma-separated",
    )
    args = parser.parse_args()
    chosen = [t.strip() for t in args.targets.split(",")]
    kf_service = str(Path(sys.executable).parent / "kf-service")
    plain = Path(tempfile.mkstemp(suffix=".yaml")[1])
    plain.write_text(zenoh_yaml())
    geometry = Path(tempfile.mkstemp(suffix=".yaml")[1])
    geometry.write_text(zenoh_yaml() + geometry_yaml(max(SWEEP)))
    unfused = Path(tempfile.mkstemp(suffix=".yaml")[1])
    unfused.write_text(geometry.read_text() + "filter:\n  fusion:\n    enabled: false\n")

    def service(name: str, config: Path, *extra: str) -> Target:
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        instance = name.replace(" ", "-").replace("+", "-")
        argv = [kf_service, "--config", str(config), "--listen", endpoint,
                "--metrics-port", str(free_port()), "--instance", instance,
                *extra]  # fmt: skip
        return Target(name, argv, endpoint, "ready:")

    print(f"# {args.duration:g} s per run, {args.senders} sender processes, 200 fps, "
          f"4 fiducials; carried: loss ≤ {MAX_LOSS:.1%} and p99 ≤ "
          f"{MAX_P99_S * 1e3:g} ms")  # fmt: skip
    print("\n| target | arrays | lost | late (> 20 ms) or lost | p99 age ms | carried |"
          " | carried, late counted as lost |")  # fmt: skip
    print("|---|---:|---:|---:|---:|---|---|")
    # Every target is started first and the sweep interleaves them (N arrays for each in
    # turn, then the next N), so that the load of this shared host weighs on all alike.
    started: dict[str, list[Target]] = {}
    try:
        for name in chosen:
            if name == "relay":
                ep = f"tcp/127.0.0.1:{free_port()}"
                argv = [sys.executable, str(HERE / "relay.py"), "--listen", ep,
                        "--metrics-port", str(free_port())]  # fmt: skip
                started[name] = [Target("relay", argv, ep, "ready")]
            elif name == "service":
                started[name] = [service(name, plain)]
            elif name == "service+geometry":
                started[name] = [service(name, geometry)]
            elif name == "geometry no fusion":
                started[name] = [service(name, unfused)]
            elif name == "2 shards":
                started[name] = [service("shard-0", plain, "--shard", "0/2"),
                                 service("shard-1", plain, "--shard", "1/2")]  # fmt: skip
            else:
                raise SystemExit(f"unknown target {name!r}")
        best = {name: 0 for name in chosen}
        best_timely = {name: 0 for name in chosen}
        failures = {name: 0 for name in chosen}
        for n in SWEEP:
            for name, targets in started.items():
                if failures[name] >= 2:
                    continue
                result = drive([t.endpoint for t in targets], n, args.senders, args.duration)
                print(f"| {name} | {n} | {result.loss:.2%} | {result.late_or_lost:.2%} | "
                      f"{result.p99_s * 1e3:.1f} | {'yes' if result.carried else 'no'} | "
                      f"{'yes' if result.carried_timely else 'no'} |", flush=True)  # fmt: skip
                if result.carried:
                    best[name] = n
                if result.carried_timely:
                    best_timely[name] = n
                if result.carried or result.carried_timely:
                    failures[name] = 0
                else:
                    failures[name] += 1
    finally:
        for targets in started.values():
            for target in targets:
                target.stop()
        plain.unlink()
        geometry.unlink()
        unfused.unlink()
    print("\n| target | arrays carried (issue's rule) | ratio to the relay |"
          " carried, late counted as lost | ratio to the relay |")  # fmt: skip
    print("|---|---:|---:|---:|---:|")
    relay, relay_timely = best.get("relay"), best_timely.get("relay")
    for name in best:
        ratio = f"{best[name] / relay:.2f}" if relay else "—"
        ratio_timely = f"{best_timely[name] / relay_timely:.2f}" if relay_timely else "—"
        print(f"| {name} | {best[name]} | {ratio} | {best_timely[name]} | {ratio_timely} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
