"""Real processes on loopback: start the real ``kf-service`` command and talk to it.

Every daemon listens on ``tcp/127.0.0.1:<free port>`` with multicast scouting off, its
metrics on another free port, and is stopped by PID (SIGTERM, then SIGKILL if it
does not exit within 5 s) when the test ends.
"""

from __future__ import annotations

import os
import selectors
import shutil
import signal
import subprocess
import sys
import time
import urllib.request
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from kf_service.transport import Bus, BusSettings

from ..conftest import free_port

pytestmark = pytest.mark.integration


def command(name: str) -> list[str]:
    """The console script ``name`` of this environment (beside the running python)."""
    local = Path(sys.executable).parent / name
    found = str(local) if local.exists() else shutil.which(name)
    assert found, f"{name} is not installed"
    return [found]


@dataclass
class RunningService:
    """A kf-service subprocess and how to reach it."""

    proc: subprocess.Popen[str]
    endpoint: str
    metrics_url: str
    config_path: Path
    instance: str
    prefix: str = "kf"
    stderr_path: Path = field(default=Path())

    def metrics(self) -> str:
        """One real HTTP scrape of ``/metrics``."""
        with urllib.request.urlopen(self.metrics_url, timeout=5) as response:
            body: bytes = response.read()
        return body.decode()

    def sample(self, name: str, labels: str = "") -> float:
        """The value of one series in a fresh scrape (``labels`` like ``reason="invalid"``)."""
        wanted = f"{name}{{{labels}}}" if labels else name
        for line in self.metrics().splitlines():
            if line.startswith(wanted + " "):
                return float(line.split()[-1])
        raise AssertionError(f"{wanted} not in /metrics")

    def stop(self, timeout_s: float = 5.0) -> int:
        """SIGTERM the daemon and wait; SIGKILL after ``timeout_s``. Returns the exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=timeout_s)
        return int(self.proc.returncode)

    def handled(self) -> float:
        """Raw frames the service is done with (published, rejected or shed), one scrape."""
        done = 0.0
        for line in self.metrics().splitlines():
            name = line.split("{", 1)[0].split(" ", 1)[0]
            if name in ("kf_frames_published_total", "kf_frames_shed_total",
                        "kf_frames_rejected_total"):  # fmt: skip
                done += float(line.split()[-1])
        return done

    def log(self) -> str:
        """Everything the daemon wrote to stderr so far."""
        return self.stderr_path.read_text() if self.stderr_path.exists() else ""

    def client(self) -> Bus:
        """A fresh Zenoh session connected to this daemon (scouting off)."""
        return Bus(BusSettings(connect=(self.endpoint,), multicast_scouting=False))


def wait_until(predicate: Callable[[], bool], timeout_s: float, period_s: float = 0.02) -> bool:
    """Poll ``predicate`` until true or ``timeout_s`` passes; return its last value."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(period_s)
    return predicate()


def send_in_lockstep(
    put: Callable[[bytes], None],
    payloads: list[bytes],
    progress: Callable[[], float],
    timeout_s: float = 5.0,
) -> None:
    """Put each payload only once the service is done with the one before.

    ``progress()`` counts what the service has done so far (filtered frames heard, or
    ``RunningService.handled``). The service keeps only the newest waiting frame of an
    array (a frame overtaken is shed, docs/protocol.md), so a test that checks the
    answer to every frame must not send the next before the last was taken.
    """
    for payload in payloads:
        before = progress()
        put(payload)
        answered = wait_until(lambda: progress() > before, timeout_s, period_s=0.0005)  # noqa: B023
        assert answered, f"no answer within {timeout_s} s"


