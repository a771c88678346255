"""Issue 16 with real parts: pyigtl's client (an implementation nobody here wrote) and a
raw-socket reader, connected to a real ``kf-igtl`` fed by a real ``kf-service`` and
``kf-sim`` on loopback.

pyigtl's client polls every 10 ms and keeps only the latest message per device name,
and drops STATUS (a type it does not know). So the assertions on content are made on
what it does hand over; counting ("every frame at --rate") and STATUS use ``RawReader``,
which frames the byte stream itself, checks each CRC with pyigtl's CRC-64 (crcmod) and
decodes with pyigtl's message classes, STATUS by the protocol's layout.
"""

from __future__ import annotations

import json
import signal
import socket
import struct
import subprocess
import threading
import time
import urllib.request
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import pyigtl
import pytest
from pyigtl import messages as pyigtl_messages

from kf_clients.sim.scenarios.paper import PAPER_GEOMETRY_MM
from kf_service.wire import ALERT_DECODER, FILTERED_DECODER, Alert, FilteredFrame

from ..conftest import free_port
from .conftest import RunningService, command, wait_until

pytestmark = pytest.mark.integration

#: The paper array's geometry, so that the service publishes a pose for kf-sim's array0.
GEOMETRY_YAML = "arrays:\n  - name: array0\n    fiducials:\n" + "".join(
    f"      {i}: [{g[0]!r}, {g[1]!r}, {g[2]!r}]\n"
    for i, g in enumerate(PAPER_GEOMETRY_MM.tolist(), start=1)
)
TRANSFORM, POINTS, STATUS = "Array0ToTracker", "Array0Fiducials", "Array0Status"


# -- the bridge and its feed, as processes ---------------------------------------------------


