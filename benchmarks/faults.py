"""Faults of the bus, timed with real processes: a late router, a router restart, and a
service killed or hung while a UI watches its liveliness token.

Everything runs on loopback TCP with multicast scouting off, against nothing else:
the times are absolute (there is no baseline that would make a ratio meaningful), so
each measurement is repeated (``--repeats``, default 5) and its median and max are
printed against the issue's target. The router is a real ``kf-router`` subprocess;
the service a real ``kf-service`` subprocess; the tracker (one array of two fiducials
at 200 fps, seq +1 per frame) and the UI (a subscriber of ``kf/filtered/**`` and of the
``kf/service/*`` liveliness tokens) are Zenoh sessions of this process. Times are taken
on this process's monotonic clock: a child's line (``ready``, ``ready:``) is stamped
when a reader thread reads it from the child's pipe, and a router's *return* is when its
port appears in ``/proc/net/tcp`` (polled every millisecond, without connecting).
``kf-router`` prints ``ready`` about 0.5 s after that (Zenoh's ``open`` in router mode
waits ``scouting/delay`` once it listens and routes), so both references are printed.

1. **late router**: the service starts in client mode before its router and logs
   ``waiting for the router``; the router starts 0.5-0.7 s later (a random phase of
   the service's 0.2 s retry). Measured from the router's return and from its
   ``ready``: the service's ``ready:`` (target: within 1 s), and from ``ready`` the
   first filtered frame at a UI that, with the tracker, connects then.
2. **router restart**: service, tracker and UI are clients of one router, which is
   SIGKILLed, left down ``--down-s`` (default 1 s), and started again on the same port.
   Measured from the new router's return and from its ``ready``: the first filtered
   frame at the UI (target 0.5 s). Loss: frames the tracker sent that the service never
   received (a fresh array per repeat, counted from its per-stream series once its last
   frame is in) beside the change of ``kf_frames_dropped_total`` (the service's count
   from seq gaps): equal means exact.
3. **death seen by a UI** watching ``kf/service/*``, with the service a client of a
   router and peer to peer with the UI: time from SIGKILL to the token's deletion
   (target 0.5 s), and from SIGSTOP (target 2 s, with the shipped lease); a SIGSTOPped
   service then gets SIGCONT and SIGTERM, and must exit 0.

Every child is ended by its PID (SIGTERM, then SIGKILL after 10 s).

    python benchmarks/faults.py [--repeats 5] [--only late,restart,death] [--down-s 1]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import random
import re
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

from latency import free_port, zenoh_yaml

from kf_service.transport import Bus, BusSettings
from kf_service.wire import (
    FILTERED_DECODER,
    STATE_DECODER,
    RawFiducial,
    RawFrame,
    encode,
    stream_key,
)

BIN = Path(sys.executable).parent
PERIOD_S = 0.005
FIDUCIALS = [RawFiducial(1, (0.0, 0.0, 1000.0)), RawFiducial(2, (40.0, 0.0, 1000.0))]
#: Longest wait for anything that should take a second or two, s (a loaded host).
PATIENCE_S = 20.0


# -- children and their lines ---------------------------------------------------------


class Child:
    """A subprocess whose stdout and stderr lines are read and stamped by a thread.

    Args:
        name: for messages.
        argv: the command.
    """

    def __init__(self, name: str, argv: list[str]) -> None:
        self.name = name
        self.proc = subprocess.Popen(
            argv,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=dict(os.environ, PYTHONUNBUFFERED="1"),
        )
        self._lines: list[tuple[float, str]] = []
        self._closed = False
        self._cond = threading.Condition()
        threading.Thread(target=self._read, daemon=True).start()

    @property
    def pid(self) -> int:
        return self.proc.pid

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            now = time.monotonic()
            with self._cond:
                self._lines.append((now, line.rstrip("\n")))
                self._cond.notify_all()
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def text(self) -> str:
        """Every line read so far."""
        with self._cond:
            return "\n".join(line for _, line in self._lines)

    def count(self, text: str) -> int:
        """Lines read so far that contain ``text``."""
        with self._cond:
            return sum(text in line for _, line in self._lines)

    def wait_for(self, text: str, timeout_s: float = PATIENCE_S) -> float:
        """When (monotonic s) the first line containing ``text`` was read; waits for it.

        Raises:
            RuntimeError: no such line within ``timeout_s``, or the child's output ended.
        """
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                for when, line in self._lines:
                    if text in line:
                        return when
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self._closed:
                    break
                self._cond.wait(remaining)
        raise RuntimeError(f"{self.name}: no line with {text!r} in {timeout_s} s:\n{self.text()}")

    def send(self, signum: int) -> float:
        """Send ``signum`` to the child's PID; when it was sent (monotonic s)."""
        sent = time.monotonic()
        os.kill(self.proc.pid, signum)
        return sent

    def stop(self, timeout_s: float = 10.0) -> int:
        """SIGTERM, wait ``timeout_s``, then SIGKILL; the exit code (negative: a signal)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=timeout_s)
        return int(self.proc.returncode)

    def kill(self) -> float:
        """SIGKILL and reap; when the signal was sent (monotonic s)."""
        sent = time.monotonic()
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(timeout=10)
        return sent


def rss_kib(pid: int) -> int:
    """Resident set size of ``pid`` now, KiB (``VmRSS`` of /proc/PID/status)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise RuntimeError(f"no VmRSS for pid {pid}")


