"""The operating-room network against a real router: mutual TLS and the access matrix.

One room per module (session setup is the expensive part): certificates made by
``deploy/certs.sh`` in a temporary folder, a real ``kf-router`` process running the
shipped ``deploy/zenoh/router.json5`` (with ``--listen tls/127.0.0.1:<free port>`` in
place of the file's ``tls/0.0.0.0:7447``), and a real ``kf-service`` process running the
shipped ``service.json5``. Every other session is opened from the shipped client files
(``tracker.json5``, ``ui.json5``, ``recorder.json5``) with the router's test endpoint
added, inside the room's folder, so that ``certs/...`` resolves as it does on a host.

Forged messages are sent with ``session.put`` (``Bus.put``), which a client sends to the
router whatever it knows of subscribers (checked with the router's trace log while
writing this: 20 of 20 forged puts reached its ingress check and were refused there),
so what stops them is the router's rule, not a polite client. A session's own puts
reach its own subscribers without the router, so every forgery is observed from other
sessions: a navigation UI and a recorder, each with its own certificate. Each forged
case first shows that the observers do hear a legitimate message sent right after it
(a raw frame from the real tracker, filtered by the real service), then counts what
arrived of the forgery: it must be 0.

Every wait is bounded; the processes are stopped by PID at the end of the module.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import sqlite3
import subprocess
import threading
import time
import urllib.request
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from kf_service.transport import Bus, BusError, BusSettings, Publisher, zenoh_config
from kf_service.wire import (
    ALERT_DECODER,
    FILTERED_DECODER,
    REJECT_REASONS,
    STATE_DECODER,
    Alert,
    RawFiducial,
    RawFrame,
    encode,
)

from ..conftest import REPO, free_port
from .conftest import command, wait_until

pytestmark = pytest.mark.integration

ZENOH = REPO / "deploy" / "zenoh"
CERTS_SH = REPO / "deploy" / "certs.sh"
INSTANCE = "or-test"
#: The identities of the room, and one the access control does not know.
NAMES = ("router", "kf-service", "tracker-cam0", "ui-nav", "recorder", "intruder")
#: The legitimate stream every control round trip feeds (a real array's key).
CONTROL_RAW = "kf/raw/cam0/femur"
CONTROL_FILTERED = "kf/filtered/cam0/femur"
#: The service's YAML: no `zenoh` section, so service.json5 speaks for the bus.
KF_YAML = "metrics:\n  bind: 127.0.0.1\n"
#: Forged messages sent per case, and the pause after them before counting, s.
FORGERIES = 20
GRACE_S = 0.3


@contextlib.contextmanager
def inside(folder: Path) -> Iterator[None]:
    """Run with ``folder`` as the working directory (Zenoh reads ``certs/...`` relative
    to it when a session opens), then go back."""
    before = Path.cwd()
    os.chdir(folder)
    try:
        yield
    finally:
        os.chdir(before)


def make_certs(outdir: Path, *names: str) -> None:
    """``deploy/certs.sh OUTDIR NAME...``, the shipped script."""
    subprocess.run(["bash", str(CERTS_SH), str(outdir), *names], check=True,
                   capture_output=True, timeout=60)  # fmt: skip


class Heard:
    """What one observing session received: ``(key, payload)`` in arrival order."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._items: list[tuple[str, bytes]] = []

    def __call__(self, key: str, payload: bytes) -> None:
        with self._lock:
            self._items.append((key, payload))

    def items(self) -> list[tuple[str, bytes]]:
        with self._lock:
            return list(self._items)

    def marked(self, marker: str) -> int:
        """Samples whose key or payload carries ``marker``."""
        needle = marker.encode()
        return sum(1 for key, payload in self.items() if marker in key or needle in payload)

    def on_key(self, key: str) -> list[bytes]:
        return [payload for k, payload in self.items() if k == key]


def wait_for_line(path: Path, text: str, proc: subprocess.Popen[bytes], timeout_s: float) -> None:
    """Wait until ``text`` is in the file ``path`` (a process's output), or fail."""
    def seen() -> bool:
        return proc.poll() is not None or (path.exists() and text in path.read_text())

    wait_until(seen, timeout_s=timeout_s, period_s=0.05)
    output = path.read_text() if path.exists() else ""
    if text not in output:
        raise AssertionError(f"{proc.args}: no {text!r} in its output:\n{output}")


