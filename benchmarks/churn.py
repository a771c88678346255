"""Stream-name churn: RSS of kf-service cycling through 20,000 names, at most 4096 live.

A real ``kf-service`` (built-in defaults, scouting off, peer on a loopback endpoint)
with ``limits.max_streams: 4096`` and ``limits.forget_after_s: 1`` gets one RawFrame
(seq 0, four fiducials) on each of ``--names`` distinct keys ``kf/raw/churn/n{i}``, in
order, from a session of this process that also subscribes to ``kf/filtered/**`` (a UI,
so the service's publishers really send). Once 4096 names are live, each new name takes
the place of the one silent longest (silent for more than 1 s at the pace below): the
service drops that stream, undeclares its publisher and retires its series.

Each frame is put with congestion control BLOCK (the bus loses none of them) and paced
so that the service's worker keeps up: at most ``--rate`` names per second (default
2000, so the oldest live name is 2 s silent when its place is taken) and at most
``WINDOW`` frames not yet answered by a filtered frame at the UI. A burst of first
frames would otherwise wait past ``overload.max_age_ms`` and be shed by design.

At the first 4096 names (steady state), every ``--every`` names after that and at the
end, sending pauses until the UI has caught up, and the script prints the service's RSS
(``VmRSS`` of /proc/PID/status), ``kf_arrays``, ``kf_open_publishers``, the per-stream
series, frames received, published, shed and rejected as ``invalid`` (table full), and
the names per second achieved since the last checkpoint and the host's load. Target:
RSS at the end within 10 % of the steady state's.

Before the churn, and after it (the table then full of silent streams), one array
``kf/raw/probe/{before,after}`` runs at 200 fps for ``PROBE_S`` (5 s): frames sent,
filtered frames heard, shed, and p50/p99 age at the UI (receive − send, one clock): what
a live array pays for the table beside it.

    python benchmarks/churn.py [--names 20000] [--rate 2000] [--every 2000]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import zenoh
from faults import BIN, Child, load_text, rss_kib, scrape, total, wait_until
from latency import free_port, zenoh_yaml

from kf_service.transport import Bus, BusSettings
from kf_service.wire import FILTERED_DECODER, RawFiducial, RawFrame, encode

LIVE = 4096
FORGET_AFTER_S = 1.0
#: Frames sent but not yet answered at most (a first frame costs a new filter bank:
#: a few hundred µs, so 4 waiting stay well inside the 20 ms age bound).
WINDOW = 4
#: How long the UI may stay more than ``WINDOW`` behind before the lag is taken as
#: frames that will never be answered (shed, or a filtered frame dropped) and
#: forgiven, s.
LAG_TIMEOUT_S = 0.5
#: The probe: one array at 200 fps for this long, s, before and after the churn.
PROBE_S = 5.0
FIDUCIALS = [
    RawFiducial(1, (-180.0, 180.0, 1230.0)),
    RawFiducial(2, (170.0, -150.0, 1230.0)),
    RawFiducial(3, (50.0, -130.0, 1230.0)),
    RawFiducial(4, (70.0, -110.0, 1230.0)),
]


class Answers:
    """Filtered frames the UI heard (a count)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.heard = 0

    def __call__(self, _key: str, _payload: bytes) -> None:
        with self.lock:
            self.heard += 1

    def count(self) -> int:
        with self.lock:
            return self.heard


@dataclass
class Probe:
    """One array at 200 fps for ``PROBE_S``: what came back and how old."""

    sent: int
    heard: int
    shed: float
    ages_s: list[float]

    def age(self, q: float) -> float:
        """The ``q`` quantile of the ages, s (nan without any)."""
        if not self.ages_s:
            return float("nan")
        ordered = sorted(self.ages_s)
        return ordered[min(len(ordered) - 1, int(q * len(ordered)))]

    def line(self, when: str) -> str:
        heard = f"{self.heard} ({self.heard / self.sent:.1%})"
        ages = f"{self.age(0.5) * 1e3:.1f} | {self.age(0.99) * 1e3:.1f}"
        return f"| {when} | {self.sent} | {heard} | {self.shed:.0f} | {ages} |"