def load_text() -> str:
    """The host's load averages (1, 5, 15 min), as ``uptime`` prints them."""
    return "load average " + ", ".join(f"{x:.2f}" for x in os.getloadavg())


_SERIES = re.compile(r"^([a-zA-Z_:][a-zA-Z0-9_:]*)(?:\{(.*)\})? (\S+)$")
_LABEL = re.compile(r'(\w+)="((?:[^"\\]|\\.)*)"')


def scrape(url: str) -> list[tuple[str, dict[str, str], float]]:
    """Every series of a /metrics page: (name, labels, value)."""
    with urllib.request.urlopen(url, timeout=10) as response:
        text = response.read().decode()
    series = []
    for line in text.splitlines():
        match = _SERIES.match(line)
        if match is not None:
            labels = dict(_LABEL.findall(match.group(2) or ""))
            series.append((match.group(1), labels, float(match.group(3))))
    return series


def total(series: list[tuple[str, dict[str, str], float]], name: str, **labels: str) -> float:
    """The sum of the series ``name`` whose labels include ``labels``."""
    return sum(
        value
        for n, have, value in series
        if n == name and all(have.get(k) == v for k, v in labels.items())
    )


def service_argv(config: Path, metrics_port: int, instance: str, *bus: str) -> list[str]:
    """``kf-service`` with ``config``, metrics on ``metrics_port`` and the bus flags."""
    return [str(BIN / "kf-service"), "--config", str(config), "--metrics-port",
            str(metrics_port), "--instance", instance, *bus]  # fmt: skip


def router_file(folder: Path, port: int) -> Path:
    """A plain router configuration on ``tcp/127.0.0.1:port`` (no TLS, no scouting)."""
    path = folder / f"router-{port}.json5"
    path.write_text(
        "{ mode: 'router', listen: { endpoints: ['tcp/127.0.0.1:" + str(port) + "'] },\n"
        "  scouting: { multicast: { enabled: false }, gossip: { enabled: false } } }\n"
    )
    return path


def listening(port: int) -> bool:
    """Whether a socket listens on 127.0.0.1:``port`` now (``/proc/net/tcp``, state 0A)."""
    local = f"0100007F:{port:04X}"
    with open("/proc/net/tcp") as table:
        return any(
            fields[1] == local and fields[3] == "0A"
            for fields in (line.split() for line in table)
            if len(fields) > 3
        )


@dataclass
class Router:
    """A ``kf-router`` started on ``config``: when its port began to listen (polled every
    millisecond, without connecting to it) and when it printed ``ready`` (monotonic s)."""

    child: Child
    listening_s: float
    ready_s: float


def start_router(config: Path, port: int) -> Router:
    """Start a ``kf-router`` on ``config`` (listening on ``port``) and wait for ``ready``."""
    if listening(port):
        raise RuntimeError(f"port {port} is taken")
    child = Child("kf-router", [str(BIN / "kf-router"), "--config", str(config)])
    deadline = time.monotonic() + PATIENCE_S
    while not listening(port):
        if time.monotonic() > deadline or child.proc.poll() is not None:
            raise RuntimeError(f"kf-router never listened:\n{child.text()}")
        time.sleep(0.001)
    listening_s = time.monotonic()
    return Router(child, listening_s, child.wait_for("ready"))