@dataclass
class RunningBridge:
    """A kf-igtl subprocess."""

    proc: subprocess.Popen[str]
    port: int
    metrics_port: int
    log_path: Path

    def log(self) -> str:
        return self.log_path.read_text() if self.log_path.exists() else ""

    def sample(self, name: str, labels: str = "") -> float:
        """One series of a fresh scrape of the bridge's /metrics."""
        wanted = f"{name}{{{labels}}}" if labels else name
        url = f"http://127.0.0.1:{self.metrics_port}/metrics"
        with urllib.request.urlopen(url, timeout=5) as response:
            for line in response.read().decode().splitlines():
                if line.startswith(wanted + " "):
                    return float(line.split()[-1])
        raise AssertionError(f"{wanted} not in the bridge's /metrics")

    def cpu_s(self) -> float:
        """User + system CPU time of the process so far, s (/proc/PID/stat)."""
        fields = Path(f"/proc/{self.proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / 100.0  # utime, stime in clock ticks

    def stop(self, timeout_s: float = 5.0) -> int:
        """SIGTERM, wait; SIGKILL after ``timeout_s``. The exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=timeout_s)
        return int(self.proc.returncode)


@pytest.fixture
def start_bridge(tmp_path: Path) -> Iterator[Callable[..., RunningBridge]]:
    """A factory: ``start_bridge(service, *args)``; every bridge is stopped at the end."""
    started: list[RunningBridge] = []

    def start(service: RunningService, *args: str) -> RunningBridge:
        port, metrics_port = free_port(), free_port()
        log_path = tmp_path / f"igtl-{len(started)}.log"
        with log_path.open("w") as log_file:
            proc = subprocess.Popen(
                [*command("kf-igtl"), "--port", str(port), "--metrics-port", str(metrics_port),
                 "--connect", service.endpoint, *args],
                stdout=subprocess.DEVNULL, stderr=log_file, text=True,
            )  # fmt: skip
        bridge = RunningBridge(proc, port, metrics_port, log_path)
        started.append(bridge)
        ready = wait_until(lambda: "ready:" in bridge.log() or proc.poll() is not None, 15.0)
        assert ready and proc.poll() is None, f"kf-igtl did not start:\n{bridge.log()}"
        return bridge

    yield start
    for bridge in started:
        bridge.stop()


def run_sim(service: RunningService, *args: str, timeout_s: float = 30.0) -> None:
    """kf-sim to ``service``, to the end of its stream."""
    done = subprocess.run(
        [*command("kf-sim"), "--connect", service.endpoint, *args],
        capture_output=True, text=True, timeout=timeout_s, check=False,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr


@dataclass
class Published:
    """What the service published, heard on Zenoh by the test itself."""

    frames: dict[int, FilteredFrame] = field(default_factory=dict)
    alerts: list[Alert] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def on_frame(self, _key: str, payload: bytes) -> None:
        frame = FILTERED_DECODER.decode(payload)
        with self.lock:
            self.frames[frame.seq] = frame

    def on_alert(self, _key: str, payload: bytes) -> None:
        with self.lock:
            self.alerts.append(ALERT_DECODER.decode(payload))


# -- clients -----------------------------------------------------------------------------------


def v2_hello() -> bytes:
    """A version-2 message, as Slicer sends on connect: it makes the bridge speak version 2."""
    hello = pyigtl.StringMessage("kf-test", device_name="Hello")
    hello.header_version = 2
    packed: bytes = hello.pack()
    return packed


@dataclass
class Received:
    fields: dict[str, Any]
    body: bytes
    crc_ok: bool
    recv_ns: int


class RawReader:
    """Reads everything the bridge sends, for at most ``deadline_s``; ``stop`` ends it."""

    def __init__(self, port: int, v2: bool = True, deadline_s: float = 30.0) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=5.0)
        if v2:
            self.sock.sendall(v2_hello())
        self.messages: list[Received] = []
        self.closed_by_bridge = False
        self._stop = threading.Event()
        self._deadline = time.monotonic() + deadline_s
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        self.sock.settimeout(0.1)
        buffer = bytearray()
        while not self._stop.is_set() and time.monotonic() < self._deadline:
            try:
                data = self.sock.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                break
            if not data:
                self.closed_by_bridge = True
                break
            buffer += data
            while len(buffer) >= 58:
                fields = pyigtl_messages.MessageBase.parse_header(bytes(buffer[:58]))
                end = 58 + fields["body_size"]
                if len(buffer) < end:
                    break
                (crc,) = struct.unpack_from(">Q", buffer, 50)
                body = bytes(buffer[58:end])
                del buffer[:end]
                got = Received(fields, body, pyigtl_messages.CRC64(body) == crc, time.time_ns())
                with self._lock:
                    self.messages.append(got)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.sock.close()

    def of(self, device: str) -> list[Received]:
        with self._lock:
            return [m for m in self.messages if m.fields["device_name"] == device]

    def decoded(self, device: str) -> list[Any]:
        """pyigtl's decoding of every message of ``device`` (not STATUS)."""
        out = []
        for m in self.of(device):
            message = pyigtl_messages.MessageBase.create_message(m.fields["message_type"])
            message.unpack(m.fields, m.body)
            out.append(message)
        return out

    def statuses(self, device: str) -> list[tuple[int, int, str, str]]:
        """Every STATUS of ``device`` decoded by the protocol's layout: (code, sub-code,
        error name, message)."""
        out = []
        for m in self.of(device):
            body = m.body
            if m.fields["header_version"] >= 2:
                ext, meta_header, meta, _ = struct.unpack_from(">HHII", body)
                body = body[ext : len(body) - meta_header - meta]
            code, subcode, name = struct.unpack_from(">Hq20s", body)
            text = body[30:].split(b"\0", 1)[0].decode()
            out.append((code, subcode, name.rstrip(b"\0").decode(), text))
        return out


def poll(client: pyigtl.OpenIGTLinkClient, devices: list[str], seconds: float) -> dict:
    """Every message pyigtl hands over for ``devices`` while polling for ``seconds``."""
    got: dict[str, list[Any]] = {d: [] for d in devices}
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        for device in devices:
            message = client.wait_for_message(device, timeout=0)
            if message is not None:
                got[device].append(message)
        time.sleep(0.003)
    return got


def pyigtl_client(port: int, v2: bool) -> pyigtl.OpenIGTLinkClient:
    """A pyigtl client, connected (and, with ``v2``, having said so) before returning."""
    client = pyigtl.OpenIGTLinkClient("127.0.0.1", port)
    assert wait_until(client.is_connected, 5.0)
    if v2:
        hello = pyigtl.StringMessage("kf-test", device_name="Hello")
        hello.header_version = 2
        client.send_message(hello, wait=False)
        assert wait_until(lambda: not client.outgoing_messages, 5.0)
    return client


def nearest_frame(published: Published, timestamp_s: float) -> FilteredFrame:
    """The published frame whose t_ns is that of a header timestamp (frames 5 ms apart)."""
    with published.lock:
        frame = min(published.frames.values(), key=lambda f: abs(f.t_ns / 1e9 - timestamp_s))
    assert abs(frame.t_ns / 1e9 - timestamp_s) < 1e-6  # pyigtl's float holds ~0.25 µs
    return frame


# -- the tests -----------------------------------------------------------------------------


def test_pyigtl_gets_the_published_poses_and_fiducials_in_both_versions(
    start_kf_service: Callable[..., RunningService],
    start_bridge: Callable[..., RunningBridge],
) -> None:
    service = start_kf_service(GEOMETRY_YAML)
    bridge = start_bridge(service)
    published = Published()
    bus = service.client()
    v2 = pyigtl_client(bridge.port, v2=True)
    v1 = pyigtl_client(bridge.port, v2=False)
    try:
        bus.subscribe("kf/filtered/sim/array0", published.on_frame)
        time.sleep(0.3)  # the test's subscription reaches the service
        sim = threading.Thread(target=run_sim, args=(service, "--duration", "1.5"))
        sim.start()
        got2, got1 = {}, {}
        collector = threading.Thread(
            target=lambda: got1.update(poll(v1, [TRANSFORM, POINTS], 2.5)), daemon=True
        )
        collector.start()
        got2 = poll(v2, [TRANSFORM, POINTS], 2.5)
        collector.join(5.0)
        sim.join(35.0)
    finally:
        v2.stop()
        v1.stop()
        bus.close()
    assert bridge.sample("kf_igtl_connections_total") == 2

    # version 2: every TRANSFORM carries its status; valid ones equal the pose in float32
    valid = 0
    for message in got2[TRANSFORM]:
        assert message.header_version == 2
        seq = int(message.metadata["Seq"])
        frame = published.frames[seq]
        assert abs(frame.t_ns / 1e9 - message.timestamp) < 1e-6
        if frame.pose is None:
            assert message.metadata["TransformStatus"] == "MISSING"
            assert message.metadata["TransformValid"] == "false"
            continue
        assert message.metadata["TransformStatus"] == "OK"
        assert float(message.metadata["FRE_mm"]) == pytest.approx(frame.pose.fre_mm, abs=1e-4)
        assert message.metadata["FiducialsUsed"] == ",".join(map(str, frame.pose.fiducials_used))
        rotation = np.float32(np.reshape(frame.pose.R, (3, 3)))
        translation = np.float32(frame.pose.t)
        np.testing.assert_array_equal(message.matrix[:3, :3], rotation)  # exactly float32's
        np.testing.assert_array_equal(message.matrix[:3, 3], translation)
        np.testing.assert_allclose(message.matrix[:3, 3], frame.pose.t, atol=1.3e-4)  # 1 ulp
        np.testing.assert_array_equal(message.matrix[3], [0, 0, 0, 1])
        valid += 1
    assert valid >= 20, f"only {valid} valid transforms reached pyigtl"

    # version 1: no metadata, and only valid poses (a status it could not see)
    assert len(got1[TRANSFORM]) >= 20
    for message in got1[TRANSFORM]:
        assert message.header_version == 1 and message.metadata == {}
        frame = nearest_frame(published, message.timestamp)
        assert frame.pose is not None
        np.testing.assert_array_equal(message.matrix[:3, 3], np.float32(frame.pose.t))

    # the fiducials, in both versions, are the published ones in float32
    for message in got2[POINTS] + got1[POINTS]:
        if message.header_version == 2:
            frame = published.frames[int(message.metadata["Seq"])]
        else:
            frame = nearest_frame(published, message.timestamp)
        assert len(message.positions) == len(frame.fiducials)
        for name, xyz, rgba, fiducial in zip(
            message.names, message.positions, message.rgba_colors, frame.fiducials, strict=True
        ):
            assert name.split()[0] == f"F{fiducial.id}"
            if fiducial.status == "lost":
                assert rgba[3] == 0
                continue
            assert fiducial.xyz is not None
            np.testing.assert_array_equal(np.float32(xyz), np.float32(fiducial.xyz))
    assert len(got2[POINTS]) >= 20 and len(got1[POINTS]) >= 20


def test_an_occluded_edge_arrives_as_string_and_status(
    start_kf_service: Callable[..., RunningService],
    start_bridge: Callable[..., RunningBridge],
) -> None:
    service = start_kf_service(GEOMETRY_YAML)
    bridge = start_bridge(service)
    published = Published()
    bus = service.client()
    reader = RawReader(bridge.port, v2=True)
    try:
        bus.subscribe("kf/alerts/**", published.on_alert)
        time.sleep(0.3)
        # the cover goes on 2 s in (fiducial 1, 0.5 mm); the stream ends 1 s later
        run_sim(service, "--scenario", "occlusion", "--duration", "3")
        assert wait_until(lambda: any(a.kind == "stale" for a in published.alerts), 3.0)
        time.sleep(0.3)
    finally:
        reader.stop()
        bus.close()
    assert all(m.crc_ok for m in reader.messages)
    with published.lock:
        raised = [a for a in published.alerts if a.kind == "occluded" and a.active]
    assert raised, f"the service raised no occlusion:\n{service.log()}"
    edge = next(a for a in raised if not a.repeat)

    heard = zip(reader.of("KfAlert"), reader.decoded("KfAlert"), strict=True)
    strings = [(m.recv_ns, json.loads(decoded.string)) for m, decoded in heard]
    [(when, as_string)] = [
        (t, text) for t, text in strings if text["kind"] == "occluded" and not text["repeat"]
    ]
    # the alert's own JSON, its stream named first
    assert as_string == {"tracker": "sim", "array": "array0", **msgspec.structs.asdict(edge)}

    statuses = reader.statuses(STATUS)
    after = [s for s, m in zip(statuses, reader.of(STATUS), strict=True) if m.recv_ns >= when]
    code, subcode, name, text = after[0]
    assert (code, name) == (2, "occluded") and subcode >= 1
    assert f"occluded fiducial {edge.fiducial}: {edge.message}" in text
    # the fiducial itself is labelled occluded in the POINT list while it lasts
    labels = [m.names[edge.fiducial - 1] for m in reader.decoded(POINTS)]
    assert f"F{edge.fiducial} occluded" in labels
    # and the stale edge at the end is the array's status then (critical)
    code, _, name, _ = statuses[-1]
    assert (code, name) == (7, "stale")
    assert bridge.sample("kf_igtl_garbage_total", 'reason="crc"') == 0


def test_a_stalled_client_costs_the_reading_one_nothing(
    start_kf_service: Callable[..., RunningService],
    start_bridge: Callable[..., RunningBridge],
) -> None:
    service = start_kf_service(GEOMETRY_YAML)
    bridge = start_bridge(service, "--rate", "50")
    stalled = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 2048)  # fills in a fraction of a s
    stalled.connect(("127.0.0.1", bridge.port))
    stalled.sendall(v2_hello())
    reader = RawReader(bridge.port, v2=True)
    try:
        assert wait_until(lambda: bridge.sample("kf_igtl_clients") == 2, 5.0)
        run_sim(service, "--duration", "3")
        forwarded = bridge.sample("kf_igtl_frames_forwarded_total")
        assert wait_until(lambda: len(reader.of(POINTS)) >= forwarded, 3.0)
        replaced = bridge.sample("kf_igtl_messages_replaced_total")
    finally:
        reader.stop()
        stalled.close()
    assert replaced > 0, "the stalled client never filled up: the test proves nothing"
    transforms, points = reader.decoded(TRANSFORM), reader.decoded(POINTS)
    # every frame the bridge forwarded reached the reading client, in order
    assert len(points) == forwarded and len(transforms) <= forwarded
    seqs = [int(m.metadata["Seq"]) for m in points]
    assert seqs == sorted(set(seqs))
    # at --rate 50 from 200 fps: 3 s give at most 151 frames, about every 4th seq
    assert 0.6 * 150 <= forwarded <= 3 * 50 + 1
    assert np.median(np.diff(seqs)) == 4
    assert bridge.sample("kf_igtl_frames_skipped_total") > 0


