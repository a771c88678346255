"""The bus: the only module that imports zenoh.

It opens a session from the flags every kf command shares (``--mode``, ``--listen``,
``--connect``) and the daemon's ``zenoh`` configuration section, and hands out the few things the
service and its clients use: publishers, subscribers with a callback, a liveliness
token and a queryable. Everything is undeclared when the session closes.
"""

from __future__ import annotations

import argparse
import contextlib
import json
from collections.abc import Callable
from typing import Any

import zenoh

from .bus_settings import BusSettings, Mode
from .wire import ENCODING

__all__ = [
    "Bus",
    "BusError",
    "BusSettings",
    "Mode",
    "add_bus_arguments",
    "settings_from_args",
    "zenoh_config",
]


class BusError(RuntimeError):
    """The Zenoh session could not be opened or configured."""


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the Zenoh flags every kf command shares."""
    group = parser.add_argument_group("bus (Eclipse Zenoh)")
    group.add_argument(
        "--mode",
        choices=["peer", "client"],
        default=None,
        help="Zenoh mode (default: peer, or the config's)",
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


def settings_from_args(args: argparse.Namespace, base: BusSettings | None = None) -> BusSettings:
    """``base`` (from a config file, or the defaults) with the command-line flags added.

    Endpoints given on the command line are added to the configured ones; an endpoint
    named on the command line also turns multicast scouting off, so ``--connect`` to a
    known peer does not wander onto the site network.
    """
    base = base or BusSettings()
    listen = base.listen + tuple(args.listen)
    connect = base.connect + tuple(args.connect)
    explicit = bool(args.listen or args.connect)
    return BusSettings(
        mode=args.mode or base.mode,
        listen=listen,
        connect=connect,
        multicast_scouting=base.multicast_scouting and not explicit,
        low_latency=base.low_latency,
        config_file=base.config_file,
        extra=base.extra,
    )


def zenoh_config(settings: BusSettings) -> zenoh.Config:
    """The ``zenoh.Config`` of ``settings``."""
    try:
        config: zenoh.Config
        if settings.config_file is not None:
            config = zenoh.Config.from_file(str(settings.config_file))
        else:
            config = zenoh.Config()
        config.insert_json5("mode", json.dumps(settings.mode))
        if settings.listen:
            config.insert_json5("listen/endpoints", json.dumps(list(settings.listen)))
        if settings.connect:
            config.insert_json5("connect/endpoints", json.dumps(list(settings.connect)))
        config.insert_json5("scouting/multicast/enabled", json.dumps(settings.multicast_scouting))
        if settings.low_latency:
            config.insert_json5("transport/unicast/lowlatency", "true")
            config.insert_json5("transport/unicast/qos/enabled", "false")
        for key, value in settings.extra.items():
            config.insert_json5(key, json.dumps(value))
    except Exception as exc:  # zenoh raises its own ZError for bad keys and values
        raise BusError(f"bad Zenoh configuration: {exc}") from exc
    return config


class Bus:
    """An open Zenoh session with the operations kf-service and its clients need."""

    def __init__(self, settings: BusSettings) -> None:
        try:
            self.session = zenoh.open(zenoh_config(settings))
        except BusError:
            raise
        except Exception as exc:
            raise BusError(f"cannot open the Zenoh session: {exc}") from exc
        self._declared: list[Any] = []

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def publisher(
        self, key: str, *, express: bool = True, drop_when_congested: bool = True
    ) -> Callable[[bytes], None]:
        """A function that publishes JSON bytes on ``key``.

        ``express`` sends each message at once rather than batching it with others: a
        fresh pose is worth more than a few bytes of framing. For the same reason a
        congested link drops rather than blocks, except for publishers that must not
        lose a message (replays, tests that count every frame).
        """
        congestion = (
            zenoh.CongestionControl.DROP if drop_when_congested else zenoh.CongestionControl.BLOCK
        )
        pub = self.session.declare_publisher(
            key,
            encoding=zenoh.Encoding(ENCODING),
            congestion_control=congestion,
            priority=zenoh.Priority.REAL_TIME,
            express=express,
        )
        self._declared.append(pub)
        put: Callable[[bytes], None] = pub.put
        return put

    def put(self, key: str, payload: bytes) -> None:
        """Publish once on ``key`` without declaring a publisher (rare keys: alerts).

        Alerts are edges, sent once: a dropped one would leave a UI wrong until it asks
        the state queryable, so these block rather than drop on a congested link.
        """
        self.session.put(
            key,
            payload,
            encoding=zenoh.Encoding(ENCODING),
            congestion_control=zenoh.CongestionControl.BLOCK,
            priority=zenoh.Priority.REAL_TIME,
            express=True,
        )

    def subscribe(self, key_expr: str, on_message: Callable[[str, bytes], None]) -> None:
        """Call ``on_message(key, payload)`` on Zenoh's thread for every sample."""

        def callback(sample: zenoh.Sample) -> None:
            on_message(str(sample.key_expr), sample.payload.to_bytes())

        self._declared.append(self.session.declare_subscriber(key_expr, callback))

    def liveliness_token(self, key: str) -> None:
        """Declare a liveliness token on ``key`` for as long as the bus is open."""
        self._declared.append(self.session.liveliness().declare_token(key))

    def queryable(self, key: str, answer: Callable[[], bytes]) -> None:
        """Reply ``answer()`` (JSON bytes) to every query on ``key``."""

        def callback(query: zenoh.Query) -> None:
            query.reply(key, answer(), encoding=zenoh.Encoding(ENCODING))

        self._declared.append(self.session.declare_queryable(key, callback))

    def query(self, selector: str, timeout_s: float = 1.0) -> list[bytes]:
        """The payloads of every reply to ``selector`` within ``timeout_s``."""
        replies = self.session.get(selector, timeout=timeout_s)
        return [reply.ok.payload.to_bytes() for reply in replies if reply.ok is not None]

    def alive(self, key_expr: str, timeout_s: float = 1.0) -> list[str]:
        """The keys of the liveliness tokens matching ``key_expr`` now."""
        replies = self.session.liveliness().get(key_expr, timeout=timeout_s)
        return [str(reply.ok.key_expr) for reply in replies if reply.ok is not None]

    def close(self) -> None:
        """Undeclare everything, newest first, and close the session."""
        while self._declared:
            entity = self._declared.pop()
            with contextlib.suppress(Exception):  # already gone with a closing session
                entity.undeclare()
        self.session.close()  # type: ignore[no-untyped-call]
