"""``kf-igtl``: argument parsing, start-up order and exit codes.

Start-up: the OpenIGTLink port, then the metrics port, then the Zenoh session and its
two subscriptions, then ``ready:`` on stderr. Exit codes: 0 after SIGTERM or SIGINT,
2 for a bad command line, 1 when a port or the bus cannot be opened.
"""

from __future__ import annotations

import argparse
import logging
import signal
import socket
import sys

from prometheus_client import CollectorRegistry

from kf_service.bus_flags import add_bus_arguments, settings_from_args
from kf_service.transport import Bus, BusError
from kf_service.wire import DEFAULT_PREFIX

from .alerts import AlertBoard
from .intake import Intake
from .metrics import BridgeMetrics, serve
from .server import Bridge, BridgeOptions
from .translate import Translator

DEFAULT_PORT = 18944  # OpenIGTLink's and PlusServer's
DEFAULT_METRICS_PORT = 9465  # the service's is 9464
#: The largest filtered frame or alert taken from Zenoh, bytes (a 64-fiducial frame is
#: about 10 kB).
MAX_SAMPLE_BYTES = 1 << 20

log = logging.getLogger("kf_igtl")


def _positive(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def _port(text: str) -> int:
    value = int(text)
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"{text} is not a port number")
    return value


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``kf-igtl``."""
    parser = argparse.ArgumentParser(
        prog="kf-igtl",
        description="Serve kf-service's filtered poses, fiducials and alerts over OpenIGTLink "
        "(3D Slicer's OpenIGTLinkIF connects as a client). See docs/slicer.md.",
    )
    parser.add_argument("--port", type=_port, default=DEFAULT_PORT,
                        help=f"OpenIGTLink port (default {DEFAULT_PORT})")  # fmt: skip
    parser.add_argument(
        "--bind",
        default="127.0.0.1",
        help="address to listen on (default 127.0.0.1; 0.0.0.0 for a Slicer on another "
        "machine: OpenIGTLink has no authentication, so only on a trusted network)",
    )
    parser.add_argument("--rate", type=_positive, default=None, metavar="HZ",
                        help="frames per second per array at most, always the newest "
                        "(default: every frame)")  # fmt: skip
    parser.add_argument("--prefix", default=DEFAULT_PREFIX, help="key prefix (default kf)")
    parser.add_argument("--tracker", action="append", default=[], metavar="NAME",
                        help="bridge only this tracker (repeatable; default all)")  # fmt: skip
    parser.add_argument(
        "--valid-transforms-only",
        action="store_true",
        help="send a TRANSFORM only while its pose is valid, to version 2 clients too "
        "(as PlusServer does by default), so a Watchdog sees a missing pose as a stale one",
    )
    parser.add_argument("--metrics-port", type=_port, default=DEFAULT_METRICS_PORT,
                        help=f"Prometheus port (default {DEFAULT_METRICS_PORT}; 0: any free "
                        "port)")  # fmt: skip
    parser.add_argument("--metrics-bind", default="127.0.0.1",
                        help="metrics address (default 127.0.0.1)")  # fmt: skip
    parser.add_argument("--max-clients", type=int, default=16,
                        help="clients served at once (default 16)")  # fmt: skip
    parser.add_argument("--stall-timeout", type=_positive, default=10.0, metavar="S",
                        help="disconnect a client that reads nothing for S seconds while "
                        "messages wait for it (default 10)")  # fmt: skip
    parser.add_argument(
        "--alert-expiry",
        type=_positive,
        default=3.5,
        metavar="S",
        help="an active alert neither repeated nor cleared for S seconds was cleared "
        "unseen (default 3.5; the service repeats every 1 s)",
    )
    parser.add_argument(
        "--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"],
        help="log threshold",
    )  # fmt: skip
    add_bus_arguments(parser)
    return parser


def listen(bind: str, port: int) -> socket.socket:
    """A listening TCP socket on ``bind:port`` (address reuse on, so a restart can bind
    while old connections linger)."""
    family = socket.AF_INET6 if ":" in bind else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((bind, port))
        sock.listen(16)
    except OSError:
        sock.close()
        raise
    return sock


def main(argv: list[str] | None = None) -> int:
    """Run the bridge; return its exit code."""
    args = build_parser().parse_args(argv)
    if args.max_clients < 1:
        print("kf-igtl: --max-clients must be >= 1", file=sys.stderr)
        return 2
    logging.basicConfig(
        level=args.log_level,
        stream=sys.stderr,
        format="%(asctime)s %(levelname)s kf-igtl: %(message)s",
    )
    try:
        listener = listen(args.bind, args.port)
    except OSError as exc:
        log.error("cannot listen for OpenIGTLink on %s:%d: %s", args.bind, args.port, exc)
        return 1
    registry = CollectorRegistry()
    metrics = BridgeMetrics(registry)
    try:
        http, metrics_port = serve(registry, args.metrics_port, args.metrics_bind)
    except OSError as exc:
        log.error("cannot serve metrics on %s:%d: %s", args.metrics_bind, args.metrics_port, exc)
        listener.close()
        return 1
    intake = Intake(count_frame=metrics.frames_received.inc,
                    count_alert=metrics.alerts_received.inc)  # fmt: skip
    options = BridgeOptions(
        prefix=args.prefix,
        rate_hz=args.rate,
        trackers=frozenset(args.tracker),
        max_clients=args.max_clients,
        stall_timeout_s=args.stall_timeout,
    )
    translator = Translator(AlertBoard(expiry_s=args.alert_expiry), args.valid_transforms_only)
    bridge = Bridge(listener, intake, translator, metrics, options)

    def on_signal(signum: int, _frame: object) -> None:
        bridge.stop()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        bus = Bus(settings_from_args(args))
    except BusError as exc:
        log.error("%s", exc)
        http.shutdown()
        listener.close()
        return 1

    def oversize(key: str, size: int) -> None:
        metrics.undecodable.labels(stream="filtered" if "/filtered/" in key else "alerts").inc()

    try:
        bus.subscribe(f"{args.prefix}/filtered/**", intake.frame,
                      max_bytes=MAX_SAMPLE_BYTES, on_oversize=oversize)  # fmt: skip
        bus.subscribe(f"{args.prefix}/alerts/**", intake.alert,
                      max_bytes=MAX_SAMPLE_BYTES, on_oversize=oversize)  # fmt: skip
        where = listener.getsockname()
        log.info(
            "ready: OpenIGTLink on %s:%d, metrics on http://%s:%d/metrics, subscribed to "
            "%s/filtered/** and %s/alerts/**%s",
            where[0], where[1], args.metrics_bind, metrics_port, args.prefix, args.prefix,
            f", at most {args.rate:g} frames/s per array" if args.rate else "",
        )  # fmt: skip
        bridge.run()
    finally:
        bus.close()  # no callback runs after this
        intake.close()
        http.shutdown()
    log.info("stopped")
    return 0


if __name__ == "__main__":
    sys.exit(main())