def probe(bus: Bus, url: str, array: str) -> Probe:
    """Publish ``kf/raw/probe/{array}`` at 200 fps for ``PROBE_S`` and time the answers
    (receive at the UI − send, one clock)."""
    sent_ns: dict[int, int] = {}
    ages: list[float] = []
    lock = threading.Lock()

    def on_filtered(_key: str, payload: bytes) -> None:
        now = time.time_ns()
        seq = FILTERED_DECODER.decode(payload).seq
        with lock:
            if seq in sent_ns:
                ages.append((now - sent_ns[seq]) * 1e-9)

    bus.subscribe(f"kf/filtered/probe/{array}", on_filtered)
    put = bus.publisher(f"kf/raw/probe/{array}", drop_when_congested=False)
    time.sleep(0.3)
    t0_ns, start = time.time_ns(), time.monotonic()
    frames = round(PROBE_S * 200)
    for k in range(frames):
        pause = start + k * 0.005 - time.monotonic()
        if pause > 0:
            time.sleep(pause)
        payload = encode(RawFrame(seq=k, t_ns=t0_ns + k * 5_000_000, fiducials=FIDUCIALS))
        with lock:
            sent_ns[k] = time.time_ns()
        put(payload)
    time.sleep(0.5)
    shed = total(scrape(url), "kf_stream_frames_shed_total", tracker="probe", array=array)
    with lock:
        return Probe(frames, len(ages), shed, list(ages))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--names", type=int, default=20_000, help="distinct stream names")
    parser.add_argument("--rate", type=float, default=2000.0, help="names per second at most")
    parser.add_argument("--every", type=int, default=2000, help="names between checkpoints")
    args = parser.parse_args()
    if args.rate * FORGET_AFTER_S >= LIVE:
        parser.error(f"--rate must stay under {LIVE / FORGET_AFTER_S:.0f} names/s, or a new"
                     " name would find every place taken by a stream silent < 1 s")  # fmt: skip
    folder = Path(tempfile.mkdtemp(prefix="kf-churn-"))
    config = folder / "churn.yaml"
    config.write_text(
        zenoh_yaml() + f"limits:\n  max_streams: {LIVE}\n  forget_after_s: {FORGET_AFTER_S}\n"
    )
    endpoint, metrics_port = f"tcp/127.0.0.1:{free_port()}", free_port()
    url = f"http://127.0.0.1:{metrics_port}/metrics"
    print(f"# churn.py: {args.names} names, at most {LIVE} live, forget_after_s"
          f" {FORGET_AFTER_S:g}, ≤ {args.rate:g} names/s; {load_text()} at the start",
          flush=True)  # fmt: skip
    service = Child("kf-service", [str(BIN / "kf-service"), "--config", str(config),
                                   "--listen", endpoint, "--metrics-port", str(metrics_port),
                                   "--instance", "churn"])  # fmt: skip
    rows: list[tuple[int, int, dict[str, float]]] = []
    forgiven = stalls = 0
    answers = Answers()
    try:
        service.wait_for("ready:")
        bus = Bus(BusSettings(connect=(endpoint,), multicast_scouting=False))
        before = probe(bus, url, "before")
        print(f"# probe before the churn: {before.line('before')}; {load_text()}", flush=True)
        bus.subscribe("kf/filtered/churn/**", answers)
        time.sleep(0.5)  # the UI's subscription reaches the service
        checkpoints = {LIVE, args.names, *range(LIVE + args.every, args.names, args.every)}
        print("\n| names sent | RSS MiB | arrays | open publishers | per-stream series"
              " | received | published | shed | rejected invalid | names/s since the last"
              " | load 1 min |")  # fmt: skip
        print("|---:" * 11 + "|", flush=True)
        start = time.monotonic()
        last_sent, last_t = 0, start
        for i in range(args.names):
            due = start + i / args.rate
            pause = due - time.monotonic()
            if pause > 0:
                time.sleep(pause)
            behind_since = time.monotonic()
            while i - answers.count() - forgiven > WINDOW:
                if time.monotonic() - behind_since > LAG_TIMEOUT_S:
                    forgiven += i - answers.count() - forgiven - WINDOW
                    stalls += 1
                    break
                time.sleep(0.0002)
            payload = encode(RawFrame(seq=0, t_ns=time.time_ns(), fiducials=FIDUCIALS))
            bus.session.put(
                f"kf/raw/churn/n{i}", payload, congestion_control=zenoh.CongestionControl.BLOCK
            )
            sent = i + 1
            if sent in checkpoints:
                paused = time.monotonic()
                pace_now = (sent - last_sent) / (paused - last_t)
                wait_until(lambda: answers.count() + forgiven >= sent, 2.0)  # noqa: B023
                time.sleep(0.6)  # the gauges refresh every 0.5 s
                rss = rss_kib(service.pid)
                series = scrape(url)
                values = {
                    name: total(series, name)
                    for name in ("kf_arrays", "kf_open_publishers", "kf_frames_received_total",
                                 "kf_frames_published_total", "kf_frames_shed_total")
                }  # fmt: skip
                values["invalid"] = total(series, "kf_frames_rejected_total", reason="invalid")
                values["series"] = sum(
                    1 for name, _, _ in series if name == "kf_stream_frames_received_total"
                )
                rows.append((sent, rss, values))
                print(f"| {sent} | {rss / 1024:.1f} | {values['kf_arrays']:.0f}"
                      f" | {values['kf_open_publishers']:.0f} | {values['series']:.0f}"
                      f" | {values['kf_frames_received_total']:.0f}"
                      f" | {values['kf_frames_published_total']:.0f}"
                      f" | {values['kf_frames_shed_total']:.0f} | {values['invalid']:.0f}"
                      f" | {pace_now:.0f} | {load_text().split()[2].rstrip(',')} |",
                      flush=True)  # fmt: skip
                # The pause does not count against the pace.
                start += time.monotonic() - paused
                last_sent, last_t = sent, time.monotonic()
        time.sleep(FORGET_AFTER_S + 0.5)  # the last names may give up their places too
        after = probe(bus, url, "after")
        internal = total(scrape(url), "kf_internal_errors_total")
        bus.close()
    finally:
        code = service.stop()
    print(f"\n# {load_text()} at the end; kf-service exit code {code}; UI heard"
          f" {answers.count()} filtered frames of the churn; {stalls} stall(s) of the UI"
          f" forgiven ({forgiven} frames); internal errors {internal:.0f}")  # fmt: skip
    steady, end = rows[0][1], rows[-1][1]
    change = (end - steady) / steady
    print(f"RSS at steady state ({LIVE} live) {steady / 1024:.1f} MiB, after {rows[-1][0]} names"
          f" {end / 1024:.1f} MiB: {change:+.2%} (target within 10 %:"
          f" {'met' if abs(change) <= 0.10 else 'MISSED'})")  # fmt: skip
    print("\nOne array at 200 fps beside the table, empty (before) and full of silent streams"
          " (after):\n")  # fmt: skip
    print("| probe | sent | filtered heard | shed | p50 age ms | p99 age ms |")
    print("|---|---:|---:|---:|---:|---:|")
    print(before.line("before the churn (no other stream)"))
    print(after.line(f"after the churn ({LIVE} silent streams)"))
    config.unlink()
    folder.rmdir()
    return 0


if __name__ == "__main__":
    sys.exit(main())
