"""``kf-service``: argument parsing, start-up order and exit codes.

Exit codes: 0 after a clean stop (SIGTERM/SIGINT) or a passing ``--check``; 2 for a
bad command line or configuration (nothing was opened); 1 when the bus or the
metrics endpoint cannot be opened.
"""

from __future__ import annotations

import argparse
import logging
import re
import signal
import socket
import sys
import threading
from pathlib import Path

from prometheus_client import CollectorRegistry

from . import __version__
from .app import Service, run
from .bus_flags import add_bus_arguments, settings_from_args
from .config import ConfigError, load_config
from .ratelimit import RateLimitedLog
from .shard import EVERY_STREAM, Shard
from .telemetry import Metrics, serve
from .transport import Bus, BusError, init_logging

_INSTANCE = re.compile(r"^[A-Za-z0-9_.\-]+$")
#: Zenoh's own message limit is the payload limit plus this, bytes: room for the key
#: expression and headers, so that Zenoh drops only what the service would refuse.
MESSAGE_OVERHEAD_BYTES = 4096


class _StoppedWaitingError(Exception):
    """A signal arrived while the service waited for its router."""


def default_instance(host: str, shard: Shard, standby: bool) -> str:
    """The instance name when ``--instance`` is not given: the host's, told apart by the
    shard and the standby role, so that an active and its standby (or two shards) on
    one host never share a name (and so a liveliness token)."""
    name = host if shard.count == 1 else f"{host}-shard{shard.index}of{shard.count}"
    return f"{name}-standby" if standby else name


def _shard(text: str) -> Shard:
    try:
        return Shard.parse(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from exc


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="kf-service",
        description="Per-fiducial Kalman filtering of optical-tracker streams over Zenoh.",
    )
    parser.add_argument(
        "--config",
        required=True,
        type=Path,
        metavar="PATH",
        help="YAML configuration (see deploy/or.yaml)",
    )
    parser.add_argument(
        "--check", action="store_true", help="validate the configuration and exit (0 ok, 2 invalid)"
    )
    add_bus_arguments(parser)
    parser.add_argument(
        "--metrics-port",
        type=int,
        default=None,
        metavar="N",
        help="Prometheus port (default: the config's, 9464)",
    )
    parser.add_argument(
        "--instance",
        default=None,
        metavar="NAME",
        help="instance name for the liveliness and state keys (default: host)",
    )
    parser.add_argument(
        "--shard",
        type=_shard,
        default=EVERY_STREAM,
        metavar="K/N",
        help="serve shard K of N of the (tracker, array) streams (default 0/1: all)",
    )
    parser.add_argument(
        "--standby",
        action="store_true",
        help="a hot standby: serve the shard only while no other instance serves it",
    )
    parser.add_argument(
        "--log-level",
        default="INFO",
        choices=["DEBUG", "INFO", "WARNING", "ERROR"],
        help="log threshold",
    )
    parser.add_argument("--version", action="version", version=f"kf-service {__version__}")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the daemon; return its exit code."""
    args = _parser().parse_args(argv)
    logging.basicConfig(
        level=args.log_level,
        stream=sys.stderr,
        format="%(asctime)s %(levelname)s kf-service: %(message)s",
    )
    log = logging.getLogger("kf_service")
    try:
        loaded = load_config(args.config)
    except ConfigError as exc:
        print(exc, file=sys.stderr)
        return 2
    instance = args.instance or default_instance(socket.gethostname(), args.shard, args.standby)
    if not _INSTANCE.match(instance):
        print(f"--instance: {instance!r} must be letters, digits, '_', '-', '.'", file=sys.stderr)
        return 2
    port = loaded.service.metrics.port if args.metrics_port is None else args.metrics_port
    if not 0 <= port <= 65535:
        print(f"--metrics-port: {port} is not a port number", file=sys.stderr)
        return 2
    if args.check:
        print(f"{args.config}: ok (digest {loaded.digest})")
        return 0

    limits = loaded.service.limits
    base = loaded.service.zenoh.bus_settings(
        args.config.parent, max_message_bytes=limits.max_payload_bytes + MESSAGE_OVERHEAD_BYTES
    )
    settings = settings_from_args(args, base)
    registry = CollectorRegistry()
    metrics = Metrics(registry)
    try:
        tls = loaded.service.metrics.tls
        server, bound_port = serve(
            registry,
            port,
            loaded.service.metrics.bind,
            None if tls is None else tls.resolved(args.config.parent),
        )
    except OSError as exc:
        log.error("cannot serve metrics on %s:%d: %s", loaded.service.metrics.bind, port, exc)
        return 1
    log.info(
        "kf-service %s: config %s (digest %s), metrics on %s://%s:%d/metrics, zenoh %s%s%s",
        __version__, args.config, loaded.digest, "http" if tls is None else "https",
        loaded.service.metrics.bind, bound_port,
        settings.mode or f"as in {settings.config_file}",
        f" listen {','.join(settings.listen)}" if settings.listen else "",
        f" connect {','.join(settings.connect)}" if settings.connect else "",
    )  # fmt: skip

    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        log.info("%s: stopping", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    waiting = RateLimitedLog(log, window_s=10.0)

    def on_wait(error: str) -> None:
        if stop.is_set():
            raise _StoppedWaitingError
        waiting.info("waiting", f"waiting for the router ({error}); trying again every 0.2 s")

    init_logging()
    try:
        bus = Bus(settings, on_wait=on_wait)
    except BusError as exc:
        server.shutdown()
        if isinstance(exc.__cause__, _StoppedWaitingError):
            return 0
        log.error("%s", exc)
        return 1
    try:
        run(Service(loaded, instance, metrics, shard=args.shard, standby=args.standby), bus, stop)
    finally:
        server.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
