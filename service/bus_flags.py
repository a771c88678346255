"""The Zenoh flags every kf command shares, and the settings they give (no zenoh import).

``--mode``, ``--listen``, ``--connect`` and ``--zenoh-config`` mean the same for
kf-service, kf-sim, kf-record and the bridges; ``transport.Bus`` opens the session.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from .bus_settings import BusSettings


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the Zenoh flags every kf command shares."""
    group = parser.add_argument_group("bus (Eclipse Zenoh)")
    group.add_argument(
        "--mode",
        choices=["peer", "client"],
        default=None,
        help="Zenoh mode (default: peer, or the Zenoh config file's)",
    )
    group.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="EP",
        help="endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    group.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="EP",
        help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    group.add_argument(
        "--zenoh-config",
        type=Path,
        default=None,
        metavar="FILE",
        help="a Zenoh JSON5 configuration (TLS, router, access); its settings win over "
        "the defaults, --listen and --connect add endpoints",
    )


def settings_from_args(args: argparse.Namespace, base: BusSettings | None = None) -> BusSettings:
    """``base`` (from a config file, or the defaults) with the command-line flags added.

    Endpoints given on the command line are added to the configured ones; an endpoint
    named on the command line also turns multicast scouting off, so ``--connect`` to a
    known peer does not wander onto the site network. ``--zenoh-config`` replaces the
    base's Zenoh file.
    """
    base = base or BusSettings()
    explicit = bool(args.listen or args.connect)
    scouting = base.multicast_scouting
    if explicit:
        scouting = False
    config_file = getattr(args, "zenoh_config", None) or base.config_file
    return BusSettings(
        mode=args.mode or base.mode,
        listen=base.listen + tuple(args.listen),
        connect=base.connect + tuple(args.connect),
        multicast_scouting=scouting,
        low_latency=base.low_latency,
        lease_ms=base.lease_ms,
        keep_alive=base.keep_alive,
        max_message_bytes=base.max_message_bytes,
        config_file=config_file,
        wait_for_router=base.wait_for_router,
    )