def client_bus(endpoint: str) -> Bus:
    """A client session of the router at ``endpoint`` (a tracker, a UI)."""
    return Bus(BusSettings(mode="client", connect=(endpoint,), multicast_scouting=False))


# -- a tracker and a UI ---------------------------------------------------------------


class HeardFrame(NamedTuple):
    """One filtered frame as a UI received it."""

    t_s: float  # when (monotonic s)
    key: str
    seq: int
    instance: str
    restarted: bool


class Heard:
    """Filtered frames a UI received, in order."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.frames: list[HeardFrame] = []

    def __call__(self, key: str, payload: bytes) -> None:
        now = time.monotonic()
        frame = FILTERED_DECODER.decode(payload)
        with self.lock:
            self.frames.append(HeardFrame(now, key, frame.seq, frame.instance, frame.restarted))

    def count(self, key: str) -> int:
        with self.lock:
            return sum(f.key == key for f in self.frames)

    def first_after(self, key: str, t_s: float) -> float | None:
        """When the first frame of ``key`` after ``t_s`` arrived, or None."""
        with self.lock:
            return next((f.t_s for f in self.frames if f.key == key and f.t_s >= t_s), None)

    def of(self, instance: str) -> list[HeardFrame]:
        """The frames ``instance`` published."""
        with self.lock:
            return [f for f in self.frames if f.instance == instance]


class Tracker(threading.Thread):
    """One array at 200 fps (seq +1, ``t_ns`` its schedule) until stopped, 100 s at most.

    Its publisher drops rather than blocks on a congested link, as a tracker's should.
    """

    def __init__(self, bus: Bus, array: str) -> None:
        super().__init__(daemon=True)
        self.put = bus.publisher(stream_key("kf", "raw", "cam", array))
        self.halt = threading.Event()
        self.sent = 0

    def run(self) -> None:
        t0_ns, start = time.time_ns(), time.monotonic()
        while not self.halt.is_set() and self.sent < 20_000:
            frame = RawFrame(seq=self.sent, t_ns=t0_ns + self.sent * 5_000_000, fiducials=FIDUCIALS)
            self.put(encode(frame))
            self.sent += 1
            pause = start + self.sent * PERIOD_S - time.monotonic()
            if pause > 0:
                time.sleep(pause)

    def finish(self) -> int:
        """Stop; the frames sent."""
        self.halt.set()
        self.join(timeout=5)
        return self.sent


def wait_until(predicate: Callable[[], bool], timeout_s: float, period_s: float = 0.002) -> bool:
    """Poll ``predicate`` until true or ``timeout_s`` passes; its last value."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(period_s)
    return predicate()


# -- results ------------------------------------------------------------------------------


@dataclass
class Measured:
    """One timing over the repeats, s."""

    what: str
    target_s: float | None
    values_s: list[float] = field(default_factory=list)

    def row(self) -> str:
        if not self.values_s:
            return f"| {self.what} | 0 | — | — | — | no value |"
        median, worst = statistics.median(self.values_s), max(self.values_s)
        if self.target_s is None:
            verdict, target = "", "—"
        else:
            target = f"≤ {self.target_s * 1e3:.0f}"
            verdict = (
                "met"
                if median <= self.target_s
                else (f"**missed** by {(median - self.target_s) * 1e3:.0f} ms (median)")
            )
            if median <= self.target_s < worst:
                verdict += f" (max over by {(worst - self.target_s) * 1e3:.0f} ms)"
        each = ", ".join(f"{v * 1e3:.0f}" for v in self.values_s)
        return (f"| {self.what} | {len(self.values_s)} | {median * 1e3:.0f} | {worst * 1e3:.0f}"
                f" | {target} | {verdict} | {each} |")  # fmt: skip


HEADER = (
    "| measurement | n | median ms | max ms | target ms | verdict | each run ms |\n"
    "|---|---:|---:|---:|---:|---|---|"
)


@contextlib.contextmanager
def closing_all() -> Iterator[list[Callable[[], object]]]:
    """Undo-actions run newest first at the end of the block, each whatever the others do."""
    undo: list[Callable[[], object]] = []
    try:
        yield undo
    finally:
        for action in reversed(undo):
            with contextlib.suppress(Exception):
                action()