def start(args: list[str], cwd: Path, log: Path) -> subprocess.Popen[bytes]:
    """Start a process with stdout and stderr to ``log``."""
    with log.open("wb") as out:
        return subprocess.Popen(args, cwd=cwd, stdout=out, stderr=subprocess.STDOUT,
                                env=dict(os.environ, PYTHONUNBUFFERED="1"))  # fmt: skip


def stop(proc: subprocess.Popen[bytes], timeout_s: float = 15.0) -> int:
    """SIGTERM ``proc`` (by PID), SIGKILL after ``timeout_s``; its exit code."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGUSR1)  # kf-router writes its stacks to its log
            time.sleep(1.0)
            proc.kill()
            proc.wait(timeout=timeout_s)
    return int(proc.returncode)


@dataclass
class Room:
    """The router, the service and the observers of one module."""

    folder: Path
    endpoint: str
    metrics_url: str
    router: subprocess.Popen[bytes]
    service: subprocess.Popen[bytes]
    ui_heard: Heard = field(default_factory=Heard)
    recorder_heard: Heard = field(default_factory=Heard)
    ui_tokens: list[tuple[str, bool]] = field(default_factory=list)
    buses: list[Bus] = field(default_factory=list)
    #: The control stream's publisher, and the last seq it sent (= frames sent).
    control: Publisher | None = None
    control_seq: int = 0

    def open(self, role: str, site: Path | None = None, endpoint: str | None = None) -> Bus:
        """A session from the shipped ``deploy/zenoh/{role}.json5`` with the router's
        test endpoint (or ``endpoint``) added, opened in ``site`` (default: the room's
        folder). The caller closes it (``with``)."""
        settings = BusSettings(config_file=ZENOH / f"{role}.json5",
                               connect=(endpoint or self.endpoint,))  # fmt: skip
        with inside(site or self.folder):
            return Bus(settings)

    def keep(self, role: str) -> Bus:
        """A session like ``open``'s, closed with the room."""
        bus = self.open(role)
        self.buses.append(bus)
        return bus

    def sample(self, name: str) -> float:
        """One series of the service's ``/metrics`` (0 if absent)."""
        with urllib.request.urlopen(self.metrics_url, timeout=5) as response:
            text = response.read().decode()
        for line in text.splitlines():
            if line.startswith(name + " "):
                return float(line.split()[-1])
        return 0.0

    def filtered_seqs(self, key: str = CONTROL_FILTERED) -> list[int]:
        """The ``seq`` of every filtered frame the UI heard on ``key``."""
        return [FILTERED_DECODER.decode(p).seq for p in self.ui_heard.on_key(key)]

    def control_round_trip(self, tracker: Bus) -> int:
        """Legitimate raw frames from the real tracker on the control array until the UI
        hears the service's filtered frame of one (at most 3: the service publishes with
        congestion control DROP, which may discard one on a starved machine). Returns
        the seq of the one heard."""
        if self.control is None:
            # BLOCK: the raw frame itself must reach the service
            self.control = tracker.publisher(CONTROL_RAW, drop_when_congested=False)
        for _attempt in range(3):
            self.control_seq += 1
            seq = self.control_seq
            frame = RawFrame(seq=seq, t_ns=time.time_ns(),
                             fiducials=[RawFiducial(1, (10.0, 20.0, 1000.0)),
                                        RawFiducial(2, (60.0, 20.0, 1000.0))])  # fmt: skip
            self.control(encode(frame))
            if wait_until(lambda: seq in self.filtered_seqs(), timeout_s=2.0):  # noqa: B023
                return seq
        raise AssertionError("no legitimate control frame came through: the room is broken")


