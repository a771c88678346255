"""``kf-sim --demo``: a newcomer's first run, from nothing to the paper's table.

With ``--connect``/``--listen`` it looks there for a running kf-service (a liveliness
token on ``{prefix}/service/*``, 1 s) and uses it; without them, or if none answers, it
never goes looking on the network (the theatre's own service must not receive simulated
frames) and starts its own on loopback (built-in defaults, which equal
``deploy/or.yaml``, with scouting off, metrics on a free port and the paper array's
geometry, so that its pose is fused), streams the ``paper`` scenario with truth, prints
a live line per second, and ends with the paper's table computed from the filtered
frames that came back, next to the paper's printed values; where the service fused the
pose, the same table again for each fiducial's own filter (``FilteredFrame.own``).
The service it started is stopped by PID (SIGTERM, ≤ 5 s) on the way out, whatever
happened. Exit 0 when the run completes, 1 when the service does not
come up within ``START_TIMEOUT_S`` (its stderr is printed).
"""

from __future__ import annotations

import argparse
import math
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import msgspec
import numpy as np
from numpy.typing import NDArray

from kf_service.bus_flags import settings_from_args
from kf_service.transport import Bus, BusSettings
from kf_service.wire import ALERT_DECODER, FILTERED_DECODER, liveliness_key, stream_key

from ..analysis import error_table
from .cli import build_scenarios
from .publish import Message, pace, scenario_messages, scenario_publishers
from .scenarios.base import Scenario
from .scenarios.paper import BURN_IN_FRAMES, PAPER_FIDUCIALS_MM, PAPER_TABLE

START_TIMEOUT_S = 10.0
STOP_TIMEOUT_S = 5.0
#: After the last raw frame, wait for the filtered ones while they keep coming (a busy
#: service works through a backlog, and closing the bus now would discard it), until
#: none came for DRAIN_IDLE_S or DRAIN_MAX_S has passed, s.
DRAIN_IDLE_S = 1.0
DRAIN_MAX_S = 30.0
AXES = "XYZ"


class DemoError(RuntimeError):
    """The demo's kf-service did not come up (the message holds its stderr)."""


# -- the service the demo starts ---------------------------------------------------------


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def service_command() -> list[str]:
    """How to run kf-service: the script beside this python, on PATH, or the module."""
    local = Path(sys.executable).parent / "kf-service"
    if local.exists():
        return [str(local)]
    found = shutil.which("kf-service")
    return [found] if found else [sys.executable, "-m", "kf_service.cli"]


@dataclass
class StartedService:
    """A kf-service subprocess the demo owns."""

    proc: subprocess.Popen[bytes]
    endpoint: str
    metrics_url: str
    instance: str
    log_path: Path

    def log(self) -> str:
        """What the service wrote on stderr so far."""
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def stop(self) -> int | None:
        """SIGTERM by PID and wait ≤ ``STOP_TIMEOUT_S``; SIGKILL if it hangs."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=STOP_TIMEOUT_S)
        return self.proc.returncode


def paper_array_yaml(name: str = "array0") -> str:
    """The ``arrays:`` section naming the paper's four fiducials (ids 1-4, mm)."""
    rows = "".join(
        f"      {fid}: [{x!r}, {y!r}, {z!r}]\n"
        for fid, (x, y, z) in enumerate(PAPER_FIDUCIALS_MM.tolist(), start=1)
    )
    return f"arrays:\n  - name: {name}\n    fiducials:\n{rows}"


@contextmanager
def started_service(prefix: str, workdir: Path) -> Iterator[StartedService]:
    """Start kf-service on loopback and wait until its liveliness token is visible.

    Raises:
        DemoError: it exited, or did not show up within ``START_TIMEOUT_S``.
    """
    port, metrics_port = free_port(), free_port()
    config = workdir / "demo.yaml"
    # Built-in defaults, kept off the site network: no scouting, metrics on loopback;
    # and the paper array's geometry, so that its pose is fused (``filter.fusion``).
    config.write_text(
        f"zenoh:\n  prefix: {prefix}\n  multicast_scouting: false\nmetrics:\n  bind: 127.0.0.1\n"
        + paper_array_yaml()
    )
    log_path = workdir / "kf-service.log"
    instance = f"demo{port}"
    with log_path.open("wb") as log_file:  # the child keeps its own descriptor
        proc = subprocess.Popen(
            [*service_command(), "--config", str(config), "--listen", f"tcp/127.0.0.1:{port}",
             "--metrics-port", str(metrics_port), "--instance", instance],
            stdout=subprocess.DEVNULL,
            stderr=log_file,
            # Its own session: a Ctrl-C in the terminal reaches the demo only, which then
            # prints its table while the service still answers, and stops it itself.
            start_new_session=True,
        )  # fmt: skip
    service = StartedService(
        proc,
        f"tcp/127.0.0.1:{port}",
        f"http://127.0.0.1:{metrics_port}/metrics",
        instance,
        log_path,
    )
    try:
        yield service
    finally:
        service.stop()


