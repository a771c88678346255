"""A hot standby's takeover, timed with real processes through a router.

The shipped deployment's picture on loopback: a ``kf-router`` (plain TCP, no scouting),
an active ``kf-service`` and a ``kf-service --standby`` for the same shard, both clients
of the router, a tracker (one array of two fiducials at 200 fps, a fresh array per
repeat) and a UI subscribed to ``kf/filtered/**``, both sessions of this process. Once
the UI has heard the active for a second, the active is

* **SIGKILLed** (it died): target, the issue's, the standby's first filtered frame at
  the UI within 1 s of the signal;
* **SIGSTOPped** (it hung): no target in the issue; the router notices the silent link
  after its lease (1 s, ``zenoh.lease_ms``), the token goes, and the standby takes over.
  The active then gets SIGCONT: it must stand by, publishing nothing more.

For each: the time from the signal to the standby's first frame at the UI, the frames
of the stream the UI heard from neither (the gap), frames heard from both for one
``seq`` (must be 0), frames the resumed active published after it resumed (must be 0),
and whether the standby's first frame said ``restarted``. Times are this process's
monotonic clock, medians and max over ``--repeats`` (default 5).

    python benchmarks/takeover.py [--repeats 5] [--only kill,stop]
"""

from __future__ import annotations

import argparse
import signal
import sys
import tempfile
import time
from pathlib import Path

from faults import (
    HEADER,
    PATIENCE_S,
    Child,
    Heard,
    Measured,
    Tracker,
    client_bus,
    closing_all,
    load_text,
    router_file,
    service_argv,
    start_router,
    wait_until,
)
from latency import free_port, zenoh_yaml


def takeover(folder: Path, config: Path, signum: int, repeats: int) -> tuple[Measured, list[str]]:
    """``repeats`` handovers after ``signum`` to the active; the timing and the notes."""
    name = signal.Signals(signum).name
    target = 1.0 if signum == signal.SIGKILL else None
    measured = Measured(f"{name} of the active → standby's first frame at the UI", target)
    notes: list[str] = []
    for r in range(repeats):
        port = free_port()
        endpoint = f"tcp/127.0.0.1:{port}"
        bus_args = ("--mode", "client", "--connect", endpoint)
        a, b = f"takeover-{name.lower()}-{r}-a", f"takeover-{name.lower()}-{r}-b"
        with closing_all() as undo:
            router = start_router(router_file(folder, port), port)
            undo.append(router.child.stop)
            active = Child("active", service_argv(config, free_port(), a, *bus_args))
            undo.append(active.stop)
            active.wait_for("ready:")
            standby = Child("standby", service_argv(
                config, free_port(), b, "--standby", *bus_args))  # fmt: skip
            undo.append(standby.stop)
            standby.wait_for("ready:")
            heard = Heard()
            ui = client_bus(endpoint)
            undo.append(ui.close)
            ui.subscribe("kf/filtered/**", heard)
            bus = client_bus(endpoint)
            undo.append(bus.close)
            tracker = Tracker(bus, f"takeover{r}")
            tracker.start()
            undo.append(tracker.finish)
            if not wait_until(lambda: len(heard.of(a)) >= 200, PATIENCE_S):  # noqa: B023
                raise RuntimeError(f"the UI never heard the active:\n{active.text()}")
            sent = active.send(signum)
            if not wait_until(lambda: bool(heard.of(b)), 15.0, period_s=0.001):  # noqa: B023
                notes.append(f"{name} run {r + 1}: the standby never published in 15 s")
                continue
            time.sleep(0.5)
            resumed = active.send(signal.SIGCONT) if signum == signal.SIGSTOP else None
            time.sleep(2.0 if resumed is not None else 0.0)
            tracker.finish()
            from_a, from_b = heard.of(a), heard.of(b)
            first_b = min(from_b)
            measured.values_s.append(first_b.t_s - sent)
            seqs_a, seqs_b = {f.seq for f in from_a}, {f.seq for f in from_b}
            gap = first_b.seq - max(seqs_a) - 1
            both = len(seqs_a & seqs_b)
            after = 0 if resumed is None else sum(f.t_s > resumed for f in from_a)
            print(f"  {name} {r + 1}/{repeats}: standby after {measured.values_s[-1] * 1e3:.0f}"
                  f" ms, gap {gap} frames, both {both}, resumed active published {after},"
                  f" restarted {first_b.restarted}; {load_text()}", flush=True)  # fmt: skip
            if both or after or not first_b.restarted:
                notes.append(f"{name} run {r + 1}: {both} seq from both, {after} frames from"
                             f" the resumed active, restarted {first_b.restarted}")  # fmt: skip
            notes.append(f"{name} run {r + 1}: gap {gap} frames ({gap * 5} ms at 200 fps)")
    return measured, notes


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=5, help="handovers of each kind")
    parser.add_argument("--only", default="kill,stop", help="kill, stop or both")
    args = parser.parse_args()
    kinds = {"kill": signal.SIGKILL, "stop": signal.SIGSTOP}
    print(f"# takeover.py: {args.repeats} repeats; {load_text()} at the start", flush=True)
    rows: list[Measured] = []
    notes: list[str] = []
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        config = folder / "service.yaml"
        config.write_text(zenoh_yaml())
        for kind in args.only.split(","):
            measured, said = takeover(folder, config, kinds[kind], args.repeats)
            rows.append(measured)
            notes.extend(said)
    print(HEADER)
    for row in rows:
        print(row.row())
    for note in notes:
        print(f"- {note}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
