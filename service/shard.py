"""More than one instance: shards of the streams, and a hot standby per shard.

``Shard(index, count)`` splits the (tracker, array) streams among ``count`` instances by
a stable hash of ``tracker/array`` (CRC-32, the same on every host and run): each stream
belongs to exactly one shard, so N instances with shards 0/N … N−1/N cover every stream
once, with no overlap and no gap.

An instance that serves a shard holds the liveliness token
``{prefix}/service/{instance}/shard/{index}-{count}/{since_ns}`` (``since_ns``: when it
began serving, ns since the epoch). A standby (``--standby``) of the same shard watches
those tokens: it serves nothing while one exists and takes over when the last one goes
(the active instance died: at once on SIGKILL, within its lease when hung). If two ever
serve the shard at once (a hung instance that comes back after its standby took over),
the one that began serving later wins and the other steps down to standby: the newer
filters are the ones fed all along. ``ShardRole`` is that rule, without I/O.
"""

from __future__ import annotations

import re
import zlib
from dataclasses import dataclass, field

_SHARD = re.compile(r"^(\d+)/(\d+)$")


@dataclass(frozen=True)
class Shard:
    """Shard ``index`` of ``count`` (0 ≤ index < count)."""

    index: int = 0
    count: int = 1

    @staticmethod
    def parse(text: str) -> Shard:
        """``K/N`` as a shard.

        Raises:
            ValueError: not ``K/N`` with 0 ≤ K < N.
        """
        match = _SHARD.match(text.strip())
        if match is None:
            raise ValueError(f"{text!r} is not K/N")
        index, count = int(match.group(1)), int(match.group(2))
        if not 0 <= index < count:
            raise ValueError(f"{text!r}: K must be 0 … N−1")
        return Shard(index, count)

    def owns(self, tracker: str, array: str) -> bool:
        """Whether the stream ``tracker/array`` belongs to this shard."""
        if self.count == 1:
            return True
        return zlib.crc32(f"{tracker}/{array}".encode()) % self.count == self.index

    @property
    def label(self) -> str:
        """``K-N``: the shard as one key chunk."""
        return f"{self.index}-{self.count}"

    def __str__(self) -> str:
        return f"{self.index}/{self.count}"


#: The one shard of a single instance: every stream.
EVERY_STREAM = Shard()


def token_key(prefix: str, instance: str, shard: Shard, since_ns: int) -> str:
    """The liveliness token of an instance serving ``shard`` since ``since_ns``."""
    return f"{prefix}/service/{instance}/shard/{shard.label}/{since_ns}"


def tokens_of(prefix: str, shard: Shard) -> str:
    """The key expression of every serving token of ``shard``."""
    return f"{prefix}/service/*/shard/{shard.label}/*"


def parse_token(key: str) -> tuple[str, int] | None:
    """``(instance, since_ns)`` of a serving token's key, or None if it is not one."""
    # {prefix}/service/{instance}/shard/{K-N}/{since_ns}, the prefix of one chunk or more
    parts = key.split("/")
    if len(parts) < 6 or parts[-5] != "service" or parts[-3] != "shard":
        return None
    if not parts[-1].isdigit():
        return None
    return parts[-4], int(parts[-1])


@dataclass
class ShardRole:
    """Whether this instance serves its shard, from the serving tokens it sees.

    Args:
        instance: this instance's name.
        standby: a standby serves only while no other instance does; an instance that
            is not one serves from the start (and so takes over from a standby that
            serves: it is the newer). One that steps down is a standby from then on.
    """

    instance: str
    standby: bool
    #: Serving tokens of the shard seen now: instance -> since_ns (this one's excluded).
    others: dict[str, int] = field(default_factory=dict)
    #: When this instance began serving (ns since the epoch), None while it does not.
    since_ns: int | None = None

    def heard(self, key: str, alive: bool) -> None:
        """A serving token of the shard appeared (``alive``) or went."""
        parsed = parse_token(key)
        if parsed is None or parsed[0] == self.instance:
            return
        name, since = parsed
        if alive:
            self.others[name] = since
        elif self.others.get(name) == since:
            del self.others[name]

    def decide(self, now_ns: int) -> str | None:
        """``"serve"`` when this instance should begin serving, ``"step down"`` when it
        should stop, None to go on as it is. ``now_ns``: ns since the epoch."""
        if self.since_ns is None:
            if not self.standby or not self.others:
                self.since_ns = now_ns
                return "serve"
            return None
        newer = [since for name, since in self.others.items()
                 if (since, name) > (self.since_ns, self.instance)]  # fmt: skip
        if newer:
            self.since_ns = None
            self.standby = True
            return "step down"
        return None