#: The service's counters the demo reports, as Prometheus series name prefixes.
COUNTERS = {
    "kf_frames_received_total": "received",
    "kf_frames_published_total": "published",
    "kf_frames_shed_total": "shed",
    "kf_frames_rejected_total": "rejected",
    "kf_frames_dropped_total": "seq gaps",
}


def service_counters(metrics_url: str) -> str:
    """``received N, published N, ...`` from one scrape of the service's /metrics.

    Rejections are summed over their reasons. An unreachable endpoint gives a note,
    not an error: the counters are a courtesy, the table is the result.
    """
    try:
        with urllib.request.urlopen(metrics_url, timeout=2.0) as response:
            text = response.read().decode()
    except OSError as exc:
        return f"metrics unavailable ({exc})"
    totals = dict.fromkeys(COUNTERS, 0.0)
    for line in text.splitlines():
        name = line.split("{", 1)[0].split(" ", 1)[0]
        if name in totals:
            totals[name] += float(line.rsplit(" ", 1)[1])
    return ", ".join(f"{label} {totals[name]:.0f}" for name, label in COUNTERS.items())


def wait_until_alive(bus: Bus, service: StartedService, prefix: str) -> None:
    """Poll the service's liveliness token until ``START_TIMEOUT_S`` has passed."""
    key = liveliness_key(prefix, service.instance)
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline:
        if service.proc.poll() is not None:
            raise DemoError(f"kf-service exited with {service.proc.returncode}:\n{service.log()}")
        if bus.alive(key, timeout_s=0.5):
            return
        time.sleep(0.1)
    raise DemoError(f"kf-service did not come up within {START_TIMEOUT_S:.0f} s:\n{service.log()}")


# -- what comes back -----------------------------------------------------------------------


class Collector:
    """Filtered positions by seq and the alerts seen.

    The Zenoh callbacks only append the payload (a slow subscriber would back up the
    service's publisher, which drops rather than waits); ``decode_new`` turns them into
    numbers on the demo's own thread. Payloads that do not decode are counted, not
    raised: the demo must not crash on a service with a newer or broken contract.
    """

    def __init__(self, scenario: Scenario) -> None:
        self.filtered_mm = np.full_like(scenario.truth_mm, np.nan)
        #: Each fiducial's own estimate where the service fused the array's pose
        #: (``FilteredFrame.own``), NaN elsewhere.
        self.own_mm = np.full_like(scenario.truth_mm, np.nan)
        self.column = {int(fid): i for i, fid in enumerate(scenario.fiducial_ids)}
        self.alerts: list[str] = []
        self.undecodable = 0
        # list.append is atomic under the GIL: the callbacks need no lock.
        self._filtered: list[bytes] = []
        self._alerts: list[bytes] = []
        self._decoded_filtered = 0
        self._decoded_alerts = 0

    @property
    def received(self) -> int:
        """Filtered frames received so far."""
        return len(self._filtered)

    def on_filtered(self, _key: str, payload: bytes) -> None:
        """Keep one FilteredFrame payload (Zenoh's thread)."""
        self._filtered.append(payload)

    def on_alert(self, _key: str, payload: bytes) -> None:
        """Keep one Alert payload (Zenoh's thread)."""
        self._alerts.append(payload)

    def decode_new(self) -> None:
        """Decode what arrived since the last call: positions by seq, alerts as text."""
        end = len(self._filtered)
        for payload in self._filtered[self._decoded_filtered : end]:
            try:
                frame = FILTERED_DECODER.decode(payload)
            except msgspec.DecodeError:
                self.undecodable += 1
                continue
            if 0 <= frame.seq < self.filtered_mm.shape[0]:
                for fiducial in frame.fiducials:
                    column = self.column.get(fiducial.id)
                    if column is not None and fiducial.xyz is not None:
                        self.filtered_mm[frame.seq, column] = fiducial.xyz
                for own in frame.own or ():
                    column = self.column.get(own.id)
                    if column is not None and own.xyz is not None:
                        self.own_mm[frame.seq, column] = own.xyz
        self._decoded_filtered = end
        end = len(self._alerts)
        for payload in self._alerts[self._decoded_alerts : end]:
            try:
                alert = ALERT_DECODER.decode(payload)
            except msgspec.DecodeError:
                self.undecodable += 1
                continue
            if alert.repeat:  # a reminder that an alert is still active, not an edge
                continue
            where = f" fiducial {alert.fiducial}" if alert.fiducial is not None else ""
            edge = "raised" if alert.active else "cleared"
            self.alerts.append(f"{alert.kind} {edge}{where} at seq {alert.seq}")
        self._decoded_alerts = end


