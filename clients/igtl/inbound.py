"""What a client sends the bridge: whole messages checked, or garbage named.

Slicer sends a few small messages (a version 2 message on connect, queries, status);
the bridge needs only their header version, which tells that the client speaks
version 2. A stream that is not OpenIGTLink (a wrong version, a type or device name
that is not text, a body over ``max_body`` bytes, a CRC that does not match) is
garbage: the parser raises and the server disconnects the client.
"""

from __future__ import annotations

from .codec import HEADER_SIZE, CodecError, Header, parse_header
from .crc64 import crc64

#: The largest body accepted from a client, bytes: control messages are tens of bytes,
#: and checking a larger CRC would hold the loop (about 0.1 µs a byte).
MAX_CLIENT_BODY = 65_536


class GarbageError(ValueError):
    """A client's bytes are not OpenIGTLink. ``reason`` is the metric's label value."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


#: The label values of ``GarbageError.reason``.
GARBAGE_REASONS = ("header", "too_large", "crc")


class InboundParser:
    """Feed it a client's bytes as they come; it returns each whole message's header."""

    def __init__(self, max_body: int = MAX_CLIENT_BODY) -> None:
        self._max_body = max_body
        self._buffer = bytearray()
        self._header: Header | None = None

    def feed(self, data: bytes) -> list[Header]:
        """The headers of the messages ``data`` completes, CRC checked.

        Raises:
            GarbageError: the stream is not OpenIGTLink (see the module's docstring).
        """
        self._buffer += data
        done: list[Header] = []
        while True:
            if self._header is None:
                if len(self._buffer) < HEADER_SIZE:
                    return done
                try:
                    self._header = parse_header(self._buffer[:HEADER_SIZE])
                except CodecError as exc:
                    raise GarbageError("header", str(exc)) from exc
                if self._header.body_size > self._max_body:
                    raise GarbageError(
                        "too_large", f"a body of {self._header.body_size} bytes "
                        f"(the bridge accepts at most {self._max_body})"
                    )  # fmt: skip
                del self._buffer[:HEADER_SIZE]
            header = self._header
            if len(self._buffer) < header.body_size:
                return done
            body = bytes(self._buffer[: header.body_size])
            del self._buffer[: header.body_size]
            self._header = None
            if crc64(body) != header.crc:
                raise GarbageError("crc", f"{header.type_name} {header.device!r}: CRC mismatch")
            done.append(header)
