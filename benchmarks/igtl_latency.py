"""Latency of the OpenIGTLink bridge beside the Zenoh path's, in one run, on loopback.

Starts a real ``kf-service`` (the paper array's geometry configured, so every frame has
a pose) and a raw OpenIGTLink reader (a subprocess that says it speaks version 2, as
Slicer does, and reads and discards everything), runs the bridge in this process
(``kf_clients.igtl``: the same intake, loop and sockets as ``kf-igtl``) and drives it
with ``kf-sim`` at 200 fps. For every frame it records, with one clock:

- **Zenoh path:** ``t_pub_ns`` (the service's clock just before its put) to the
  sample's arrival in the bridge's Zenoh callback;
- **bridge:** that arrival to the TRANSFORM, and to the POINT, written in full to the
  reader's socket (``send`` returned): decode, translate, pack with CRC, write.

Prints p50 and p99 of each and the bridge's ratios to the Zenoh path, and the bridge
process's CPU per frame. The machine is a noisy 2-core VM: quote the medians and ratios.

    python benchmarks/igtl_latency.py                # 10 s at 200 fps, one reader
    python benchmarks/igtl_latency.py --readers 2    # two clients on the same frames
    python benchmarks/igtl_latency.py --quick        # 3 s, a smoke check
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from prometheus_client import CollectorRegistry

from kf_clients.igtl import content
from kf_clients.igtl.cli import listen
from kf_clients.igtl.codec import pack_message
from kf_clients.igtl.intake import Intake
from kf_clients.igtl.messages import Outgoing
from kf_clients.igtl.metrics import BridgeMetrics
from kf_clients.igtl.server import Bridge, BridgeOptions
from kf_clients.igtl.translate import Translator
from kf_clients.sim.scenarios.paper import PAPER_GEOMETRY_MM
from kf_service.transport import Bus, BusSettings
from kf_service.wire import FILTERED_DECODER

HERE = Path(__file__).resolve().parent
BIN = Path(sys.executable).parent
READER = """
import socket, sys
sock = socket.create_connection(("127.0.0.1", int(sys.argv[1])))
sock.sendall(bytes.fromhex(sys.argv[2]))
while sock.recv(1 << 16):
    pass
"""


class TimedIntake(Intake):
    """The bridge's intake, noting when the loop drains each frame (its wake-up)."""

    def __init__(self, **kwargs: object) -> None:
        super().__init__(**kwargs)  # type: ignore[arg-type]
        self.drained: dict[int, int] = {}  # arrival_ns -> time.time_ns at the drain

    def drain(self) -> tuple[list[tuple[str, bytes, int]], list[tuple[str, bytes, int]]]:
        start = time.time_ns()
        frames, alerts = super().drain()
        for _key, _payload, arrival_ns in frames:
            self.drained[arrival_ns] = start
        return frames, alerts


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def geometry_yaml() -> str:
    rows = "".join(
        f"      {i}: [{g[0]!r}, {g[1]!r}, {g[2]!r}]\n"
        for i, g in enumerate(PAPER_GEOMETRY_MM.tolist(), start=1)
    )
    return "zenoh:\n  multicast_scouting: false\narrays:\n  - name: array0\n    fiducials:\n" + rows


