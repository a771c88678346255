"""The bus: the only module in ``service/`` that imports zenoh.

It opens a session from ``BusSettings`` (the daemon's ``zenoh`` section and the flags
every kf command shares, ``bus_flags.py``), and hands out the few things the service
and its clients use: publishers, subscribers with a callback, liveliness tokens and
subscribers, and queryables.
Everything is undeclared when the session closes.

Nothing here blocks on a consumer: every put uses congestion control DROP, and a
full link makes Zenoh drop after ``DEFAULT_WAIT_BEFORE_DROP_US`` rather than wait.
"""

from __future__ import annotations

import contextlib
import json
import time
from collections.abc import Callable
from typing import Any

import zenoh

from .bus_settings import (
    DEFAULT_KEEP_ALIVE,
    DEFAULT_LEASE_MS,
    DEFAULT_LOW_LATENCY,
    DEFAULT_MODE,
    DEFAULT_MULTICAST_SCOUTING,
    DEFAULT_REAL_TIME_BATCHES,
    DEFAULT_RETRY,
    DEFAULT_WAIT_BEFORE_DROP_US,
    BusSettings,
    Mode,
)
from .wire import ENCODING

__all__ = [
    "RETRY_CONNECT_S",
    "Bus",
    "BusError",
    "BusSettings",
    "Mode",
    "Publisher",
    "QueryInbox",
    "init_logging",
    "zenoh_config",
]

#: How often a session waiting for its router tries again, s.
RETRY_CONNECT_S = 0.2


class BusError(RuntimeError):
    """The Zenoh session could not be opened or configured."""


def _insert(config: zenoh.Config, key: str, value: object) -> None:
    config.insert_json5(key, json.dumps(value))


def _endpoints(
    config: zenoh.Config, key: str, added: tuple[str, ...], replace: bool = False
) -> None:
    """Add ``added`` to the endpoint list at ``key`` (a file's list is kept, unless
    ``replace``)."""
    if not added:
        return
    current = json.loads(config.get_json(key))
    listed = current if isinstance(current, list) and not replace else []
    _insert(config, key, [*listed, *[ep for ep in added if ep not in listed]])


def zenoh_config(settings: BusSettings) -> zenoh.Config:
    """The ``zenoh.Config`` of ``settings``.

    Without a file, every unset setting takes its default (``bus_settings``); with one,
    only the settings given explicitly are applied on top of it.
    """
    from_file = settings.config_file is not None

    def chosen(value: Any, default: Any) -> Any:
        return value if value is not None else (None if from_file else default)

    try:
        config: zenoh.Config
        if settings.config_file is not None:
            config = zenoh.Config.from_file(str(settings.config_file))
        else:
            config = zenoh.Config()
        for key, value in (
            ("mode", chosen(settings.mode, DEFAULT_MODE)),
            ("scouting/multicast/enabled",
             chosen(settings.multicast_scouting, DEFAULT_MULTICAST_SCOUTING)),
            ("transport/link/tx/lease", chosen(settings.lease_ms, DEFAULT_LEASE_MS)),
            ("transport/link/tx/keep_alive", chosen(settings.keep_alive, DEFAULT_KEEP_ALIVE)),
            ("transport/link/rx/max_message_size", settings.max_message_bytes),
        ):  # fmt: skip
            if value is not None:
                _insert(config, key, value)
        if _mode(config) == "router":
            # A router does not wait for scouting results before it serves (Zenoh's
            # default delay, 500 ms, is for peers looking for each other).
            _insert(config, "scouting/delay", 0)
        if not from_file:
            _insert(
                config,
                "transport/link/tx/queue/congestion_control/drop/wait_before_drop",
                DEFAULT_WAIT_BEFORE_DROP_US,
            )
            _insert(config, "transport/link/tx/queue/size/real_time", DEFAULT_REAL_TIME_BATCHES)
            _insert(config, "connect/retry", DEFAULT_RETRY)
        if chosen(settings.low_latency, DEFAULT_LOW_LATENCY):
            _insert(config, "transport/unicast/lowlatency", True)
            _insert(config, "transport/unicast/qos/enabled", False)
        _endpoints(config, "listen/endpoints", settings.listen, settings.listen_replaces)
        _endpoints(config, "connect/endpoints", settings.connect)
    except Exception as exc:  # zenoh raises its own ZError for bad keys and values
        raise BusError(f"bad Zenoh configuration: {exc}") from exc
    return config