@pytest.fixture(scope="module")
def room(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Room]:
    """Certificates, a router, a service, a UI and a recorder observing, a tracker."""
    folder = tmp_path_factory.mktemp("operating-room")
    make_certs(folder / "certs", *NAMES)
    port, metrics_port = free_port(), free_port()
    router = start(
        [*command("kf-router"), "--config", str(ZENOH / "router.json5"),
         "--listen", f"tls/127.0.0.1:{port}"],
        folder, folder / "router.log",
    )  # fmt: skip
    service: subprocess.Popen[bytes] | None = None
    built: Room | None = None
    try:
        wait_for_line(folder / "router.log", "ready", router, timeout_s=15.0)
        (folder / "kf.yaml").write_text(KF_YAML)
        service = start(
            [*command("kf-service"), "--config", str(folder / "kf.yaml"),
             "--zenoh-config", str(ZENOH / "service.json5"),
             "--connect", f"tls/localhost:{port}",
             "--metrics-port", str(metrics_port), "--instance", INSTANCE],
            folder, folder / "service.log",
        )  # fmt: skip
        wait_for_line(folder / "service.log", "ready:", service, timeout_s=20.0)
        built = Room(folder=folder, endpoint=f"tls/localhost:{port}",
                     metrics_url=f"http://127.0.0.1:{metrics_port}/metrics",
                     router=router, service=service)  # fmt: skip
        ui = built.keep("ui")
        ui.subscribe("kf/filtered/**", built.ui_heard)
        ui.subscribe("kf/alerts/**", built.ui_heard)
        ui.watch_liveliness("kf/service/**", lambda k, alive: built.ui_tokens.append((k, alive)))
        recorder = built.keep("recorder")
        recorder.subscribe("kf/**", built.recorder_heard)
        yield built
    finally:
        if built is not None:
            for bus in reversed(built.buses):
                with contextlib.suppress(Exception):
                    bus.close()
        if service is not None:
            stop(service)
        stop(router)


@pytest.fixture(scope="module")
def tracker(room: Room) -> Bus:
    """The real tracker's session (``tracker.json5``, CN tracker-cam0)."""
    return room.keep("tracker")


@pytest.fixture
def forger_sites(room: Room) -> dict[str, Path]:
    """Where each forging identity opens its session: the intruder presents a
    certificate of the site's CA with CN ``intruder`` through the tracker's file."""
    intruder = room.folder / "intruder-site"
    if not intruder.exists():
        (intruder / "certs").mkdir(parents=True)
        shutil.copy(room.folder / "certs" / "ca.pem", intruder / "certs" / "ca.pem")
        for suffix in ("pem", "key"):
            shutil.copy(room.folder / "certs" / f"intruder.{suffix}",
                        intruder / "certs" / f"tracker-cam0.{suffix}")  # fmt: skip
    return {"tracker": room.folder, "ui": room.folder, "intruder": intruder}


# ---- the legitimate flows ---------------------------------------------------------------

SIM_FRAMES = 200
#: frames/s: below the 200 of a real tracker, so that the five processes of the room do not
#: starve each other of the two CPUs of a CI machine (congestion control DROP discards a
#: frame that waits over 1 ms for a starved router to write it: the service's rule).
SIM_RATE = 100


@dataclass
class Procedure:
    """What one simulated run of 1 s at 200 fps left behind."""

    recording: Path
    record_exit: int
    sim_exit: int
    sim_log: str
    ui_filtered: list[bytes]
    ui_alerts: list[bytes]
    #: What the service counted of the stream: received, published, shed.
    received: float
    published: float
    shed: float
    rejected: float
    #: Tool definitions the service accepted (kf-sim publishes its array's geometry).
    tools_accepted: float


