"""OpenIGTLink framing: the 58-byte header, version 2's extended header and metadata.

Every OpenIGTLink message is a header followed by a body, all numbers big-endian
(``Documents/Protocol/header.md`` of OpenIGTLink):

| field | type | meaning |
|---|---|---|
| version | uint16 | header version: 1 (protocol 1 and 2) or 2 (protocol 3) |
| type | char[12] | message type, e.g. ``TRANSFORM``, NUL-padded |
| device name | char[20] | e.g. ``StylusToTracker``, NUL-padded |
| timestamp | uint32 + uint32 | seconds since the Unix epoch; fraction of a second, 2⁻³² s |
| body size | uint64 | bytes of the body |
| CRC | uint64 | CRC-64 (``crc64``) of the whole body |

In version 1 the body is the content. In version 2 it is a 12-byte extended header
(its own size, the metadata header's size, the metadata's size, a message id), then
the content, then the metadata: a uint16 count, one (key size uint16, value encoding
uint16, value size uint32) entry per item, then the keys and values one after the
other. The metadata header's size counts the uint16 count, as OpenIGTLink's
``MessageBase::GetMetaDataHeaderSize`` does.
"""

from __future__ import annotations

import re
import struct
from collections.abc import Sequence
from dataclasses import dataclass

from .crc64 import crc64

HEADER = struct.Struct(">H12s20sIIQQ")
HEADER_SIZE = HEADER.size  # 58
EXTENDED_HEADER = struct.Struct(">HHII")
EXTENDED_HEADER_SIZE = EXTENDED_HEADER.size  # 12
_META_ENTRY = struct.Struct(">HHI")
_COUNT = struct.Struct(">H")
TYPE_SIZE, DEVICE_SIZE = 12, 20
#: IANA MIBenum of the character sets OpenIGTLink strings declare.
US_ASCII, UTF_8 = 3, 106
#: Header versions this codec speaks.
VERSIONS = (1, 2)
#: Every message type the protocol defines is upper-case letters, digits and ``_``.
_TYPE = re.compile(rb"[A-Z0-9_]{1,12}")
_NS_PER_S = 1_000_000_000

Metadata = Sequence[tuple[str, str]]


class CodecError(ValueError):
    """Bytes that are not an OpenIGTLink message (or a value no message can carry)."""


@dataclass(frozen=True)
class Header:
    """A parsed header. ``fraction`` is in units of 2⁻³² s."""

    version: int
    type_name: str
    device: str
    seconds: int
    fraction: int
    body_size: int
    crc: int

    @property
    def t_ns(self) -> int:
        """The timestamp in ns since the Unix epoch (OpenIGTLink's own conversion)."""
        return self.seconds * _NS_PER_S + nanoseconds_of(self.fraction)


@dataclass(frozen=True)
class Body:
    """A body split into its parts (version 1: all content, no metadata)."""

    content: bytes
    metadata: dict[str, str]
    message_id: int = 0


def fraction_of(nanoseconds: int) -> int:
    """The 32-bit fraction of a second for ``nanoseconds`` (0 ≤ ns < 10⁹).

    The same greedy binary expansion as OpenIGTLink's ``igtl_nanosec_to_frac``, bit
    for bit, so that a C++ or pyigtl receiver converts it back to the same ns.
    """
    base, mask, fraction = _NS_PER_S, 0x80000000, 0
    while mask:
        base = (base + 1) >> 1
        if nanoseconds >= base:
            fraction |= mask
            nanoseconds -= base
        mask >>= 1
    return fraction


def nanoseconds_of(fraction: int) -> int:
    """The ns of a 32-bit fraction of a second (``igtl_frac_to_nanosec``)."""
    base, mask, nanoseconds = _NS_PER_S, 0x80000000, 0
    while mask:
        base = (base + 1) >> 1
        if fraction & mask:
            nanoseconds += base
        mask >>= 1
    return nanoseconds


def _text(value: str) -> tuple[bytes, int]:
    """``value`` in US-ASCII if it can be, else UTF-8, with its MIBenum."""
    try:
        return value.encode("ascii"), US_ASCII
    except UnicodeEncodeError:
        return value.encode("utf-8"), UTF_8


def _name(value: str, size: int, what: str) -> bytes:
    encoded = value.encode("ascii", "strict") if value.isascii() else b""
    if not encoded or len(encoded) > size:
        raise CodecError(f"{what} {value!r} must be 1 to {size} ASCII characters")
    return encoded


def pack_metadata(metadata: Metadata) -> tuple[bytes, bytes]:
    """(metadata header, metadata body) of ``metadata``, in its order."""
    entries: list[bytes] = [_COUNT.pack(len(metadata))]
    values: list[bytes] = []
    for key, value in metadata:
        key_bytes = key.encode("utf-8")
        value_bytes, encoding = _text(value)
        entries.append(_META_ENTRY.pack(len(key_bytes), encoding, len(value_bytes)))
        values += (key_bytes, value_bytes)
    return b"".join(entries), b"".join(values)


