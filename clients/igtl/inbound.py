"""What a client sends the bridge: whole messages checked, or garbage named.

Slicer sends a few small messages (a version 2 message on connect, queries, status);
the bridge needs only their header version, which tells that the client speaks
version 2; any other message (a transform or an image the user pushes) is read,
checked and ignored. A stream that is not OpenIGTLink (a wrong version, a type or
device name that is not text, a body over ``max_body`` bytes, a CRC that does not
match) is garbage: the parser raises and the server disconnects the client.
"""

from __future__ import annotations

from .codec import HEADER_SIZE, CodecError, Header, parse_header
from .crc64 import crc64

#: The largest body accepted from a client, bytes: a volume Slicer pushes fits; a larger
#: size in a header that otherwise parses is garbage that happens to look like one.
MAX_CLIENT_BODY = 256 << 20


class GarbageError(ValueError):
    """A client's bytes are not OpenIGTLink. ``reason`` is the metric's label value."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


#: The label values of ``GarbageError.reason``.
GARBAGE_REASONS = ("header", "too_large", "crc")


class InboundParser:
    """Feed it a client's bytes as they come; it returns each whole message's header.

    Bodies are not kept: their CRC is computed as their bytes arrive, so a large
    message (an image Slicer pushes) costs no memory and little time.
    """

    def __init__(self, max_body: int = MAX_CLIENT_BODY) -> None:
        self._max_body = max_body
        self._head = bytearray()
        self._header: Header | None = None
        self._remaining = 0
        self._crc = 0

    def feed(self, data: bytes) -> list[Header]:
        """The headers of the messages ``data`` completes, CRC checked.

        Raises:
            GarbageError: the stream is not OpenIGTLink (see the module's docstring).
        """
        view, at = memoryview(data), 0
        done: list[Header] = []
        while at < len(view) or (self._header is not None and not self._remaining):
            if self._header is None:
                take = min(HEADER_SIZE - len(self._head), len(view) - at)
                self._head += view[at : at + take]
                at += take
                if len(self._head) < HEADER_SIZE:
                    break
                try:
                    header = parse_header(self._head)
                except CodecError as exc:
                    raise GarbageError("header", str(exc)) from exc
                if header.body_size > self._max_body:
                    raise GarbageError(
                        "too_large", f"a body of {header.body_size} bytes "
                        f"(the bridge accepts at most {self._max_body})"
                    )  # fmt: skip
                self._head.clear()
                self._header, self._remaining, self._crc = header, header.body_size, 0
                continue
            take = min(self._remaining, len(view) - at)
            self._crc = crc64(view[at : at + take], self._crc)
            self._remaining -= take
            at += take
            if self._remaining:
                break
            header, self._header = self._header, None
            if self._crc != header.crc:
                raise GarbageError("crc", f"{header.type_name} {header.device!r}: CRC mismatch")
            done.append(header)
        return done
