"""``kf-router``: a Zenoh router run from Python, for hosts without ``zenohd``.

    kf-router --config deploy/zenoh/router.json5 [--listen ENDPOINT]...

It reads the same JSON5 file as ``zenohd`` (mTLS, access control, endpoints), forces
router mode, prints ``ready`` on stdout once it listens, and runs until SIGTERM or
SIGINT (exit 0). A file Zenoh refuses exits 2 with Zenoh's reason; a router that cannot
listen (the port is taken) exits 1. Access control, TLS and user/password checks run in
Zenoh's routing core, so this router enforces them as ``zenohd`` does
(``docs/deploy.md``).
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path

from kf_service.transport import Bus, BusError, BusSettings, zenoh_config


def main(argv: list[str] | None = None) -> int:
    """Run the router; return its exit code."""
    parser = argparse.ArgumentParser(prog="kf-router", description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--config", required=True, type=Path, metavar="FILE", help="Zenoh JSON5 configuration"
    )
    parser.add_argument(
        "--listen", action="append", default=[], metavar="EP", help="add a listen endpoint"
    )
    args = parser.parse_args(argv)
    if not args.config.is_file():
        print(f"kf-router: {args.config}: no such file", file=sys.stderr)
        return 2
    settings = BusSettings(mode="router", listen=tuple(args.listen), config_file=args.config)
    try:
        zenoh_config(settings)
    except BusError as exc:
        print(f"kf-router: {args.config}: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        bus = Bus(settings)
    except BusError as exc:
        print(f"kf-router: {exc}", file=sys.stderr)
        return 1
    with bus:
        print("ready", flush=True)
        stop.wait()
    return 0


if __name__ == "__main__":
    sys.exit(main())