def start_service(
    tmp_path: Path, yaml_text: str = "", *extra_args: str, listen: bool = True, wait: bool = True
) -> RunningService:
    """Start ``kf-service`` on loopback and wait until it answers on metrics and bus.

    ``listen=False`` for a client of a router (``extra_args`` connect it); ``wait=False``
    returns at once (the caller waits for what it expects).
    """
    config_path = tmp_path / f"kf-{len(list(tmp_path.glob('kf-*.yaml')))}.yaml"
    config_path.write_text(yaml_text or "{}\n")
    port, metrics_port = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    instance = f"test{port}"
    stderr_path = config_path.with_suffix(".log")
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    with stderr_path.open("w") as stderr_file:  # the child keeps its own copy
        proc = subprocess.Popen(
            [*command("kf-service"), "--config", str(config_path),
             *(["--listen", endpoint] if listen else []),
             "--metrics-port", str(metrics_port), "--instance", instance, *extra_args],
            stdout=subprocess.DEVNULL,
            stderr=stderr_file,
            text=True,
            env=env,
        )  # fmt: skip
    service = RunningService(
        proc=proc,
        endpoint=endpoint,
        metrics_url=f"http://127.0.0.1:{metrics_port}/metrics",
        config_path=config_path,
        instance=instance,
        stderr_path=stderr_path,
    )

    def ready() -> bool:
        if proc.poll() is not None:
            return True
        return "ready:" in service.log()

    if not wait:
        return service
    wait_until(ready, timeout_s=15.0)
    if proc.poll() is not None or "ready:" not in service.log():
        service.stop()
        raise AssertionError(f"kf-service did not start:\n{service.log()}")
    return service


@pytest.fixture
def start_kf_service(tmp_path: Path) -> Iterator[Callable[..., RunningService]]:
    """A factory: ``start_kf_service(yaml_text="", *extra_args)``; all stopped at the end."""
    started: list[RunningService] = []

    def start(
        yaml_text: str = "", *extra_args: str, listen: bool = True, wait: bool = True
    ) -> RunningService:
        service = start_service(tmp_path, yaml_text, *extra_args, listen=listen, wait=wait)
        started.append(service)
        return service

    yield start
    for service in started:
        service.stop()


@dataclass
class RunningRouter:
    """A ``kf-router`` subprocess on a loopback TCP port (no TLS: for bus-fault tests)."""

    config_path: Path
    port: int
    proc: subprocess.Popen[str] | None = None

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"

    def start(self) -> None:
        """Start the router and wait for its ``ready`` (15 s at most)."""
        self.config_path.write_text(
            "{ mode: 'router', listen: { endpoints: ['" + self.endpoint + "'] },\n"
            "  scouting: { multicast: { enabled: false }, gossip: { enabled: false } } }\n"
        )
        proc = subprocess.Popen(
            [*command("kf-router"), "--config", str(self.config_path)],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        )  # fmt: skip
        self.proc = proc
        assert proc.stdout is not None
        ready = selectors.DefaultSelector()
        ready.register(proc.stdout, selectors.EVENT_READ)
        assert ready.select(timeout=15.0), "kf-router printed nothing in 15 s"
        line = proc.stdout.readline()
        assert line.strip() == "ready", line

    def kill(self) -> None:
        """SIGKILL the router (a crash: its sockets close at once)."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=5)
        self._close()

    def stop(self) -> None:
        """SIGTERM the router and wait (SIGKILL after 5 s)."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.kill()
        self._close()

    def _close(self) -> None:
        if self.proc is not None and self.proc.stdout is not None:
            self.proc.stdout.close()


@pytest.fixture
def router(tmp_path: Path) -> Iterator[RunningRouter]:
    """A kf-router on a free loopback port, started; stopped at the end."""
    running = RunningRouter(tmp_path / "router.json5", free_port())
    running.start()
    yield running
    running.stop()


def client_bus(endpoint: str) -> Bus:
    """A Zenoh client session of the router at ``endpoint`` (a tracker, a UI)."""
    return Bus(BusSettings(mode="client", connect=(endpoint,), multicast_scouting=False))


@pytest.fixture
def kf_service(start_kf_service: Callable[..., RunningService]) -> RunningService:
    """One kf-service with the built-in defaults."""
    return start_kf_service()