def rms_3d_mm(error_mm: NDArray[np.float64]) -> float:
    """3-D RMS of errors (..., 3), mm, over the rows without NaN; NaN if none."""
    rows = error_mm.reshape(-1, 3)
    rows = rows[~np.isnan(rows).any(axis=1)]
    return float(np.sqrt((rows**2).sum(axis=1).mean())) if len(rows) else float("nan")


def paper_table(
    scenario: Scenario, filtered_mm: NDArray[np.float64], burn_in: int = BURN_IN_FRAMES
) -> str:
    """The paper's table for this run: per fiducial and axis, raw and filtered MSE (mm²).

    Computed by ``kf_clients.analysis.error_table`` (the numbers kf-report prints) over
    the frames after ``burn_in`` that were sent and whose filtered position came back;
    ratio = raw MSE / filtered MSE. The paper's printed values stand beside each cell.
    """
    raw_mm = np.where(scenario.frame_sent[:, None, None], scenario.raw_mm, np.nan)
    table = error_table(raw_mm[burn_in:], filtered_mm[burn_in:], scenario.truth_mm[burn_in:])
    lines = [
        f"{'':15}{'this run':^33}   {'the paper (Table 1)':^33}",
        f"{'':15}{'raw MSE':>11}{'KF MSE':>11}{'ratio':>11}   "
        f"{'raw MSE':>11}{'KF MSE':>11}{'ratio':>11}",
    ]
    cells = []
    for fid, row in zip(scenario.fiducial_ids.tolist(), table, strict=True):
        for name, cell in zip(AXES, row, strict=True):
            paper_raw, paper_kf = PAPER_TABLE.get((fid, name), (math.nan, math.nan))[:2]
            cells.append((cell.raw_mse, cell.filtered_mse, paper_raw, paper_kf))
            lines.append(
                f"{f'fiducial {fid}, {name}':15}{cell.raw_mse:11.2e}{cell.filtered_mse:11.2e}"
                f"{cell.ratio:11.1f}   {paper_raw:11.2e}{paper_kf:11.2e}"
                f"{paper_raw / paper_kf:11.1f}"
            )
    raw, kf, paper_raw, paper_kf = (float(np.mean(column)) for column in zip(*cells, strict=True))
    lines.append(
        f"{'mean of cells':15}{raw:11.2e}{kf:11.2e}{raw / kf:11.1f}"
        f"   {paper_raw:11.2e}{paper_kf:11.2e}{paper_raw / paper_kf:11.1f}"
    )
    used = min(cell.n for row in table for cell in row)
    lines.append(f"(MSE in mm², over {used} frames after the {burn_in}-frame burn-in)")
    return "\n".join(lines)


class LiveLine:
    """Once per second of wall time: frames sent/back, raw and filtered RMS, alerts."""

    def __init__(self, scenario: Scenario, collector: Collector, rate_hz: float) -> None:
        self.scenario = scenario
        self.collector = collector
        self.rate_hz = rate_hz
        self.start_s = time.monotonic()
        self.next_s = self.start_s + 1.0
        self.sent = 0
        self.window_first = 0  # first frame index of the current second

    def on_sent(self, message: Message) -> None:
        """Count raw frames (channel 0) and print when a second has passed."""
        if message.channel == 0:
            self.sent += 1
        if time.monotonic() >= self.next_s:
            self.print_line(round(message.offset_s * self.rate_hz) + 1)
            self.next_s += 1.0

    def print_line(self, frames_end: int) -> None:
        """Print the line for frames ``[window_first, frames_end)``."""
        self.collector.decode_new()
        window = slice(self.window_first, frames_end)
        truth = self.scenario.truth_mm[window]
        raw_rms = rms_3d_mm(self.scenario.raw_mm[window] - truth)
        filtered_rms = rms_3d_mm(self.collector.filtered_mm[window] - truth)
        elapsed_s = time.monotonic() - self.start_s
        print(
            f"  {elapsed_s:5.1f} s  sent {self.sent:5d}  back {self.collector.received:5d}"
            f"  raw RMS {raw_rms:.3f} mm  filtered RMS {filtered_rms:.3f} mm"
            f"  alerts {len(self.collector.alerts)}",
            flush=True,
        )
        self.window_first = frames_end


