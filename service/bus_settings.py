"""How to join the bus, as plain data (no zenoh import).

Kept apart from ``transport.py`` so that the configuration, and everything that reads
it (the pipeline's unit tests among them), never loads Zenoh.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

Mode = Literal["peer", "client"]


@dataclass(frozen=True)
class BusSettings:
    """How to join the bus.

    Attributes:
        mode: ``peer`` (default; needs no router) or ``client`` (through a router).
        listen: endpoints to listen on, e.g. ``tcp/127.0.0.1:7447``.
        connect: endpoints to connect to.
        multicast_scouting: discover peers by UDP multicast (off in tests).
        low_latency: Zenoh's low-latency unicast transport (no batching, no QoS
            lanes); every peer of the session must set it alike.
        config_file: a Zenoh JSON5 file for everything else (TLS, routers, ...);
            the settings above are applied on top of it.
    """

    mode: Mode = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = True
    low_latency: bool = False
    config_file: Path | None = None
    extra: dict[str, Any] = field(default_factory=dict)
