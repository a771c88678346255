"""``kf-router``: a Zenoh router run from Python, for hosts without ``zenohd``.

    kf-router --config deploy/zenoh/router.json5 [--listen ENDPOINT]...

It reads the same JSON5 file as ``zenohd`` (mTLS, access control, endpoints), forces
router mode, prints ``ready`` on stdout once it listens, and runs until SIGTERM or
SIGINT (exit 0; should Zenoh not have closed the session within 5 s, it exits all the
same, with every thread's stack on stderr, which ``kill -USR1`` also prints).
``--listen`` replaces the file's listen endpoints, as ``zenohd``'s own ``--listen``
does (a test listens on ``tls/127.0.0.1:<free port>`` instead of the file's
``tls/0.0.0.0:7447``); everything else comes from the file. A file or endpoint Zenoh
refuses exits 2 with Zenoh's reason; a router that cannot listen (the port is taken, a
certificate is unreadable) exits 1. Access control, TLS and user/password checks run in
Zenoh's routing core, so this router enforces them as ``zenohd`` does
(``docs/deploy.md``). Relative certificate paths in the file are relative to the
working directory, as for ``zenohd``.
"""

from __future__ import annotations

import argparse
import faulthandler
import os
import signal
import sys
import threading
from pathlib import Path

from kf_service.transport import Bus, BusError, BusSettings, init_logging, zenoh_config

#: How long the session may take to close after SIGTERM before the process exits
#: anyway, s (the OS closes the sockets; a router keeps no state).
CLOSE_TIMEOUT_S = 5.0


def main(argv: list[str] | None = None) -> int:
    """Run the router; return its exit code."""
    parser = argparse.ArgumentParser(prog="kf-router", description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--config", required=True, type=Path, metavar="FILE", help="Zenoh JSON5 configuration"
    )
    parser.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="EP",
        help="listen on EP instead of the file's endpoints (repeatable), as zenohd's --listen",
    )
    args = parser.parse_args(argv)
    if not args.config.is_file():
        print(f"kf-router: {args.config}: no such file", file=sys.stderr)
        return 2
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        zenoh_config(BusSettings(listen=tuple(args.listen)))
    except BusError as exc:
        print(f"kf-router: --listen: {exc}", file=sys.stderr)
        return 2
    # --listen replaces the file's endpoints, as zenohd's does: a router told where to
    # listen must not also open the file's port.
    settings = BusSettings(
        mode="router", config_file=args.config, listen=tuple(args.listen), listen_replaces=True
    )
    try:
        zenoh_config(settings)
    except BusError as exc:
        print(f"kf-router: {args.config}: {exc}", file=sys.stderr)
        return 2
    init_logging()
    try:
        bus = Bus(settings)
    except BusError as exc:
        print(f"kf-router: {exc}", file=sys.stderr)
        return 1
    # `kill -USR1 <pid>` writes every thread's Python stack to stderr (a hung router)
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    print("ready", flush=True)
    stop.wait()
    if not closed_within(bus, CLOSE_TIMEOUT_S):
        # Stopping is what SIGTERM asks for: do it, and leave the stacks for a report.
        print(f"kf-router: the Zenoh session did not close within {CLOSE_TIMEOUT_S:.0f} s;"
              " exiting", file=sys.stderr, flush=True)  # fmt: skip
        faulthandler.dump_traceback(file=sys.stderr, all_threads=True)
        sys.stdout.flush()
        os._exit(0)
    return 0


def closed_within(bus: Bus, timeout_s: float) -> bool:
    """Close ``bus`` on another thread; whether it finished within ``timeout_s``."""
    closer = threading.Thread(target=bus.close, name="kf-router-close", daemon=True)
    closer.start()
    closer.join(timeout_s)
    return not closer.is_alive()


if __name__ == "__main__":
    sys.exit(main())