def _mode(config: zenoh.Config) -> str:
    return str(json.loads(config.get_json("mode")))


class Publisher:
    """A declared publisher: call it with JSON bytes to put; ``close`` undeclares it."""

    def __init__(self, bus: Bus, publisher: zenoh.Publisher) -> None:
        self._bus = bus
        self._publisher = publisher
        self.put: Callable[[bytes], None] = publisher.put

    def __call__(self, payload: bytes) -> None:
        self.put(payload)

    def close(self) -> None:
        """Undeclare the publisher (idempotent)."""
        self._bus._forget(self._publisher)


class QueryInbox:
    """Queries waiting for an answer, held in Zenoh's own ring (no Python on arrival).

    A flood of queries overwrites the oldest waiting ones; the owner answers at its own
    pace with ``answer``, from its own thread.
    """

    def __init__(self, queryable: Any, key: str) -> None:
        self._queryable = queryable
        self._key = key

    def answer(self, reply: Callable[[], bytes], limit: int) -> int:
        """Reply ``reply()`` to at most ``limit`` waiting queries (built once if any);
        return how many were answered."""
        payload: bytes | None = None
        answered = 0
        while answered < limit:
            query = self._queryable.try_recv()
            if query is None:
                break
            if payload is None:
                payload = reply()
            with contextlib.suppress(Exception):  # the querier may be gone
                query.reply(
                    self._key,
                    payload,
                    encoding=zenoh.Encoding(ENCODING),
                    congestion_control=zenoh.CongestionControl.DROP,
                )
            query.drop()
            answered += 1
        return answered


def init_logging() -> None:
    """Zenoh's own log at ``error``, or as ``RUST_LOG`` says (e.g.
    ``RUST_LOG=zenoh::net::routing::interceptor::access_control=trace`` shows every
    access-control denial). Called once by each command, at its start."""
    zenoh.init_log_from_env_or("error")


