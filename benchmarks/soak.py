"""Soak: kf-service for 10 minutes at 8 arrays × 200 fps with occlusions and dropouts.

A real ``kf-service`` (built-in defaults, scouting off, peer on a loopback endpoint)
with the paper array's geometry configured for ``array0`` … ``array3``, so that pose,
occlusion tests and reconstruction run on every array, is fed by two trackers:

* ``kf/raw/occlusion/array0..3``: the ``occlusion`` scenario, 6 s a tile: per array
  and tile one fiducial (1 to 4 in turn) is covered from 2 s to 4 s, shifted by 0.5 mm
  with a 4 mm spike at each edge, or, every other tile, not seen at all
  (reconstruction);
* ``kf/raw/dropout/array0..3``: the ``dropout`` scenario, 10 s a tile (fiducials
  missing for 1-5 frames and for 0.5-2 s, whole frames never sent: seq gaps), every
  other tile played backwards so that the array stays near its start pose.

Each tracker is this script in a process of its own (``--tracker``), publishing with
``kf-sim``'s scenarios, payloads and paced loop, tile after tile with seq and ``t_ns``
running on (no restart). ``kf-sim`` itself plays one scenario run: its occlusion run
has one event, a looped ``kf-sim`` would restart the stream each time, and its
dropout run of 10 minutes follows the paper's constant acceleration out of the
service's 10 m bound at about 420 s (every frame after that is rejected as
``invalid``: the first soak run showed it).

A UI in this process subscribes to ``kf/filtered/**`` and ``kf/alerts/**`` (so that the
service's puts really go out) and counts what it hears. Every ``--every`` seconds
(default 30) the script prints the service's RSS (``VmRSS`` of /proc/PID/status),
``kf_open_publishers``, ``kf_arrays``, ``kf_internal_errors_total``, frames received,
published, shed, rejected and dropped, and the host's load. At the end: RSS growth after
the first minute (the sample at 60 s against the last one; target < 5 %), internal
errors (target 0), the accounting received = published + rejected + shed, frames lost
between trackers and service, and how often the UI saw the service's liveliness token
vanish (a link that missed its 1 s lease, e.g. in a stall of the host).

    python benchmarks/soak.py [--minutes 10] [--every 30]
"""

from __future__ import annotations

import argparse
import contextlib
import re
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path

from faults import BIN, Child, load_text, rss_kib, scrape, total, wait_until
from latency import free_port, zenoh_yaml

from kf_clients.sim.publish import Message, StopFlag, frame_t_ns, pace, raw_frame
from kf_clients.sim.scenarios import generator
from kf_service.transport import Bus, BusSettings
from kf_service.wire import encode, stream_key

RATE_HZ = 200.0
ARRAYS = 4


def geometry_yaml(names: list[str]) -> str:
    """The ``arrays`` section: the paper array's geometry (both scenarios') for ``names``."""
    geometry = generator("occlusion")(duration_s=0.1).geometry_mm
    rows = "".join(
        f"      {i + 1}: [{x!r}, {y!r}, {z!r}]\n" for i, (x, y, z) in enumerate(geometry.tolist())
    )
    return "arrays:\n" + "".join(f"  - name: {name}\n    fiducials:\n{rows}" for name in names)


#: Each scenario's tile: its own length, s.
TILE_S = {"occlusion": 6.0, "dropout": 10.0}


def tiles(scenario: str, seconds: float) -> Iterator[Message]:
    """``ARRAYS`` arrays of ``scenario``, tile after tile, seq and ``t_ns`` running on.

    ``occlusion`` (a still array): per array and tile, one fiducial (1 to 4 in turn) is
    covered from 2 s to 4 s, shifted by 0.5 mm with a 4 mm spike at each edge, or, every
    other tile, not seen at all. ``dropout`` (the paper's slowly accelerating array):
    every other tile is played backwards, so that the array goes back and forth along
    the first 10 s of the paper's path (played forwards for 10 minutes it would leave
    the service's 10 m bound at about 420 s); its missing fiducials and unsent frames
    come with it. Each tile draws its noise and events from its own seed.
    """
    generate = generator(scenario)
    t0_ns = time.time_ns()
    frames = round(seconds * RATE_HZ)
    seq, tile = 0, 0
    while seq < frames:
        if scenario == "occlusion":
            made = [
                generate(seed=tile * ARRAYS + i, duration_s=TILE_S[scenario], rate_hz=RATE_HZ,
                         fiducial=1 + (tile + i) % 4, hidden=tile % 2 == 1)
                for i in range(ARRAYS)
            ]  # fmt: skip
            raws = [m.raw_mm for m in made]
            sent = [m.frame_sent for m in made]
        else:
            made = [generate(seed=tile * ARRAYS + i, duration_s=TILE_S[scenario],
                             rate_hz=RATE_HZ) for i in range(ARRAYS)]  # fmt: skip
            step = -1 if tile % 2 else 1
            raws = [m.raw_mm[::step] for m in made]
            sent = [m.frame_sent[::step] for m in made]
        ids = made[0].fiducial_ids.tolist()
        for k in range(made[0].n_frames):
            if seq >= frames:
                return
            t_ns = frame_t_ns(t0_ns, seq, RATE_HZ)
            for i in range(ARRAYS):
                if sent[i][k]:
                    yield Message(seq / RATE_HZ, i, encode(raw_frame(seq, t_ns, ids, raws[i][k])))
            seq += 1
        tile += 1