# -- 1. the router comes after the service ---------------------------------------------


def late_router(folder: Path, config: Path, repeats: int, rng: random.Random) -> list[Measured]:
    ready = Measured("late router: `ready` → service `ready:`", 1.0)
    ready_listen = Measured("late router: port listening → service `ready:`", 1.0)
    first = Measured("late router: `ready` → first filtered frame at the UI", None)
    first_listen = Measured("late router: port listening → first filtered frame at the UI", None)
    startup = Measured("late router: port listening → router's `ready`", None)
    for r in range(repeats):
        port = free_port()
        endpoint = f"tcp/127.0.0.1:{port}"
        with closing_all() as undo:
            service = Child("kf-service", service_argv(
                config, free_port(), f"faults-late-{r}", "--mode", "client", "--connect", endpoint
            ))  # fmt: skip
            undo.append(service.stop)
            service.wait_for("waiting for the router")
            time.sleep(0.5 + rng.uniform(0.0, 0.2))
            if service.proc.poll() is not None or service.count("ready:"):
                raise RuntimeError(f"the service did not wait:\n{service.text()}")
            router = start_router(router_file(folder, port), port)
            undo.append(router.child.stop)
            # The UI and the tracker connect once the router says it is ready.
            heard = Heard()
            ui = client_bus(endpoint)
            undo.append(ui.close)
            ui.subscribe("kf/filtered/**", heard)
            bus = client_bus(endpoint)
            undo.append(bus.close)
            tracker = Tracker(bus, "femur")
            tracker.start()
            undo.append(tracker.finish)
            key = stream_key("kf", "filtered", "cam", "femur")
            if not wait_until(lambda: heard.count(key) > 0, PATIENCE_S):  # noqa: B023
                raise RuntimeError(f"no filtered frame:\n{service.text()}")
            heard_at = heard.first_after(key, 0.0)
            assert heard_at is not None
            service_ready = service.wait_for("ready:")
            ready.values_s.append(service_ready - router.ready_s)
            ready_listen.values_s.append(service_ready - router.listening_s)
            first.values_s.append(heard_at - router.ready_s)
            first_listen.values_s.append(heard_at - router.listening_s)
            startup.values_s.append(router.ready_s - router.listening_s)
            waits = service.count("waiting for the router")
        print(f"  late router {r + 1}/{repeats}: router listening → ready"
              f" {startup.values_s[-1] * 1e3:.0f} ms; service ready"
              f" {ready_listen.values_s[-1] * 1e3:+.0f} ms after listening;"
              f" first frame {first.values_s[-1] * 1e3:+.0f} ms after ready"
              f" ({waits} waiting line(s)); {load_text()}", flush=True)  # fmt: skip
    return [ready_listen, ready, first_listen, first, startup]


# -- 2. the router is killed and restarted ---------------------------------------------


@dataclass
class Loss:
    """One outage's frames: sent, received by the service, counted as dropped."""

    sent: int
    received: int
    dropped: int
    heard: int
    tail_in: bool


def last_seq(bus: Bus, instance: str, array: str) -> int | None:
    """The last seq the service accepted for cam/``array`` (its state reply), or None."""
    with contextlib.suppress(Exception):
        for payload in bus.query(f"kf/service/{instance}/state", timeout_s=1.0):
            state = STATE_DECODER.decode(payload)
            for stream in state.arrays:
                if stream.tracker == "cam" and stream.array == array:
                    return int(stream.last_seq)
    return None