class Bus:
    """An open Zenoh session with the operations kf-service and its clients need.

    Args:
        settings: how to join.
        on_wait: with ``settings.wait_for_router`` in client mode, called with the
            error each time the router could not be reached (the caller logs it).
    """

    def __init__(
        self, settings: BusSettings, on_wait: Callable[[str], None] | None = None
    ) -> None:
        config = zenoh_config(settings)
        try:
            if settings.wait_for_router and _mode(config) == "client":
                self.session = self._open_waiting(config, on_wait)
            else:
                self.session = zenoh.open(config)
        except Exception as exc:
            raise BusError(f"cannot open the Zenoh session: {exc}") from exc
        #: Declared entities by id, oldest first (a dict: a dropped stream's publisher
        #: is undeclared in O(1) among thousands).
        self._declared: dict[int, Any] = {}

    @staticmethod
    def _open_waiting(
        config: zenoh.Config, on_wait: Callable[[str], None] | None
    ) -> zenoh.Session:
        """Open in client mode, trying again every ``RETRY_CONNECT_S`` until connected.

        Each attempt fails at once while the router is down (Zenoh's own first-connect
        retry backs off to seconds, which would leave a started service deaf for that
        long after the router appears).
        """
        _insert(config, "connect/timeout_ms", 0)
        _insert(config, "connect/exit_on_failure", True)
        while True:
            try:
                return zenoh.open(config)
            except Exception as exc:  # ZError: no router yet
                if on_wait is not None:
                    on_wait(str(exc).split(" at ", 1)[0])
                time.sleep(RETRY_CONNECT_S)

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def publisher(
        self, key: str, *, express: bool = True, drop_when_congested: bool = True
    ) -> Publisher:
        """A publisher of JSON bytes on ``key`` (call it to put).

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
        self._keep(pub)
        return Publisher(self, pub)

    def put(self, key: str, payload: bytes) -> None:
        """Publish once on ``key`` without declaring a publisher (rare keys: alerts).

        Congestion control DROP, as for every put of the service: a slow subscriber
        must not stall the frame path. Active alerts are repeated (``alerts.repeat_s``),
        so a subscriber whose link dropped an edge converges within that period.
        """
        self.session.put(
            key,
            payload,
            encoding=zenoh.Encoding(ENCODING),
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.REAL_TIME,
            express=True,
        )

    def subscribe(
        self,
        key_expr: str,
        on_message: Callable[[str, bytes], None],
        *,
        max_bytes: int | None = None,
        on_oversize: Callable[[str, int], None] | None = None,
    ) -> None:
        """Call ``on_message(key, payload)`` on Zenoh's thread for every sample.

        With ``max_bytes``, a larger payload is not copied out of Zenoh at all:
        ``on_oversize(key, size)`` is called instead.
        """

        def callback(sample: zenoh.Sample) -> None:
            payload = sample.payload
            if max_bytes is not None and len(payload) > max_bytes:
                if on_oversize is not None:
                    on_oversize(str(sample.key_expr), len(payload))
                return
            on_message(str(sample.key_expr), payload.to_bytes())

        self._keep(self.session.declare_subscriber(key_expr, callback))

    def liveliness_token(self, key: str) -> Callable[[], None]:
        """Declare a liveliness token on ``key``; returns a function that undeclares it."""
        token = self.session.liveliness().declare_token(key)
        self._keep(token)
        return lambda: self._forget(token)

    def watch_liveliness(
        self, key_expr: str, on_change: Callable[[str, bool], None]
    ) -> None:
        """Call ``on_change(key, alive)`` for tokens matching ``key_expr``, those alive
        now included (on Zenoh's thread)."""

        def callback(sample: zenoh.Sample) -> None:
            on_change(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

        self._keep(self.session.liveliness().declare_subscriber(key_expr, callback, history=True))

    def queryable(self, key: str, answer: Callable[[], bytes]) -> None:
        """Reply ``answer()`` (JSON bytes) to every query on ``key``, on Zenoh's thread
        (clients; the service answers from its own thread with ``query_inbox``)."""

        def callback(query: zenoh.Query) -> None:
            query.reply(key, answer(), encoding=zenoh.Encoding(ENCODING))

        self._keep(self.session.declare_queryable(key, callback))

    def query_inbox(self, key: str, capacity: int) -> QueryInbox:
        """Queries on ``key`` held in a ring of ``capacity`` until answered."""
        queryable = self.session.declare_queryable(key, zenoh.handlers.RingChannel(capacity))
        self._keep(queryable)
        return QueryInbox(queryable, key)

    def ask(
        self, selector: str, on_reply: Callable[[str, bytes], None], timeout_s: float = 2.0
    ) -> None:
        """Query ``selector`` without waiting: ``on_reply(key, payload)`` runs on Zenoh's
        thread for each reply that comes within ``timeout_s``."""

        def callback(reply: zenoh.Reply) -> None:
            if reply.ok is not None:
                on_reply(str(reply.ok.key_expr), reply.ok.payload.to_bytes())

        self.session.get(selector, callback, timeout=timeout_s)

    def query(self, selector: str, timeout_s: float = 1.0) -> list[bytes]:
        """The payloads of every reply to ``selector`` within ``timeout_s``."""
        replies = self.session.get(selector, timeout=timeout_s)
        return [reply.ok.payload.to_bytes() for reply in replies if reply.ok is not None]

    def alive(self, key_expr: str, timeout_s: float = 1.0) -> list[str]:
        """The keys of the liveliness tokens matching ``key_expr`` now."""
        replies = self.session.liveliness().get(key_expr, timeout=timeout_s)
        return [str(reply.ok.key_expr) for reply in replies if reply.ok is not None]

    def _keep(self, entity: Any) -> None:
        self._declared[id(entity)] = entity

    def _forget(self, entity: Any) -> None:
        """Undeclare one entity now, if it is still declared on this bus."""
        if self._declared.pop(id(entity), None) is not None:
            with contextlib.suppress(Exception):  # already gone with a closing session
                entity.undeclare()

    @property
    def declared(self) -> int:
        """Entities declared now (publishers, subscribers, tokens, queryables)."""
        return len(self._declared)

    def close(self) -> None:
        """Undeclare everything, newest first, and close the session."""
        while self._declared:
            _, entity = self._declared.popitem()
            with contextlib.suppress(Exception):  # already gone with a closing session
                entity.undeclare()
        self.session.close()  # type: ignore[no-untyped-call]