def test_clients_come_and_go_garbage_is_refused_and_sigterm_exits_0(
    start_kf_service: Callable[..., RunningService],
    start_bridge: Callable[..., RunningBridge],
) -> None:
    service = start_kf_service(GEOMETRY_YAML)
    bridge = start_bridge(service)
    sim = threading.Thread(target=run_sim, args=(service, "--duration", "4"))
    # raw readers: pyigtl's client does not stop while messages keep coming
    first = RawReader(bridge.port, v2=True)
    try:
        sim.start()
        assert wait_until(lambda: len(first.of(TRANSFORM)) >= 10, 10.0), bridge.log()
    finally:
        first.stop()
    assert wait_until(lambda: bridge.sample("kf_igtl_clients") == 0, 3.0)
    assert bridge.sample("kf_igtl_disconnects_total") == 1

    # garbage: disconnected and counted, while a new client is served
    second = RawReader(bridge.port, v2=True)
    garbage = socket.create_connection(("127.0.0.1", bridge.port), timeout=3.0)
    try:
        garbage.sendall(b"GET /metrics HTTP/1.1\r\nHost: localhost\r\n\r\n" + b"\x00" * 40)
        while garbage.recv(65536):  # until the bridge closes it (a timeout fails the test)
            pass
        assert wait_until(lambda: len(second.of(TRANSFORM)) >= 10, 5.0), bridge.log()
    finally:
        second.stop()
        garbage.close()
        sim.join(35.0)
    again = second.decoded(TRANSFORM)
    assert all(m.header_version == 2 for m in again)
    assert any(m.metadata["TransformStatus"] == "OK" for m in again)
    assert bridge.sample("kf_igtl_garbage_total", 'reason="header"') == 1
    assert bridge.sample("kf_igtl_clients_dropped_total", 'reason="garbage"') == 1
    assert bridge.sample("kf_igtl_connections_total") == 3
    assert bridge.stop() == 0
    assert "stopped" in bridge.log()