def percentiles_us(values_ns: list[int]) -> tuple[float, float]:
    data = np.asarray(values_ns, dtype=np.float64) / 1e3
    p50, p99 = np.percentile(data, [50, 99])
    return float(p50), float(p99)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=10.0, help="seconds of stream")
    parser.add_argument("--readers", type=int, default=1, help="OpenIGTLink clients")
    parser.add_argument("--quick", action="store_true", help="3 s")
    args = parser.parse_args()
    duration = 3.0 if args.quick else args.duration

    tmp = Path(tempfile.mkdtemp(prefix="kf-igtl-bench-"))
    (tmp / "kf.yaml").write_text(geometry_yaml())
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    service = subprocess.Popen(
        [str(BIN / "kf-service"), "--config", str(tmp / "kf.yaml"), "--listen", endpoint,
         "--metrics-port", str(free_port()), "--instance", "bench"],
        stdout=subprocess.DEVNULL, stderr=(tmp / "service.log").open("w"),
    )  # fmt: skip
    readers: list[subprocess.Popen[bytes]] = []
    bus = None
    try:
        deadline = time.monotonic() + 15
        while "ready:" not in (tmp / "service.log").read_text():
            if time.monotonic() > deadline or service.poll() is not None:
                raise SystemExit(f"kf-service did not start:\n{(tmp / 'service.log').read_text()}")
            time.sleep(0.05)

        # the bridge, in this process, with a trace of every message written
        written: dict[tuple[str, int], int] = {}  # (type, seq) -> sent_ns, first client
        arrivals: dict[int, int] = {}  # seq -> arrival_ns

        def trace(message: Outgoing, sent_ns: int) -> None:
            seq = int(dict(message.metadata).get("Seq", "-1"))
            written.setdefault((message.type_name, seq), sent_ns)
            arrivals.setdefault(seq, message.arrival_ns)

        published: list[bytes] = []
        registry = CollectorRegistry()
        metrics = BridgeMetrics(registry)
        intake = TimedIntake(count_frame=metrics.frames_received.inc)
        listener = listen("127.0.0.1", 0)
        port = listener.getsockname()[1]
        bridge = Bridge(listener, intake, Translator(), metrics, BridgeOptions(), trace=trace)
        bus = Bus(BusSettings(connect=(endpoint,), multicast_scouting=False))

        def on_frame(key: str, payload: bytes) -> None:
            intake.frame(key, payload)
            published.append(payload)  # decoded after the run, for t_pub_ns

        bus.subscribe("kf/filtered/**", on_frame)
        bus.subscribe("kf/alerts/**", intake.alert)
        loop = threading.Thread(target=bridge.run, daemon=True)
        loop.start()
        hello = pack_message("STATUS", "Hello", time.time_ns(),
                             content.status(content.Status(1, 0, "OK", "")), version=2)  # fmt: skip
        for _ in range(args.readers):
            readers.append(subprocess.Popen([sys.executable, "-c", READER, str(port), hello.hex()]))
        while (registry.get_sample_value("kf_igtl_clients") or 0) < args.readers:
            time.sleep(0.05)
        time.sleep(0.5)

        cpu0 = time.process_time()
        sim = subprocess.run(
            [str(BIN / "kf-sim"), "--duration", str(duration), "--connect", endpoint],
            capture_output=True, text=True, check=False,
        )  # fmt: skip
        time.sleep(0.5)
        cpu_s = time.process_time() - cpu0
        bridge.stop()
        loop.join(5)
        if sim.returncode != 0:
            raise SystemExit(sim.stderr)
    finally:
        if bus is not None:
            bus.close()
        for reader in readers:
            reader.kill()
            reader.wait()
        service.send_signal(signal.SIGTERM)
        service.wait(10)

    t_pub = {}
    for payload in published:
        frame = FILTERED_DECODER.decode(payload)
        t_pub[frame.seq] = frame.t_pub_ns
    seqs = sorted(s for s in arrivals if s in t_pub)
    zenoh = [arrivals[s] - t_pub[s] for s in seqs]
    rows = [("Zenoh: service put → bridge callback", zenoh),
            ("bridge: callback → loop awake",
             [intake.drained[arrivals[s]] - arrivals[s] for s in seqs
              if arrivals[s] in intake.drained])]  # fmt: skip
    for type_name in ("TRANSFORM", "POINT"):
        rows.append((f"bridge: callback → {type_name} written",
                     [written[(type_name, s)] - arrivals[s] for s in seqs
                      if (type_name, s) in written]))  # fmt: skip
    z50, z99 = percentiles_us(zenoh)
    print(f"kf-igtl latency, {len(seqs)} frames at 200 fps, {args.readers} reader(s), "
          f"version 2, 1 array of 4 fiducials with pose")  # fmt: skip
    print(f"{'path':<38} {'n':>6} {'p50 µs':>8} {'p99 µs':>8} {'p50/Zenoh':>10} {'p99/Zenoh':>10}")
    for name, values in rows:
        p50, p99 = percentiles_us(values)
        print(f"{name:<38} {len(values):>6} {p50:>8.0f} {p99:>8.0f} "
              f"{p50 / z50:>10.2f} {p99 / z99:>10.2f}")  # fmt: skip
    frames = registry.get_sample_value("kf_igtl_frames_forwarded_total") or 0.0
    print(f"bridge process CPU: {1e6 * cpu_s / max(frames, 1):.0f} µs per frame forwarded "
          f"({frames:.0f} frames; Zenoh's threads included)")  # fmt: skip
    return 0


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(main())