@pytest.fixture(scope="module")
def procedure(room: Room) -> Procedure:
    """A real ``kf-record`` (recorder.json5) records while a real ``kf-sim``
    (tracker.json5, tracker cam0, with truth) streams 1 s at 200 fps through the real
    service; the UI observer listens throughout."""
    folder = room.folder
    recording = folder / "procedure.db"
    recorder = start(
        [*command("kf-record"), "--out", str(recording),
         "--zenoh-config", str(ZENOH / "recorder.json5"), "--connect", room.endpoint],
        folder, folder / "record.log",
    )  # fmt: skip
    try:
        wait_for_line(folder / "record.log", "kf-record: recording", recorder, timeout_s=15.0)
        sim = subprocess.run(
            [*command("kf-sim"), "--zenoh-config", str(ZENOH / "tracker.json5"),
             "--connect", room.endpoint, "--tracker", "cam0", "--truth",
             "--duration", str(SIM_FRAMES / SIM_RATE), "--rate", str(SIM_RATE)],
            cwd=folder, capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        key = "kf/filtered/cam0/array0"
        # every frame is received, and then published or shed: wait for the sum
        def accounted() -> bool:
            return room.sample(f"kf_stream_frames_published_total{STREAM}") + room.sample(
                f"kf_stream_frames_shed_total{STREAM}") >= SIM_FRAMES  # fmt: skip

        wait_until(accounted, timeout_s=10.0, period_s=0.1)
        published = room.sample(f"kf_stream_frames_published_total{STREAM}")
        wait_until(lambda: len(room.ui_heard.on_key(key)) >= published, timeout_s=10.0)
        # the stream's end raises `stale` 0.1 s later: the alert path, through the router
        wait_until(lambda: len(room.ui_heard.on_key("kf/alerts/cam0/array0")) >= 1, 5.0)
        time.sleep(GRACE_S)  # let the recorder's own copies arrive too
    finally:
        record_exit = stop(recorder, timeout_s=10.0)
    return Procedure(
        recording=recording,
        record_exit=record_exit,
        sim_exit=sim.returncode,
        sim_log=sim.stderr,
        ui_filtered=room.ui_heard.on_key("kf/filtered/cam0/array0"),
        ui_alerts=room.ui_heard.on_key("kf/alerts/cam0/array0"),
        received=room.sample(f"kf_stream_frames_received_total{STREAM}"),
        published=room.sample(f"kf_stream_frames_published_total{STREAM}"),
        shed=room.sample(f"kf_stream_frames_shed_total{STREAM}"),
        rejected=sum(room.sample(f'kf_frames_rejected_total{{reason="{reason}"}}')
                     for reason in REJECT_REASONS),
        tools_accepted=room.sample('kf_tool_definitions_total{outcome="accepted"}'),
    )


STREAM = '{array="array0",tracker="cam0"}'


def test_every_frame_of_the_tracker_reaches_the_service(procedure: Procedure) -> None:
    assert procedure.sim_exit == 0, procedure.sim_log
    assert f"array0 {SIM_FRAMES}" in procedure.sim_log, procedure.sim_log
    assert procedure.received == SIM_FRAMES


def test_the_service_accounts_for_every_frame(procedure: Procedure) -> None:
    # Received = published + rejected + shed (docs/protocol.md). Shedding is the
    # service's answer to a CPU it cannot get in time (two frames waiting: the newest
    # wins), which a loaded 2-core test machine can cause; it is not the network's loss.
    assert procedure.rejected == 0
    assert procedure.received == procedure.published + procedure.shed
    assert procedure.published >= SIM_FRAMES * 0.9


def test_every_published_frame_reaches_the_ui(procedure: Procedure) -> None:
    frames = [FILTERED_DECODER.decode(p) for p in procedure.ui_filtered]
    seqs = [f.seq for f in frames]
    print(f"tracker sent {SIM_FRAMES}; service received {procedure.received:.0f},"
          f" published {procedure.published:.0f}, shed {procedure.shed:.0f};"
          f" UI heard {len(frames)}")  # fmt: skip
    # (Were one missing, the recording says where: a frame both the UI and the recorder
    # lack left the service's own link, whose DROP congestion control waits 50 µs.)
    assert len(frames) == procedure.published, sorted(set(range(SIM_FRAMES)) - set(seqs))
    # in order, each once, each one the tracker sent (a shed one is simply absent)
    assert seqs == sorted(set(seqs)) and set(seqs) <= set(range(SIM_FRAMES))
    assert {f.instance for f in frames} == {INSTANCE}, "outputs must name their instance"


def test_the_trackers_array_definition_reaches_the_service(procedure: Procedure) -> None:
    # kf-sim, as tracker-cam0, puts its array's tool definition on kf/geometry/cam0/...
    assert procedure.tools_accepted >= 1


def test_the_alerts_reach_the_ui(procedure: Procedure) -> None:
    alerts = [ALERT_DECODER.decode(p) for p in procedure.ui_alerts]
    assert any(a.kind == "stale" and a.active for a in alerts), alerts
    assert {a.instance for a in alerts} == {INSTANCE}


def test_the_recorder_stores_every_frame_of_every_stream(procedure: Procedure) -> None:
    assert procedure.record_exit == 0
    with contextlib.closing(sqlite3.connect(procedure.recording)) as db:
        counts = dict(db.execute(
            "SELECT stream, COUNT(*) FROM frames WHERE tracker = 'cam0' AND array = 'array0'"
            " GROUP BY stream"
        ).fetchall())  # fmt: skip
        alerts = db.execute(
            "SELECT COUNT(*) FROM alerts WHERE array = 'array0' AND kind = 'stale'"
        ).fetchone()[0]
        undecodable = db.execute("SELECT COUNT(*) FROM undecodable").fetchone()[0]
    streams = {stream: counts.get(stream) for stream in ("raw", "truth", "filtered")}
    assert streams == {"raw": SIM_FRAMES, "truth": SIM_FRAMES, "filtered": procedure.published}
    assert alerts >= 1
    assert undecodable == 0


def test_the_ui_reads_the_service_state(room: Room, procedure: Procedure) -> None:
    with room.open("ui") as ui:
        replies = ui.query("kf/service/*/state", timeout_s=2.0)
    assert len(replies) == 1
    state = STATE_DECODER.decode(replies[0])
    assert state.instance == INSTANCE
    assert ("cam0", "array0") in {(a.tracker, a.array) for a in state.arrays}


def services_alive(bus: Bus) -> list[str]:
    """The service instances whose token ``bus`` finds: ``kf/service/{instance}`` (the
    service may hold more tokens below its own, e.g. for a shard it serves)."""
    return sorted({"/".join(k.split("/")[:3]) for k in bus.alive("kf/service/**")})


def test_the_ui_sees_the_service_alive(room: Room) -> None:
    key = f"kf/service/{INSTANCE}"
    assert (key, True) in room.ui_tokens
    with room.open("ui") as ui:
        assert services_alive(ui) == [key]


def test_a_standby_service_sees_the_active_instance(room: Room) -> None:
    # A hot standby holds the kf-service certificate: it watches the active token.
    seen: list[tuple[str, bool]] = []
    key = f"kf/service/{INSTANCE}"
    with room.open("service") as standby:
        standby.watch_liveliness("kf/service/**", lambda k, alive: seen.append((k, alive)))
        assert wait_until(lambda: (key, True) in seen, timeout_s=5.0)
    with room.open("service") as standby:  # a fresh one asks (no subscriber to answer)
        assert services_alive(standby) == [key]


def test_the_service_fetches_array_definitions_from_the_tracker(room: Room) -> None:
    # The rights a late service needs: the tracker publishes and answers kf/geometry/...
    published = Heard()
    definition = b'{"array": "femur", "fiducials": {}}'
    with room.open("tracker") as tracker, room.open("service") as service:
        service.subscribe("kf/geometry/**", published)
        tracker.queryable("kf/geometry/cam0/femur", lambda: definition)
        time.sleep(GRACE_S)  # the declarations reach the router
        assert service.query("kf/geometry/**", timeout_s=2.0) == [definition]
        # BLOCK, as a definition must not be lost (and this test counts them)
        publish = tracker.publisher("kf/geometry/cam0/femur", drop_when_congested=False)
        for _ in range(5):
            publish(definition)
        assert wait_until(lambda: len(published.items()) == 5, timeout_s=5.0)


# ---- forged messages: each delivers 0 ----------------------------------------------------


def _raw(marker: str, seq: int) -> bytes:
    """A well-formed RawFrame carrying ``marker`` (decoders ignore unknown fields)."""
    frame = json.loads(encode(RawFrame(seq=seq, t_ns=time.time_ns(),
                                       fiducials=[RawFiducial(1, (0.0, 0.0, 900.0))])))  # fmt: skip
    frame["forged"] = marker
    return json.dumps(frame).encode()


def _filtered(marker: str) -> bytes:
    return json.dumps({"v": 1, "seq": 1, "t_ns": time.time_ns(), "t_pub_ns": time.time_ns(),
                       "fiducials": [], "pose": None, "instance": INSTANCE,
                       "forged": marker}).encode()  # fmt: skip


def _alert(marker: str) -> bytes:
    # The attack of the issue: clear a critical `lost` the surgeon must see.
    alert = json.loads(encode(Alert(seq=1, t_ns=time.time_ns(), kind="lost", active=False,
                                    fiducial=1, severity="critical", value=0.0,
                                    message="cleared", instance=INSTANCE)))  # fmt: skip
    alert["forged"] = marker
    return json.dumps(alert).encode()


#: (forging identity, what it forges, key, payload maker); the identity names the client
#: file it uses (the intruder uses the tracker's, with its own certificate).
PUTS: list[tuple[str, str, str, Callable[[str], bytes]]] = [
    ("tracker", "raw-of-another-camera", "kf/raw/cam1/femur", lambda m: _raw(m, 5)),
    ("tracker", "filtered", "kf/filtered/cam0/femur", _filtered),
    ("tracker", "alert", "kf/alerts/cam0/femur/1", _alert),
    ("ui", "raw-seq-0-restart", CONTROL_RAW, lambda m: _raw(m, 0)),
    ("ui", "filtered", "kf/filtered/cam0/femur", _filtered),
    ("ui", "alert", "kf/alerts/cam0/femur/1", _alert),
    ("ui", "truth", "kf/truth/cam0/femur", lambda m: _raw(m, 5)),
    ("ui", "geometry", "kf/geometry/cam0/femur", lambda m: json.dumps({"forged": m}).encode()),
    ("intruder", "raw-seq-0-restart", CONTROL_RAW, lambda m: _raw(m, 0)),
    ("intruder", "filtered", "kf/filtered/cam0/femur", _filtered),
    ("intruder", "alert", "kf/alerts/cam0/femur/1", _alert),
]


@pytest.mark.parametrize(
    ("forger", "what", "key", "payload"), PUTS, ids=[f"{p[0]}-puts-{p[1]}" for p in PUTS]
)
def test_a_forged_put_delivers_nothing(
    room: Room,
    tracker: Bus,
    forger_sites: dict[str, Path],
    forger: str,
    what: str,
    key: str,
    payload: Callable[[str], bytes],
) -> None:
    role = "tracker" if forger == "intruder" else forger
    marker = f"forged-{forger}-{what}"
    room.control_round_trip(tracker)  # the control stream exists before the attack
    restarts = room.sample("kf_stream_restarts_total")
    received = room.sample("kf_frames_received_total")
    sent = room.control_seq
    with room.open(role, site=forger_sites[forger]) as bad:
        for _ in range(FORGERIES):
            bad.put(key, payload(marker))
            time.sleep(0.002)
        time.sleep(GRACE_S)
    seq = room.control_round_trip(tracker)  # the observers hear what follows it
    delivered = room.ui_heard.marked(marker) + room.recorder_heard.marked(marker)
    print(f"{forger} puts {what} on {key}: {FORGERIES} sent, {delivered} delivered")
    assert delivered == 0
    # the service never saw it: only the control frames received, no restart, no seq 0
    assert room.sample("kf_frames_received_total") == received + (room.control_seq - sent)
    assert room.sample("kf_stream_restarts_total") == restarts
    assert 0 not in room.filtered_seqs() and seq in room.filtered_seqs()
    if key.startswith("kf/raw/cam1/"):
        assert room.ui_heard.on_key("kf/filtered/cam1/femur") == []


@pytest.mark.parametrize("forger", ["ui", "intruder"])
def test_a_forged_delete_delivers_nothing(
    room: Room, tracker: Bus, forger_sites: dict[str, Path], forger: str
) -> None:
    key = f"kf/filtered/cam0/forged-{forger}-delete"
    with room.open("tracker" if forger == "intruder" else forger,
                   site=forger_sites[forger]) as bad:  # fmt: skip
        for _ in range(FORGERIES):
            bad.session.delete(key)
        time.sleep(GRACE_S)
    room.control_round_trip(tracker)
    delivered = len(room.ui_heard.on_key(key)) + len(room.recorder_heard.on_key(key))
    print(f"{forger} deletes {key}: {FORGERIES} sent, {delivered} delivered")
    assert delivered == 0


@pytest.mark.parametrize("forger", ["tracker", "ui", "intruder"])
def test_a_forged_liveliness_token_is_never_seen(
    room: Room, forger_sites: dict[str, Path], forger: str
) -> None:
    fake = f"kf/service/forged-{forger}"
    with room.open("tracker" if forger == "intruder" else forger,
                   site=forger_sites[forger]) as bad:  # fmt: skip
        bad.liveliness_token(fake)
        time.sleep(GRACE_S)
        with room.open("ui") as ui:
            alive = ui.alive("kf/service/**")
    seen = [key for key, _ in room.ui_tokens if key == fake] + [k for k in alive if k == fake]
    print(f"{forger} declares token {fake}: {len(seen)} seen; seen alive: {alive}")
    assert f"kf/service/{INSTANCE}" in alive  # the real one is seen
    assert all(k.startswith(f"kf/service/{INSTANCE}") for k in alive)  # only the real one
    assert seen == []


def test_a_tracker_cannot_answer_for_the_service(room: Room) -> None:
    # A forged state queryable: the UI's state query is answered by the service alone.
    with room.open("tracker") as bad:
        bad.queryable("kf/service/forged/state", lambda: b'{"forged": "tracker-state"}')
        bad.queryable(f"kf/service/{INSTANCE}/state", lambda: b'{"forged": "tracker-state"}')
        time.sleep(GRACE_S)
        with room.open("ui") as ui:
            replies = ui.query("kf/service/*/state", timeout_s=2.0)
    forged = sum(1 for r in replies if b"forged" in r)
    print(f"tracker answers kf/service/*/state: {len(replies)} replies, {forged} forged")
    assert forged == 0
    assert [STATE_DECODER.decode(r).instance for r in replies] == [INSTANCE]


def test_an_unknown_certificate_hears_nothing(
    room: Room, tracker: Bus, forger_sites: dict[str, Path]
) -> None:
    heard = Heard()
    with room.open("tracker", site=forger_sites["intruder"]) as intruder:
        intruder.subscribe("kf/**", heard)
        time.sleep(GRACE_S)
        for _ in range(3):
            room.control_round_trip(tracker)  # raw in, filtered and alerts out: all routed
        time.sleep(GRACE_S)
        state = intruder.query(f"kf/service/{INSTANCE}/state", timeout_s=1.0)
        alive = intruder.alive("kf/service/**")
    print(f"intruder subscribes kf/**: {len(heard.items())} heard, {len(state)} state"
          f" replies, {len(alive)} tokens")  # fmt: skip
    assert heard.items() == []
    assert state == [] and alive == []


# ---- refused connections: no session, nothing delivered ----------------------------------


def _client_file(folder: Path, name: str, settings: dict[str, object]) -> Path:
    path = folder / f"{name}.json5"
    path.write_text(json.dumps(settings))
    return path


def _refused_settings(room: Room, case: str) -> tuple[BusSettings, Path]:
    """How a refused client tries to join, and from which folder."""
    folder = room.folder / f"refused-{case}"
    (folder / "certs").mkdir(parents=True, exist_ok=True)
    shutil.copy(room.folder / "certs" / "ca.pem", folder / "certs" / "ca.pem")
    port = room.endpoint.rsplit(":", 1)[1]
    off = {"multicast": {"enabled": False}, "gossip": {"enabled": False}}
    if case == "another-ca":
        # The right name, a certificate from another authority, through the real file.
        make_certs(folder / "rogue", "tracker-cam0")
        for suffix in ("pem", "key"):
            shutil.copy(folder / "rogue" / f"tracker-cam0.{suffix}", folder / "certs")
        return BusSettings(config_file=ZENOH / "tracker.json5", connect=(room.endpoint,)), folder
    if case == "no-certificate":
        # TLS that trusts the router, but presents nothing.
        path = _client_file(folder, case, {
            "mode": "client", "connect": {"endpoints": [room.endpoint]}, "scouting": off,
            "transport": {"link": {"tls": {"root_ca_certificate": "certs/ca.pem"}}},
        })  # fmt: skip
        return BusSettings(config_file=path), folder
    assert case == "plain-tcp"
    path = _client_file(folder, case, {
        "mode": "client", "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]}, "scouting": off,
    })  # fmt: skip
    return BusSettings(config_file=path), folder


@pytest.mark.parametrize("case", ["another-ca", "no-certificate", "plain-tcp"])
def test_a_refused_connection_delivers_nothing(room: Room, tracker: Bus, case: str) -> None:
    settings, folder = _refused_settings(room, case)
    delivered = 0
    for _attempt in range(3):
        with inside(folder), pytest.raises(BusError, match="Unable to connect"):
            bus = Bus(settings)
            try:  # not reached when refused; counted if it ever were let in
                bus.put("kf/filtered/cam0/femur", _filtered(f"refused-{case}"))
                delivered += 1
            finally:
                bus.close()
    room.control_round_trip(tracker)  # the room itself is unaffected
    delivered += room.ui_heard.marked(f"refused-{case}")
    print(f"{case}: 3 connections refused, {delivered} delivered")
    assert delivered == 0


def test_a_client_refuses_a_router_from_another_authority(room: Room) -> None:
    # An impostor router (its certificate signed by another CA) in the room's network:
    # the real tracker will not hand it a single frame.
    impostor = room.folder / "impostor"
    make_certs(impostor / "certs", "router")
    port = free_port()
    proc = start(
        [*command("kf-router"), "--config", str(ZENOH / "router.json5"),
         "--listen", f"tls/127.0.0.1:{port}"],
        impostor, impostor / "router.log",
    )  # fmt: skip
    try:
        wait_for_line(impostor / "router.log", "ready", proc, timeout_s=15.0)
        settings = BusSettings(config_file=ZENOH / "tracker.json5",
                               connect=(f"tls/localhost:{port}",))  # fmt: skip
        with inside(room.folder), pytest.raises(BusError, match="Unable to connect"):
            Bus(settings).close()
    finally:
        assert stop(proc) == 0


# ---- zenohd turns the admin space on: the access control still keeps it closed --------


@pytest.mark.parametrize("access_control", [True, False], ids=["shipped", "acl-off-control"])
def test_the_admin_space_zenohd_enables_answers_nobody(room: Room, access_control: bool) -> None:
    # zenohd enables the admin space (@/...) whatever the file says (kf-router keeps the
    # file's `enabled: false`). Run the shipped file as zenohd would, admin space on:
    # no identity is granted @/**, so a UI's query gets nothing. The control, with the
    # access control off, shows that the same query does reach the admin space.
    settings = json.loads(str(zenoh_config(BusSettings(config_file=ZENOH / "router.json5"))))
    settings["adminspace"]["enabled"] = True
    settings["access_control"]["enabled"] = access_control
    folder = room.folder / f"adminspace-{access_control}"
    folder.mkdir()
    (folder / "router.json").write_text(json.dumps(settings))
    port = free_port()
    proc = start(
        [*command("kf-router"), "--config", str(folder / "router.json"),
         "--listen", f"tls/127.0.0.1:{port}"],
        room.folder, folder / "router.log",
    )  # fmt: skip
    try:
        wait_for_line(folder / "router.log", "ready", proc, timeout_s=15.0)
        with room.open("ui", endpoint=f"tls/localhost:{port}") as ui:
            # the router's own part of the admin space (a session answers for itself
            # under @/<its own id>/session/..., which is not the router's to guard)
            (router_id,) = ui.session.info.routers_zid()
            replies = ui.query(f"@/{router_id}/**", timeout_s=2.0)
    finally:
        assert stop(proc) == 0
    print(f"admin space query, access control {access_control}: {len(replies)} replies")
    if access_control:
        assert replies == []
    else:
        assert replies, "the control query found no admin space: the test shows nothing"