def router_restart(
    folder: Path, config: Path, repeats: int, down_s: float
) -> tuple[list[Measured], list[Loss]]:
    outage = Measured(f"router down {down_s:g} s: SIGKILL → new router's port listening", None)
    startup = Measured("router restart: port listening → router's `ready`", None)
    first = Measured("router restart: new `ready` → first filtered frame at the UI", 0.5)
    first_listen = Measured("router restart: port listening → first filtered frame at the UI", 0.5)
    losses: list[Loss] = []
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router_config = router_file(folder, port)
    metrics_port = free_port()
    url = f"http://127.0.0.1:{metrics_port}/metrics"
    instance = "faults-restart"
    with closing_all() as undo:
        routers = [start_router(router_config, port)]
        undo.append(lambda: routers[-1].child.stop())
        service = Child("kf-service", service_argv(
            config, metrics_port, instance, "--mode", "client", "--connect", endpoint
        ))  # fmt: skip
        undo.append(service.stop)
        service.wait_for("ready:")
        heard = Heard()
        ui = client_bus(endpoint)
        undo.append(ui.close)
        ui.subscribe("kf/filtered/**", heard)
        bus = client_bus(endpoint)
        undo.append(bus.close)
        for r in range(repeats):
            array = f"femur{r}"
            key = stream_key("kf", "filtered", "cam", array)
            dropped0 = total(scrape(url), "kf_frames_dropped_total")
            tracker = Tracker(bus, array)
            tracker.start()
            if not wait_until(lambda: heard.count(key) >= 200, PATIENCE_S):  # noqa: B023
                raise RuntimeError(f"the stream did not start:\n{service.text()}")
            killed = routers[-1].child.kill()
            time.sleep(down_s)
            router = start_router(router_config, port)
            routers.append(router)
            if not wait_until(
                lambda: heard.first_after(key, router.listening_s) is not None,  # noqa: B023
                PATIENCE_S,
            ):
                raise RuntimeError(f"no frame after the restart:\n{service.text()}")
            heard_at = heard.first_after(key, router.listening_s)
            assert heard_at is not None
            outage.values_s.append(router.listening_s - killed)
            startup.values_s.append(router.ready_s - router.listening_s)
            first.values_s.append(heard_at - router.ready_s)
            first_listen.values_s.append(heard_at - router.listening_s)
            time.sleep(1.0)
            sent = tracker.finish()
            tail_in = wait_until(
                lambda: last_seq(ui, instance, array) == sent - 1,  # noqa: B023
                5.0,
                period_s=0.1,
            )
            time.sleep(0.6)  # the gauges and per-stream series settle
            series = scrape(url)
            received = total(series, "kf_stream_frames_received_total", tracker="cam", array=array)
            dropped = total(series, "kf_frames_dropped_total") - dropped0
            loss = Loss(sent, int(received), int(dropped), heard.count(key), tail_in)
            losses.append(loss)
            print(f"  restart {r + 1}/{repeats}: down {outage.values_s[-1] * 1e3:.0f} ms,"
                  f" first frame {first_listen.values_s[-1] * 1e3:+.0f} ms after listening,"
                  f" {first.values_s[-1] * 1e3:+.0f} ms after ready;"
                  f" sent {sent}, received {loss.received}, lost {sent - loss.received},"
                  f" counted dropped {loss.dropped}, UI heard {loss.heard}; {load_text()}",
                  flush=True)  # fmt: skip
        internal = total(scrape(url), "kf_internal_errors_total")
        print(f"  kf_internal_errors_total = {internal:.0f}")
    return [outage, startup, first_listen, first], losses


# -- 3. death seen through liveliness --------------------------------------------------


