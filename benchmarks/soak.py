"""Soak: kf-service for 10 minutes at 8 arrays × 200 fps with occlusions and dropouts.

A real ``kf-service`` (built-in defaults, scouting off, peer on a loopback endpoint)
with the paper array's geometry configured for ``array0`` … ``array3``, so that pose,
occlusion tests and reconstruction run on every array, is fed by two trackers:

* ``kf/raw/drop/array0..3``: a real ``kf-sim --scenario dropout --arrays 4`` for the
  whole run (fiducials missing for 1-5 frames and for 0.5-2 s, whole frames never
  sent: seq gaps);
* ``kf/raw/occ/array0..3``: the ``occlusion`` scenario tiled in this process, 6 s a
  tile with seq and ``t_ns`` running on (no restart): per array and tile one fiducial
  (1 to 4 in turn) is covered from 2 s to 4 s, shifted by 0.5 mm with a 4 mm spike at
  each edge, or, every other tile, not seen at all (reconstruction). ``kf-sim``'s own
  occlusion run has one event, and a looped ``kf-sim`` would restart the stream each
  time.

A UI in this process subscribes to ``kf/filtered/**`` and ``kf/alerts/**`` (so that the
service's puts really go out) and counts what it hears. Every ``--every`` seconds
(default 30) the script prints the service's RSS (``VmRSS`` of /proc/PID/status),
``kf_open_publishers``, ``kf_arrays``, ``kf_internal_errors_total``, frames received,
published, shed, rejected and dropped, and the host's load. At the end: RSS growth after
the first minute (the sample at 60 s against the last one; target < 5 %), internal
errors (target 0) and the accounting received = published + rejected + shed.

    python benchmarks/soak.py [--minutes 10] [--every 30]
"""

from __future__ import annotations

import argparse
import contextlib
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path

from faults import BIN, Child, load_text, rss_kib, scrape, total, wait_until
from latency import free_port, zenoh_yaml

from kf_clients.sim.publish import Message, PaceReport, frame_t_ns, pace, raw_frame
from kf_clients.sim.scenarios import generator
from kf_service.transport import Bus, BusSettings
from kf_service.wire import encode, stream_key

RATE_HZ = 200.0
ARRAYS = 4
#: The occlusion scenario's own length, s (cover from 2 s to 4 s).
TILE_S = 6.0


def geometry_yaml(names: list[str]) -> str:
    """The ``arrays`` section: the paper array's geometry (both scenarios') for ``names``."""
    geometry = generator("occlusion")(duration_s=0.1).geometry_mm
    rows = "".join(
        f"      {i + 1}: [{x!r}, {y!r}, {z!r}]\n" for i, (x, y, z) in enumerate(geometry.tolist())
    )
    return "arrays:\n" + "".join(f"  - name: {name}\n    fiducials:\n{rows}" for name in names)


class OcclusionTracker(threading.Thread):
    """``ARRAYS`` arrays of the occlusion scenario, tile after tile, paced at 200 fps.

    Args:
        bus: the session to publish on (blocking publishers, as ``kf-sim``'s).
        seconds: how long to run, s.
    """

    def __init__(self, bus: Bus, seconds: float) -> None:
        super().__init__(daemon=True)
        self.names = [f"array{i}" for i in range(ARRAYS)]
        self.publishers = {
            i: bus.publisher(stream_key("kf", "raw", "occ", name), drop_when_congested=False)
            for i, name in enumerate(self.names)
        }
        self.frames = round(seconds * RATE_HZ)
        self.halt = threading.Event()
        self.report = PaceReport()
        self.events = {"occluded": 0, "hidden": 0}

    def messages(self) -> Iterator[Message]:
        """Every array's frame ``seq`` in turn, seq 0 … ``frames`` − 1 across the tiles."""
        generate = generator("occlusion")
        t0_ns = time.time_ns()
        seq, tile = 0, 0
        while seq < self.frames:
            hidden = tile % 2 == 1
            scenarios = [
                generate(seed=tile * ARRAYS + i, duration_s=TILE_S, rate_hz=RATE_HZ,
                         fiducial=1 + (tile + i) % 4, hidden=hidden)
                for i in range(ARRAYS)
            ]  # fmt: skip
            self.events["hidden" if hidden else "occluded"] += ARRAYS
            ids = scenarios[0].fiducial_ids.tolist()
            for k in range(scenarios[0].n_frames):
                if seq >= self.frames:
                    return
                t_ns = frame_t_ns(t0_ns, seq, RATE_HZ)
                for i, scenario in enumerate(scenarios):
                    frame = raw_frame(seq, t_ns, ids, scenario.raw_mm[k])
                    yield Message(seq / RATE_HZ, i, encode(frame))
                seq += 1
            tile += 1

    def run(self) -> None:
        self.report = pace(
            self.messages(), self.publishers, speed=1.0, should_stop=self.halt.is_set
        )