def test_an_idle_bridge_does_not_spin(
    start_kf_service: Callable[..., RunningService],
    start_bridge: Callable[..., RunningBridge],
) -> None:
    service = start_kf_service(GEOMETRY_YAML)
    bridge = start_bridge(service)
    time.sleep(1.0)  # past start-up
    before = bridge.cpu_s()
    time.sleep(2.0)
    idle = bridge.cpu_s() - before
    # a client came and went: pyigtl's server spins a core from here on
    client = pyigtl_client(bridge.port, v2=False)
    client.stop()
    assert wait_until(lambda: bridge.sample("kf_igtl_disconnects_total") == 1, 3.0)
    before = bridge.cpu_s()
    time.sleep(2.0)
    after_client = bridge.cpu_s() - before
    assert idle < 0.1, f"{idle:.2f} s of CPU in 2 s with no client"
    assert after_client < 0.1, f"{after_client:.2f} s of CPU in 2 s after a client left"


def test_a_bad_command_line_exits_2_and_a_taken_port_exits_1() -> None:
    def run(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([*command("kf-igtl"), *args], capture_output=True, text=True,
                              timeout=20, check=False)  # fmt: skip

    assert run("--rate", "0").returncode == 2
    assert run("--port", "70000").returncode == 2
    assert run("--max-clients", "0").returncode == 2
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        port = taken.getsockname()[1]
        done = run("--port", str(port), "--metrics-port", str(free_port()))
    assert done.returncode == 1
    assert f"cannot listen for OpenIGTLink on 127.0.0.1:{port}" in done.stderr
