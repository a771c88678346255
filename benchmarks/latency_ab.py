"""The daemon now against the daemon at an earlier commit, and the relay, in one run.

``git archive REV service`` is unpacked into a temporary folder as the package
``kf_service`` and put first on the ``PYTHONPATH`` of a second ``kf-service``, started
beside the current one and ``benchmarks/relay.py`` with the same Zenoh settings
(the built-in defaults: no array geometry). ``latency.drive`` then alternates between
the three, ``--repeats`` × ``--duration`` s per target, at 1 and 16 arrays × 200 fps,
and the medians over runs of p50/p99, the worst loss and the ratios to the relay are
printed. What a change did to the daemon, measured on one machine at one time.

    python benchmarks/latency_ab.py 3099415        # against that commit
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

from latency import (  # benchmarks/, beside this script
    HERE,
    Run,
    Target,
    drive,
    free_port,
    zenoh_yaml,
)


def service(name: str, config: Path, pythonpath: Path | None) -> Target:
    """A ``kf-service`` on its own loopback endpoint, from ``pythonpath`` if given."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    code = "import sys; from kf_service.cli import main; sys.exit(main())"
    argv = [sys.executable, "-c", code, "--config", str(config), "--listen", endpoint,
            "--metrics-port", str(free_port())]  # fmt: skip
    if pythonpath is not None:
        argv = ["env", f"PYTHONPATH={pythonpath}", *argv]
    return Target(name, argv, endpoint, "ready:")


def medians(runs: list[Run]) -> tuple[float, float, float]:
    """Median p50 and p99 over ``runs`` (s), and the worst loss."""
    p50 = statistics.median(r.percentile(0.50) for r in runs)
    p99 = statistics.median(r.percentile(0.99) for r in runs)
    return p50, p99, max(r.loss for r in runs)


def unpack(rev: str, into: Path) -> Path:
    """``service/`` at ``rev`` as the package ``kf_service`` under ``into``."""
    archive = subprocess.run(
        ["git", "-C", str(HERE.parent), "archive", rev, "service"], check=True, capture_output=True
    ).stdout
    tar_path = into / "service.tar"
    tar_path.write_bytes(archive)
    with tarfile.open(tar_path) as tar:
        tar.extractall(into, filter="data")
    (into / "service").rename(into / "kf_service")
    return into


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("rev", help="the earlier commit")
    parser.add_argument("--duration", type=float, default=5.0, help="seconds per run")
    parser.add_argument("--repeats", type=int, default=3, help="runs per target and load")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        config = Path(tmp) / "bench.yaml"
        config.write_text(zenoh_yaml())
        old = unpack(args.rev, Path(tmp))
        relay_ep = f"tcp/127.0.0.1:{free_port()}"
        relay_argv = [sys.executable, str(HERE / "relay.py"), "--listen", relay_ep]
        targets = [
            service("now", config, None),
            service(args.rev, config, old),
            Target("relay", relay_argv, relay_ep, "ready"),
        ]
        print(f"# {args.repeats} × {args.duration:g} s per target and load; 200 fps, 4 fiducials")
        print("\n| arrays | target | p50 µs | p99 µs | loss | p50 / p99 ratio to relay |")
        print("|---:|---|---:|---:|---:|---:|")
        try:
            for n_arrays in (1, 16):
                runs: dict[str, list[Run]] = {target.name: [] for target in targets}
                for _ in range(args.repeats):
                    for target in targets:
                        run = drive(target, n_arrays, 200.0, args.duration, False)
                        runs[target.name].append(run)
                relay_p50, relay_p99, _ = medians(runs["relay"])
                for name, rs in runs.items():
                    p50, p99, loss = medians(rs)
                    ratios = f"{p50 / relay_p50:.2f} / {p99 / relay_p99:.2f}"
                    print(f"| {n_arrays} | {name} | {p50 * 1e6:.0f} | {p99 * 1e6:.0f} | "
                          f"{loss:.2%} | {ratios} |", flush=True)  # fmt: skip
        finally:
            for target in targets:
                target.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