def pack_message(
    type_name: str,
    device: str,
    t_ns: int,
    content: bytes,
    *,
    version: int = 1,
    metadata: Metadata = (),
    message_id: int = 0,
) -> bytes:
    """One whole message: header and body, CRC computed.

    Args:
        type_name: e.g. ``"TRANSFORM"`` (at most 12 ASCII characters).
        device: the device name (at most 20 ASCII characters).
        t_ns: the timestamp, ns since the Unix epoch (≥ 0).
        content: the message content (``content.py``).
        version: header version 1 or 2; metadata is carried by version 2 only.
        metadata: (key, value) pairs for version 2.
        message_id: version 2's message id.
    """
    if version == 1:
        body = content
    elif version == 2:
        meta_header, meta_body = pack_metadata(metadata)
        extended = EXTENDED_HEADER.pack(
            EXTENDED_HEADER_SIZE, len(meta_header), len(meta_body), message_id
        )
        body = b"".join((extended, content, meta_header, meta_body))
    else:
        raise CodecError(f"header version {version} is not one of {VERSIONS}")
    if t_ns < 0:
        raise CodecError(f"timestamp {t_ns} ns is before 1970")
    seconds, nanoseconds = divmod(t_ns, _NS_PER_S)
    header = HEADER.pack(
        version,
        _name(type_name, TYPE_SIZE, "type"),
        _name(device, DEVICE_SIZE, "device name"),
        seconds & 0xFFFFFFFF,
        fraction_of(nanoseconds),
        len(body),
        crc64(body),
    )
    return header + body


def _field(raw: bytes, what: str) -> bytes:
    """The text of a NUL-padded field; nothing but NULs may follow the first NUL."""
    text, _, padding = raw.partition(b"\0")
    if padding.strip(b"\0"):
        raise CodecError(f"{what} has bytes after its terminating NUL")
    return text


def parse_header(data: bytes | bytearray | memoryview, max_body: int | None = None) -> Header:
    """The header in the first 58 bytes of ``data``.

    Raises:
        CodecError: an unknown version, a type that is not upper-case letters, digits
            and ``_``, a device name that is not printable ASCII, or (with
            ``max_body``) a body larger than that: what a stream of garbage looks like.
    """
    if len(data) < HEADER_SIZE:
        raise CodecError(f"a header is {HEADER_SIZE} bytes, got {len(data)}")
    version, raw_type, raw_device, seconds, fraction, body_size, crc = HEADER.unpack_from(data)
    if version not in VERSIONS:
        raise CodecError(f"header version {version} is not one of {VERSIONS}")
    type_bytes = _field(raw_type, "type")
    if not _TYPE.fullmatch(type_bytes):
        raise CodecError(f"type {raw_type!r} is not an OpenIGTLink type name")
    device_bytes = _field(raw_device, "device name")
    if not all(0x20 <= b < 0x7F for b in device_bytes):
        raise CodecError(f"device name {raw_device!r} is not printable ASCII")
    if version == 2 and body_size < EXTENDED_HEADER_SIZE:
        raise CodecError(f"a version 2 body of {body_size} bytes has no extended header")
    if max_body is not None and body_size > max_body:
        raise CodecError(f"body of {body_size} bytes is over the {max_body}-byte limit")
    return Header(
        version, type_bytes.decode(), device_bytes.decode(), seconds, fraction, body_size, crc
    )


def split_body(header: Header, body: bytes) -> Body:
    """The content and metadata of a body whose CRC was checked.

    Raises:
        CodecError: the extended header's sizes do not fit the body.
    """
    if header.version == 1:
        return Body(bytes(body), {})
    ext_size, meta_header_size, meta_size, message_id = EXTENDED_HEADER.unpack_from(body)
    meta_start = len(body) - meta_header_size - meta_size
    if ext_size < EXTENDED_HEADER_SIZE or meta_start < ext_size:
        raise CodecError("the extended header's sizes do not fit the body")
    metadata: dict[str, str] = {}
    if meta_header_size:
        (count,) = _COUNT.unpack_from(body, meta_start)
        if _COUNT.size + count * _META_ENTRY.size > meta_header_size:
            raise CodecError(f"{count} metadata entries do not fit their header")
        at = meta_start + meta_header_size
        for i in range(count):
            key_size, encoding, value_size = _META_ENTRY.unpack_from(
                body, meta_start + _COUNT.size + i * _META_ENTRY.size
            )
            key, value = body[at : at + key_size], body[at + key_size : at + key_size + value_size]
            at += key_size + value_size
            if at > len(body):
                raise CodecError("metadata runs past the end of the body")
            metadata[key.decode("utf-8", "replace")] = value.decode(
                "ascii" if encoding == US_ASCII else "utf-8", "replace"
            )
    return Body(bytes(body[ext_size:meta_start]), metadata, message_id)