def wait_for_backlog(collector: Collector, sent: int) -> None:
    """Wait until ``sent`` filtered frames are back, or they stop coming (see DRAIN_*).

    Also after a Ctrl-C: the frames already sent are worth their answer, and the wait
    ends within DRAIN_IDLE_S of the service falling silent.
    """
    now = time.monotonic()
    give_up, last_change, last_count = now + DRAIN_MAX_S, now, collector.received
    while collector.received < sent:
        now = time.monotonic()
        if collector.received != last_count:
            last_change, last_count = now, collector.received
        if now - last_change > DRAIN_IDLE_S or now > give_up:
            return
        time.sleep(0.01)


# -- the run -------------------------------------------------------------------------------


def stream(bus: Bus, args: argparse.Namespace, stop: Callable[[], bool]) -> int:
    """Subscribe, stream the paper scenario with truth, print live lines and the table."""
    scenario = build_scenarios(
        "paper",
        arrays=1,
        seed=args.seed,
        rate_hz=args.rate,
        duration_s=args.duration,
        noise_std_mm=args.noise_mm,
    )[0]
    collector = Collector(scenario)
    bus.subscribe(f"{args.prefix}/filtered/{args.tracker}/**", collector.on_filtered)
    bus.subscribe(f"{args.prefix}/alerts/{args.tracker}/**", collector.on_alert)
    publishers = scenario_publishers(bus, args.prefix, args.tracker, ["array0"], truth=True)
    print(
        f"kf-sim demo: streaming the paper's dataset ({scenario.n_frames} frames at"
        f" {scenario.rate_hz:g} fps, seed {args.seed}) on"
        f" {stream_key(args.prefix, 'raw', args.tracker, 'array0')}",
        flush=True,
    )
    live = LiveLine(scenario, collector, scenario.rate_hz)
    messages = scenario_messages([scenario], time.time_ns(), truth=True)
    report = pace(messages, publishers, speed=args.speed, should_stop=stop, on_sent=live.on_sent)
    sent = report.sent.get(0, 0)
    wait_for_backlog(collector, sent)
    collector.decode_new()
    live.print_line(round(report.last_offset_s * scenario.rate_hz) + 1 if sent else 0)
    early = " (stopped early by signal)" if report.stopped else ""
    print(f"\nkf-sim demo: {sent} frames sent, {collector.received} filtered frames back{early}")
    for alert in collector.alerts:
        print(f"  alert: {alert}")
    if collector.undecodable:
        print(f"  {collector.undecodable} messages did not decode")
    fused = bool(np.isfinite(collector.own_mm).any())
    what = "the fused pose's positions" if fused else "the filtered positions"
    print(f"\nThe paper's table for this run (MSE against truth), {what}:")
    print(paper_table(scenario, collector.filtered_mm), flush=True)
    if fused:
        print("\nThe same for each fiducial's own filter (FilteredFrame.own):")
        print(paper_table(scenario, collector.own_mm), flush=True)
    return 0


def run_demo(args: argparse.Namespace, stop: Callable[[], bool]) -> int:
    """The whole demo; exit 0, or 1 when the service it starts does not come up."""
    # Only a service named on the command line is used: a demo must never find the
    # theatre's own kf-service by multicast and stream simulated frames into it.
    if args.connect or args.listen:
        with Bus(settings_from_args(args)) as bus:
            running = bus.alive(f"{args.prefix}/service/*", timeout_s=1.0)
            if running:
                print(f"kf-sim demo: using the running kf-service {running[0]}", flush=True)
                return stream(bus, args, stop)
    with (
        tempfile.TemporaryDirectory(prefix="kf-demo-") as tmp,
        started_service(args.prefix, Path(tmp)) as service,
    ):
        settings = BusSettings(connect=(service.endpoint,), multicast_scouting=False)
        try:
            with Bus(settings) as bus:
                wait_until_alive(bus, service, args.prefix)
                print(
                    f"kf-sim demo: started kf-service (pid {service.proc.pid}) on"
                    f" {service.endpoint}; metrics at {service.metrics_url}",
                    flush=True,
                )
                code = stream(bus, args, stop)
        except DemoError as exc:
            print(f"kf-sim demo: {exc}", file=sys.stderr)
            return 1
        print(f"kf-sim demo: the service counted {service_counters(service.metrics_url)}")
        status = service.stop()
        print(f"kf-sim demo: stopped kf-service (exit {status})", flush=True)
        return code
