"""The contents of the four message types the bridge sends, and their decoders.

Layouts from OpenIGTLink's ``Documents/Protocol`` pages (big-endian throughout):

- TRANSFORM: 12 float32, the upper 3×4 of the 4×4 matrix **column by column**: R11,
  R21, R31, R12, R22, R32, R13, R23, R33, then TX, TY, TZ in mm (as
  ``igtl_transform.c`` and pyigtl write it).
- POINT: per point 136 bytes: name char[64], group char[32], RGBA uint8[4], XYZ
  float32[3] in mm, diameter float32 in mm, owner char[20].
- STRING: encoding uint16 (MIBenum), length uint16, the bytes (at most 65,535).
- STATUS: code uint16, sub-code int64, error name char[20], then the status message
  ending with a NUL (``igtlStatusMessage.cxx`` counts the NUL in the body).
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from typing import NamedTuple

from .codec import US_ASCII, UTF_8, CodecError

_TRANSFORM = struct.Struct(">12f")
_POINT = struct.Struct(">64s32s4B3ff20s")
_STRING = struct.Struct(">HH")
_STATUS = struct.Struct(">Hq20s")
TRANSFORM_SIZE = _TRANSFORM.size  # 48
POINT_SIZE = _POINT.size  # 136
MAX_STRING_BYTES = 0xFFFF

Vector3 = tuple[float, float, float]
RowMajor3x3 = Sequence[float]


class Point(NamedTuple):
    """One POINT entry. ``rgba`` 0-255 each; ``xyz`` and ``diameter`` in mm."""

    name: str
    group: str
    rgba: tuple[int, int, int, int]
    xyz: Vector3
    diameter: float = 0.0
    owner: str = ""


class Status(NamedTuple):
    """A STATUS content: OpenIGTLink's status ``code`` (1 is OK), a device-specific
    ``subcode``, a short ``error_name`` (≤ 20 bytes) and a free ``message``."""

    code: int
    subcode: int
    error_name: str
    message: str


def transform(rotation: RowMajor3x3, translation: Sequence[float]) -> bytes:
    """TRANSFORM content of ``p' = R·p + t``: ``rotation`` row-major (9), ``translation``
    (3) in mm; written column by column as the protocol orders it."""
    if len(rotation) != 9 or len(translation) != 3:
        raise CodecError("a transform is a 3x3 rotation (9 numbers) and a translation (3)")
    r = rotation
    return _TRANSFORM.pack(
        r[0], r[3], r[6], r[1], r[4], r[7], r[2], r[5], r[8], *translation
    )  # fmt: skip


def unpack_transform(content: bytes) -> tuple[tuple[float, ...], Vector3]:
    """(rotation row-major (9), translation (3) mm) of a TRANSFORM content."""
    if len(content) < TRANSFORM_SIZE:
        raise CodecError(f"a TRANSFORM content is {TRANSFORM_SIZE} bytes, got {len(content)}")
    v = _TRANSFORM.unpack_from(content)
    return (v[0], v[3], v[6], v[1], v[4], v[7], v[2], v[5], v[8]), (v[9], v[10], v[11])


def points(entries: Sequence[Point]) -> bytes:
    """POINT content of ``entries`` (names longer than their field are cut)."""
    return b"".join(
        _POINT.pack(
            p.name.encode("utf-8")[:64], p.group.encode("utf-8")[:32], *p.rgba, *p.xyz,
            p.diameter, p.owner.encode("utf-8")[:20],
        )
        for p in entries
    )  # fmt: skip


def _cstr(raw: bytes) -> str:
    return raw.split(b"\0", 1)[0].decode("utf-8", "replace")


def unpack_points(content: bytes) -> list[Point]:
    """The entries of a POINT content."""
    if len(content) % POINT_SIZE:
        raise CodecError(f"a POINT content is a multiple of {POINT_SIZE} bytes")
    out = []
    for at in range(0, len(content), POINT_SIZE):
        name, group, r, g, b, a, x, y, z, diameter, owner = _POINT.unpack_from(content, at)
        rgba, xyz = (r, g, b, a), (x, y, z)
        out.append(Point(_cstr(name), _cstr(group), rgba, xyz, diameter, _cstr(owner)))
    return out


def string(text: str) -> bytes:
    """STRING content: US-ASCII when it can be, else UTF-8."""
    try:
        data, encoding = text.encode("ascii"), US_ASCII
    except UnicodeEncodeError:
        data, encoding = text.encode("utf-8"), UTF_8
    if len(data) > MAX_STRING_BYTES:
        raise CodecError(f"a STRING holds at most {MAX_STRING_BYTES} bytes, got {len(data)}")
    return _STRING.pack(encoding, len(data)) + data


def unpack_string(content: bytes) -> str:
    """The text of a STRING content."""
    encoding, length = _STRING.unpack_from(content)
    data = content[_STRING.size : _STRING.size + length]
    return data.decode("ascii" if encoding == US_ASCII else "utf-8", "replace")


def status(value: Status) -> bytes:
    """STATUS content (the error name is cut to 20 bytes, the message ends with NUL)."""
    return (
        _STATUS.pack(value.code, value.subcode, value.error_name.encode("utf-8")[:20])
        + value.message.encode("utf-8")
        + b"\0"
    )


def unpack_status(content: bytes) -> Status:
    """The fields of a STATUS content."""
    if len(content) < _STATUS.size:
        raise CodecError(f"a STATUS content is at least {_STATUS.size} bytes")
    code, subcode, name = _STATUS.unpack_from(content)
    return Status(code, subcode, _cstr(name), _cstr(content[_STATUS.size :]))