class Tokens:
    """Liveliness changes a UI heard: (monotonic s, key, alive)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.changes: list[tuple[float, str, bool]] = []

    def __call__(self, key: str, alive: bool) -> None:
        now = time.monotonic()
        with self.lock:
            self.changes.append((now, key, alive))

    def when(self, key: str, alive: bool, after_s: float = 0.0) -> float | None:
        with self.lock:
            return next(
                (t for t, k, a in self.changes if k == key and a == alive and t >= after_s), None
            )


def death(folder: Path, config: Path, repeats: int) -> tuple[list[Measured], list[str]]:
    results: list[Measured] = []
    notes: list[str] = []
    router_port = free_port()
    router_ep = f"tcp/127.0.0.1:{router_port}"
    with closing_all() as undo:
        router = start_router(router_file(folder, router_port), router_port)
        undo.append(router.child.stop)
        tokens_via_router = Tokens()
        ui_of_router = client_bus(router_ep)
        undo.append(ui_of_router.close)
        ui_of_router.watch_liveliness("kf/service/*", tokens_via_router)
        for mode in ("client", "peer"):
            for signum, target in ((signal.SIGKILL, 0.5), (signal.SIGSTOP, 2.0)):
                name = signal.Signals(signum).name
                where = "through a router" if mode == "client" else "peer to peer"
                measured = Measured(f"{name} → token gone at the UI, {where}", target)
                clean = 0
                for r in range(repeats):
                    instance = f"faults-{mode}-{name.lower()}-{r}"
                    key = f"kf/service/{instance}"
                    with closing_all() as inner:
                        bus_args: tuple[str, ...]
                        if mode == "client":
                            bus_args = ("--mode", "client", "--connect", router_ep)
                            tokens = tokens_via_router
                        else:
                            endpoint = f"tcp/127.0.0.1:{free_port()}"
                            bus_args = ("--listen", endpoint)
                        service = Child("kf-service", service_argv(
                            config, free_port(), instance, *bus_args))  # fmt: skip
                        inner.append(service.stop)
                        service.wait_for("ready:")
                        if mode == "peer":
                            tokens = Tokens()
                            ui = Bus(BusSettings(connect=(endpoint,), multicast_scouting=False))
                            inner.append(ui.close)
                            ui.watch_liveliness("kf/service/*", tokens)
                        if not wait_until(lambda: tokens.when(key, True) is not None,  # noqa: B023
                                          PATIENCE_S):  # fmt: skip
                            raise RuntimeError(f"the UI never saw {key}")
                        sent = service.send(signum)
                        if not wait_until(
                            lambda: tokens.when(key, False, sent) is not None,  # noqa: B023
                            15.0,
                            period_s=0.001,
                        ):
                            notes.append(
                                f"{name} {where} run {r + 1}: token still alive after 15 s"
                            )
                            if signum == signal.SIGSTOP:
                                service.send(signal.SIGCONT)
                            continue
                        gone = tokens.when(key, False, sent)
                        assert gone is not None
                        measured.values_s.append(gone - sent)
                        if signum == signal.SIGSTOP:
                            resumed = service.send(signal.SIGCONT)
                            again = wait_until(
                                lambda: tokens.when(key, True, resumed) is not None,  # noqa: B023
                                5.0,
                            )
                            code = service.stop()
                            clean += code == 0
                            if code != 0 or not again:
                                notes.append(f"SIGSTOP {where} run {r + 1}: after SIGCONT the"
                                             f" token {'came back' if again else 'stayed gone'},"
                                             f" SIGTERM exit code {code}")  # fmt: skip
                    print(f"  {name} {where} {r + 1}/{repeats}: gone after"
                          f" {measured.values_s[-1] * 1e3:.0f} ms; {load_text()}",
                          flush=True)  # fmt: skip
                if signum == signal.SIGSTOP:
                    notes.append(f"SIGSTOP {where}: after SIGCONT, SIGTERM exited 0 in"
                                 f" {clean} of {repeats} runs")  # fmt: skip
                results.append(measured)
    return results, notes


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=5, help="runs of each measurement")
    parser.add_argument("--down-s", type=float, default=1.0, help="router outage, s")
    parser.add_argument("--only", default="late,restart,death",
                        help="comma-separated parts to run (late, restart, death)")  # fmt: skip
    parser.add_argument("--seed", type=int, default=0, help="seed of the late router's phase")
    args = parser.parse_args()
    parts = set(args.only.split(","))
    print(f"# faults.py: {args.repeats} repeats; {load_text()} at the start", flush=True)
    rows: list[Measured] = []
    losses: list[Loss] = []
    notes: list[str] = []
    with tempfile.TemporaryDirectory(prefix="kf-faults-") as name:
        folder = Path(name)
        config = folder / "service.yaml"
        config.write_text(zenoh_yaml())
        if "late" in parts:
            rows += late_router(folder, config, args.repeats, random.Random(args.seed))
        if "restart" in parts:
            measured, losses = router_restart(folder, config, args.repeats, args.down_s)
            rows += measured
        if "death" in parts:
            measured, notes = death(folder, config, args.repeats)
            rows += measured
    print(f"\n# {load_text()} at the end\n")
    print(HEADER)
    for row in rows:
        print(row.row())
    if losses:
        print("\n| outage | sent | received | lost (sent − received) | counted dropped"
              " | exact | UI heard |")  # fmt: skip
        print("|---:|---:|---:|---:|---:|---|---:|")
        for i, loss in enumerate(losses, 1):
            lost = loss.sent - loss.received
            exact = "yes" if lost == loss.dropped else "no"
            if not loss.tail_in:
                exact += " (last frame not in)"
            print(f"| {i} | {loss.sent} | {loss.received} | {lost} | {loss.dropped} | {exact}"
                  f" | {loss.heard} |")  # fmt: skip
    for note in notes:
        print(f"- {note}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