def run_tracker(scenario: str, endpoint: str, seconds: float) -> int:
    """The tracker process: publish ``tiles`` on ``kf/raw/{scenario}/array*`` until done
    or SIGTERM; print ``ready`` once connected and a summary line at the end."""
    stop = StopFlag().install()
    with Bus(BusSettings(connect=(endpoint,), multicast_scouting=False)) as bus:
        publishers = {
            i: bus.publisher(stream_key("kf", "raw", scenario, f"array{i}"),
                             drop_when_congested=False)
            for i in range(ARRAYS)
        }  # fmt: skip
        print("ready", flush=True)
        report = pace(tiles(scenario, seconds), publishers, speed=1.0, should_stop=stop)
    per_array = ", ".join(f"array{i} {report.sent.get(i, 0)}" for i in range(ARRAYS))
    late = report.lateness
    print(f"tracker {scenario}: sent {per_array} in {report.elapsed_s:.1f} s; sent late by"
          f" p50 {late.percentile_s(0.5) * 1e3:.2f} ms, p99 {late.percentile_s(0.99) * 1e3:.2f}"
          f" ms, max {late.max_s * 1e3:.0f} ms", flush=True)  # fmt: skip
    return 0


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
    parser.add_argument("--tracker", choices=sorted(TILE_S), help=argparse.SUPPRESS)
    parser.add_argument("--endpoint", help=argparse.SUPPRESS)
    args = parser.parse_args()
    seconds = args.minutes * 60.0
    if args.tracker:  # one of the two tracker processes this script starts
        return run_tracker(args.tracker, args.endpoint, seconds)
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
    trackers: dict[str, Child] = {}
    ui: Bus | None = None
    samples: list[tuple[float, int, dict[str, float]]] = []
    try:
        service.wait_for("ready:")
        heard = Counted()
        ui = Bus(BusSettings(connect=(endpoint,), multicast_scouting=False))
        ui.subscribe("kf/filtered/**", heard)
        ui.subscribe("kf/alerts/**", heard)
        # A link that misses its lease (1 s) is closed: the UI sees the token go.
        flaps: list[tuple[float, bool]] = []
        ui.watch_liveliness(
            "kf/service/soak", lambda _key, alive: flaps.append((time.monotonic(), alive))
        )
        time.sleep(0.5)  # the UI's subscriptions reach the service
        for scenario in TILE_S:
            trackers[scenario] = Child(f"tracker {scenario}", [
                sys.executable, str(Path(__file__).resolve()), "--tracker", scenario,
                "--endpoint", endpoint, "--minutes", str(args.minutes)])  # fmt: skip
        for tracker in trackers.values():
            tracker.wait_for("ready")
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
        summaries = {}
        for scenario, tracker in trackers.items():
            with contextlib.suppress(subprocess.TimeoutExpired):  # done within a second
                tracker.proc.wait(timeout=20)
            tracker.stop()
            lines = [line for line in tracker.text().splitlines() if line.startswith("tracker")]
            summaries[scenario] = lines[-1] if lines else tracker.text()[-500:]
        drained = wait_until(lambda: balanced(sample(service.pid, url)[1]), 10.0, period_s=0.5)
        rss_end, end = sample(service.pid, url)
        series = scrape(url)
        received = {
            (labels["tracker"], labels["array"]): value
            for name, labels, value in series
            if name == "kf_stream_frames_received_total"
        }
        by_label = {
            title: ", ".join(
                f"{labels[label]} {value:.0f}" for name, labels, value in series
                if name == metric and label in labels
            )
            for title, metric, label in (("alerts raised", "kf_alerts_total", "kind"),
                                         ("rejected", "kf_frames_rejected_total", "reason"))
        }  # fmt: skip
        internal = end["kf_internal_errors_total"]
    finally:
        if ui is not None:
            ui.close()
        for tracker in trackers.values():
            tracker.stop()
        code = service.stop()
    print(f"\n# {load_text()} at the end; kf-service exit code {code}")
    sent: dict[tuple[str, str], int] = {}
    for scenario, summary in summaries.items():
        print(f"# {summary}")
        for name, count in re.findall(r"(array\d+) (\d+)", summary):
            sent[(scenario, name)] = int(count)
    print("# per stream, frames sent by the tracker − received by the service (lost on the"
          " way; the dropout scenario's own gaps are never sent): " + ", ".join(
              f"{t}/{a} {n - received.get((t, a), 0):.0f}" for (t, a), n in sorted(sent.items())
          ))  # fmt: skip
    gone = [when - start for when, alive in flaps if not alive]
    print(f"# the service's liveliness token vanished at the UI {len(gone)} time(s)"
          + (": at " + ", ".join(f"{t:.1f} s" for t in gone) if gone else ""))  # fmt: skip
    warnings = [line for line in service.text().splitlines() if " WARNING " in line]
    print(f"# kf-service logged {len(warnings)} warning line(s)"
          + "".join(f"\n#   {line}" for line in warnings[:10]))  # fmt: skip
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
    for title, text in by_label.items():
        print(f"{title} by kind: {text}")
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