class Counted:
    """Messages a UI heard, by stream kind (``filtered``, ``alerts``)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.counts = {"filtered": 0, "alerts": 0}

    def __call__(self, key: str, _payload: bytes) -> None:
        kind = key.split("/", 2)[1]
        with self.lock:
            self.counts[kind] = self.counts.get(kind, 0) + 1


COLUMNS = (
    ("kf_open_publishers", "open publishers"),
    ("kf_arrays", "arrays"),
    ("kf_internal_errors_total", "internal errors"),
    ("kf_frames_received_total", "received"),
    ("kf_frames_published_total", "published"),
    ("kf_frames_shed_total", "shed"),
    ("kf_frames_rejected_total", "rejected"),
    ("kf_frames_dropped_total", "dropped"),
    ("kf_alerts_total", "alerts raised"),
)


def sample(pid: int, url: str) -> tuple[int, dict[str, float]]:
    """The service's RSS (KiB) and the metrics of ``COLUMNS`` now."""
    rss = rss_kib(pid)
    series = scrape(url)
    return rss, {name: total(series, name) for name, _ in COLUMNS}


def balanced(values: dict[str, float]) -> bool:
    """Whether received = published + rejected + shed (the service is done with all)."""
    done = sum(
        values[name]
        for name in (
            "kf_frames_published_total",
            "kf_frames_rejected_total",
            "kf_frames_shed_total",
        )
    )
    return values["kf_frames_received_total"] == done


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=10.0, help="length of the run")
    parser.add_argument("--every", type=float, default=30.0, help="seconds between samples")
    args = parser.parse_args()
    seconds = args.minutes * 60.0
    folder = Path(tempfile.mkdtemp(prefix="kf-soak-"))
    config = folder / "soak.yaml"
    names = [f"array{i}" for i in range(ARRAYS)]
    config.write_text(zenoh_yaml() + geometry_yaml(names))
    endpoint, metrics_port = f"tcp/127.0.0.1:{free_port()}", free_port()
    url = f"http://127.0.0.1:{metrics_port}/metrics"
    print(f"# soak.py: {args.minutes:g} min at {2 * ARRAYS} arrays × {RATE_HZ:.0f} fps,"
          f" a sample every {args.every:g} s; {load_text()} at the start", flush=True)  # fmt: skip
    service = Child("kf-service", [str(BIN / "kf-service"), "--config", str(config),
                                   "--listen", endpoint, "--metrics-port", str(metrics_port),
                                   "--instance", "soak"])  # fmt: skip
    sim: Child | None = None
    ui: Bus | None = None
    samples: list[tuple[float, int, dict[str, float]]] = []
    try:
        service.wait_for("ready:")
        heard = Counted()
        ui = Bus(BusSettings(connect=(endpoint,), multicast_scouting=False))
        ui.subscribe("kf/filtered/**", heard)
        ui.subscribe("kf/alerts/**", heard)
        occlusion = OcclusionTracker(ui, seconds)
        time.sleep(0.5)  # the UI's subscriptions reach the service
        sim = Child("kf-sim", [str(BIN / "kf-sim"), "--scenario", "dropout", "--arrays",
                               str(ARRAYS), "--tracker", "drop", "--duration", f"{seconds:g}",
                               "--connect", endpoint])  # fmt: skip
        occlusion.start()
        start = time.monotonic()
        header = " | ".join(title for _, title in COLUMNS)
        print(f"\n| t s | RSS MiB | {header} | UI filtered | UI alerts | load 1 min |")
        print("|---:" * (len(COLUMNS) + 5) + "|", flush=True)
        k = 0
        while True:
            due = start + k * args.every
            if due > start + seconds + 1e-6:
                break
            time.sleep(max(0.0, due - time.monotonic()))
            rss, values = sample(service.pid, url)
            samples.append((k * args.every, rss, values))
            cells = " | ".join(f"{values[name]:.0f}" for name, _ in COLUMNS)
            with heard.lock:
                ui_counts = dict(heard.counts)
            print(f"| {k * args.every:.0f} | {rss / 1024:.1f} | {cells} | {ui_counts['filtered']}"
                  f" | {ui_counts['alerts']} | {load_text().split()[2].rstrip(',')} |",
                  flush=True)  # fmt: skip
            if service.proc.poll() is not None:
                raise RuntimeError(f"kf-service exited:\n{service.text()}")
            k += 1
        occlusion.halt.set()
        occlusion.join(timeout=10)
        with contextlib.suppress(subprocess.TimeoutExpired):  # it started a little later
            sim.proc.wait(timeout=20)
        sim_code = sim.stop()
        drained = wait_until(lambda: balanced(sample(service.pid, url)[1]), 10.0, period_s=0.5)
        rss_end, end = sample(service.pid, url)
        alert_kinds = {
            labels["kind"]: value
            for name, labels, value in scrape(url)
            if name == "kf_alerts_total" and "kind" in labels
        }
        internal = end["kf_internal_errors_total"]
    finally:
        if ui is not None:
            ui.close()
        if sim is not None:
            sim.stop()
        code = service.stop()
    print(f"\n# {load_text()} at the end; kf-service exit code {code}")
    summary = [line for line in sim.text().splitlines() if "kf-sim:" in line]
    print(f"# kf-sim (exit {sim_code}): {summary[-1] if summary else sim.text()[-500:]}")
    occ_sent = sum(occlusion.report.sent.values())
    print(
        f"# occlusion tracker: {occ_sent} frames in {occlusion.report.elapsed_s:.1f} s,"
        f" late p50 {occlusion.report.lateness.percentile_s(0.5) * 1e3:.2f} ms /"
        f" p99 {occlusion.report.lateness.percentile_s(0.99) * 1e3:.2f} ms;"
        f" {occlusion.events['occluded']} covered and {occlusion.events['hidden']} hidden spans"
    )
    baseline_t = min(60.0, seconds / 2)
    first = next((s for s in samples if s[0] >= baseline_t), samples[-1])
    later = [s for s in samples if s[0] >= first[0]]
    last = samples[-1]
    growth = (last[1] - first[1]) / first[1]
    peak = max(s[1] for s in later)
    print(f"\nRSS at {first[0]:.0f} s {first[1] / 1024:.1f} MiB, at {last[0]:.0f} s"
          f" {last[1] / 1024:.1f} MiB: growth {growth:+.2%} (target < 5 %:"
          f" {'met' if growth < 0.05 else 'MISSED'}); peak after {first[0]:.0f} s"
          f" {peak / 1024:.1f} MiB ({(peak - first[1]) / first[1]:+.2%});"
          f" after the run {rss_end / 1024:.1f} MiB")  # fmt: skip
    kinds = ", ".join(f"{kind} {value:.0f}" for kind, value in alert_kinds.items())
    print(f"alerts raised by kind: {kinds}")
    print(f"internal errors: {internal:.0f} (target 0: {'met' if internal == 0 else 'MISSED'})")
    print(f"accounting: received {end['kf_frames_received_total']:.0f} = published"
          f" {end['kf_frames_published_total']:.0f} + rejected"
          f" {end['kf_frames_rejected_total']:.0f} + shed {end['kf_frames_shed_total']:.0f}:"
          f" {'holds' if drained and balanced(end) else 'DOES NOT HOLD'};"
          f" UI heard {heard.counts['filtered']} filtered frames and"
          f" {heard.counts['alerts']} alert messages")  # fmt: skip
    config.unlink()
    folder.rmdir()
    return 0


if __name__ == "__main__":
    sys.exit(main())
