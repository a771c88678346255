"""A message on its way to the clients, packed at most once per header version.

The bridge builds one ``Outgoing`` per message and hands the same object to every
client; each client asks for the bytes of its own header version, and the first ask
of a version packs (and CRCs) them.
"""

from __future__ import annotations

from .codec import Metadata, pack_message


class Outgoing:
    """One message to send.

    Attributes:
        type_name, device: the header's type and device name.
        t_ns: its timestamp, the tracker's capture time (ns since the Unix epoch).
        content: the content (``content.py``).
        metadata: version 2's metadata, in order.
        arrival_ns: when the Zenoh sample it answers arrived (``time.time_ns``).
        coalesce: a newer message of the same device name replaces it in a client's
            queue (poses, fiducials, status); False for events (alerts), which are
            all sent.
        v1: also sent to version 1 clients (False for what only metadata can explain:
            a TRANSFORM whose pose is missing).
    """

    __slots__ = (
        "_packed",
        "arrival_ns",
        "coalesce",
        "content",
        "device",
        "metadata",
        "t_ns",
        "type_name",
        "v1",
    )

    def __init__(
        self,
        type_name: str,
        device: str,
        t_ns: int,
        content: bytes,
        *,
        metadata: Metadata = (),
        arrival_ns: int = 0,
        coalesce: bool = True,
        v1: bool = True,
    ) -> None:
        self.type_name = type_name
        self.device = device
        self.t_ns = t_ns
        self.content = content
        self.metadata = metadata
        self.arrival_ns = arrival_ns
        self.coalesce = coalesce
        self.v1 = v1
        self._packed: dict[int, bytes] = {}

    def for_version(self, version: int) -> bool:
        """Whether a client speaking ``version`` gets this message."""
        return version >= 2 or self.v1

    def packed(self, version: int) -> bytes:
        """The whole message in header ``version`` (1 or 2), packed once."""
        data = self._packed.get(version)
        if data is None:
            data = pack_message(
                self.type_name,
                self.device,
                max(self.t_ns, 0),
                self.content,
                version=version,
                metadata=self.metadata if version >= 2 else (),
            )
            self._packed[version] = data
        return data

    def __repr__(self) -> str:
        return f"Outgoing({self.type_name} {self.device} t_ns={self.t_ns})"
