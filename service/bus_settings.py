"""How to join the bus, as plain data (no zenoh import).

Kept apart from ``transport.py`` so that the configuration, and everything that reads
it (the pipeline's unit tests among them), never loads Zenoh.

Every setting that can be left unset is ``None`` here. Unset settings take the
defaults below, unless a Zenoh configuration file is given: the file then speaks for
itself, and only what was set explicitly (in the YAML or on the command line) is
applied on top of it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Final, Literal

Mode = Literal["peer", "client", "router"]

#: The defaults of a session opened without a Zenoh configuration file.
DEFAULT_MODE: Final = "peer"
DEFAULT_MULTICAST_SCOUTING = True
DEFAULT_LOW_LATENCY = False
#: The lease this session announces, ms: a peer or router that hears nothing from it for
#: this long closes the link, and with it the liveliness token. Zenoh's own default
#: (10 s) leaves a hung service looking alive for 10 s; at 1 s with 4 keep-alives a
#: lease, a UI sees a SIGSTOPped service die within about 1.3 s (docs/benchmarks.md).
DEFAULT_LEASE_MS = 1000
DEFAULT_KEEP_ALIVE = 4
#: How long a put with congestion control DROP waits for room on a full link before it
#: drops, µs. Zenoh's default, 1000 µs, lets one slow subscriber cost the frame path a
#: millisecond per put; a fresh pose a few µs later is worth more than a late one.
DEFAULT_WAIT_BEFORE_DROP_US = 50
#: Batches the send queue of the REAL_TIME priority holds (Zenoh's default 2, at most
#: 16): every kf message is REAL_TIME and express, one message a batch, so a burst of
#: 16 frames put at once (16 arrays of one camera frame) fits without waiting, and the
#: short wait above then only ever drops for a link that is really full.
DEFAULT_REAL_TIME_BATCHES = 16
#: Reconnection after a link is lost: first retry after 200 ms, growing by 1.25 per
#: attempt up to 400 ms, so that a router back after any outage is found within 0.4 s
#: (with a 1 s ceiling a router back after 3 s was found 0.8 s late: docs/benchmarks.md).
#: An attempt at a dead router costs a refused TCP connection.
DEFAULT_RETRY = {"period_init_ms": 200, "period_max_ms": 400, "period_increase_factor": 1.25}

@dataclass(frozen=True)
class BusSettings:
    """How to join the bus.

    Attributes:
        mode: ``peer`` (needs no router), ``client`` (through a router) or ``router``.
        listen: endpoints to listen on, e.g. ``tcp/127.0.0.1:7447`` (added to the file's).
        connect: endpoints to connect to (added to the file's).
        multicast_scouting: discover peers by UDP multicast (off in tests).
        low_latency: Zenoh's low-latency unicast transport (no batching, no QoS
            lanes); every peer of the session must set it alike.
        lease_ms: the lease announced to the other end, ms (``DEFAULT_LEASE_MS``).
        keep_alive: keep-alive messages per lease.
        max_message_bytes: the largest message Zenoh reassembles on receive; a backstop
            for the service's own payload limit, applied whatever the file says.
        config_file: a Zenoh JSON5 file for everything else (TLS, access, routers...).
        wait_for_router: in client mode, retry the first connection forever (every
            ``RETRY_CONNECT_S``) instead of failing when the router is not up yet.
        listen_replaces: ``listen`` replaces the file's listen endpoints instead of
            adding to them (a router told where to listen, as zenohd's ``--listen``).
    """

    mode: Mode | None = None
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast_scouting: bool | None = None
    low_latency: bool | None = None
    lease_ms: int | None = None
    keep_alive: int | None = None
    max_message_bytes: int | None = None
    config_file: Path | None = None
    wait_for_router: bool = False
    listen_replaces: bool = False
