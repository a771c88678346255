"""CRC-64 as OpenIGTLink computes it over a message body.

The polynomial is ECMA-182's, ``0x42F0E1EBA9EA3693``, processed most significant bit
first, with an initial value of 0 and no final xor (``crc64`` in OpenIGTLink's
``igtl_util.c``; catalogued as CRC-64/ECMA-182, check value ``0x6C40DF5F0B497347`` for
``b"123456789"``). The header's CRC field holds it; 3D Slicer refuses a message whose
body does not match.

``crc64`` is anycrc's compiled CRC (carry-less multiplication): 0.6 µs for a
four-fiducial POINT on this machine, against 75-150 µs for the table-driven definition
below, which would have been most of the bridge's time per frame. ``crc64_reference``
is that definition, one table lookup per byte, kept as the readable statement of what
is computed; a unit test holds the two equal.
"""

from __future__ import annotations

import anycrc

POLYNOMIAL = 0x42F0E1EBA9EA3693
_MASK = (1 << 64) - 1
_MODEL = anycrc.Model("CRC64-ECMA-182")


def crc64(data: bytes | bytearray | memoryview, crc: int = 0) -> int:
    """The CRC-64 of ``data``, continuing from ``crc`` (0 to start).

    ``crc64(a + b) == crc64(b, crc64(a))``, so a body may be checked in pieces.
    """
    value: int = _MODEL.calc(data, crc)
    return value


def _table() -> tuple[int, ...]:
    """The CRC of each byte value shifted in at the top: one lookup per byte."""
    table = []
    for byte in range(256):
        crc = byte << 56
        for _ in range(8):
            crc = ((crc << 1) ^ POLYNOMIAL) & _MASK if crc >> 63 else (crc << 1) & _MASK
        table.append(crc)
    return tuple(table)


_TABLE = _table()


def crc64_reference(data: bytes | bytearray | memoryview, crc: int = 0) -> int:
    """``crc64`` by its definition, a byte at a time (about 0.1 µs a byte)."""
    table, mask = _TABLE, _MASK
    for byte in data:
        crc = table[byte ^ (crc >> 56)] ^ ((crc << 8) & mask)
    return crc
