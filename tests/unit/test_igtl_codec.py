"""The OpenIGTLink codec against known values and against pyigtl, a codec nobody here wrote.

pyigtl's packing is the one 3D Slicer is known to accept (its CRC included), so a
message of ours byte-for-byte equal to pyigtl's is one Slicer accepts; the CRC is
also checked against the catalogue's check value and crcmod (pyigtl's CRC library).
"""

from __future__ import annotations

import random
import struct

import numpy as np
import pyigtl
import pytest
from pyigtl import messages as pyigtl_messages

from kf_clients.igtl import codec, content
from kf_clients.igtl.codec import CodecError, pack_message, parse_header, split_body
from kf_clients.igtl.content import Point, Status
from kf_clients.igtl.crc64 import crc64, crc64_reference

#: 1.7e9 s and a half: exact in a float, so pyigtl's float timestamp loses nothing.
T_NS = 1_700_000_000_500_000_000
#: A rotation about (1, 2, 3) by 0.7 rad: no symmetry that would hide a transposition.
_AXIS = np.array([1.0, 2.0, 3.0]) / np.sqrt(14.0)
_K = np.array([[0, -_AXIS[2], _AXIS[1]], [_AXIS[2], 0, -_AXIS[0]], [-_AXIS[1], _AXIS[0], 0]])
ROTATION = np.eye(3) + np.sin(0.7) * _K + (1 - np.cos(0.7)) * _K @ _K
TRANSLATION = (-27.5, 35.25, 1230.125)


def test_crc64_is_ecma_182_as_catalogued_as_crcmod_and_as_its_definition() -> None:
    assert crc64(b"123456789") == 0x6C40DF5F0B497347  # CRC-64/ECMA-182's check value
    assert crc64(b"") == 0
    rng = random.Random(7)
    for size in (1, 7, 58, 1000):
        data = bytes(rng.getrandbits(8) for _ in range(size))
        assert crc64(data) == pyigtl_messages.CRC64(data) == crc64_reference(data), size
        assert crc64(data[size // 2 :], crc64(data[: size // 2])) == crc64(data)
        assert crc64_reference(data[size // 2 :], crc64_reference(data[: size // 2])) == crc64(data)
    assert crc64_reference(b"123456789") == 0x6C40DF5F0B497347


@pytest.mark.parametrize("ns", [0, 1, 5_000, 123_456_789, 500_000_000, 999_999_999])
def test_the_timestamp_fraction_is_openigtlinks_bit_for_bit(ns: int) -> None:
    fraction = codec.fraction_of(ns)
    assert fraction == pyigtl_messages._igtl_nanosec_to_frac(ns)
    assert codec.nanoseconds_of(fraction) == pyigtl_messages._igtl_frac_to_nanosec(fraction)
    assert abs(codec.nanoseconds_of(fraction) - ns) <= 1  # 2⁻³² s is 0.23 ns


def test_a_header_laid_out_by_hand() -> None:
    body = content.string("hi")
    message = pack_message("STRING", "Dev", 1_500_000_000, body)
    expected = (
        b"\x00\x01"  # header version 1
        + b"STRING" + b"\0" * 6  # type, char[12]
        + b"Dev" + b"\0" * 17  # device name, char[20]
        + b"\x00\x00\x00\x01"  # 1 s
        + b"\x80\x00\x00\x00"  # + 0.5 s = 2^31 / 2^32
        + (6).to_bytes(8, "big")  # body size
        + pyigtl_messages.CRC64(body).to_bytes(8, "big")
        + b"\x00\x03\x00\x02hi"  # US-ASCII, 2 bytes, "hi"
    )  # fmt: skip
    assert message == expected
    header = parse_header(message)
    assert (header.version, header.type_name, header.device) == (1, "STRING", "Dev")
    assert (header.t_ns, header.body_size) == (1_500_000_000, 6)


def _pyigtl_transform(version: int, metadata: dict[str, str]) -> bytes:
    matrix = np.eye(4)
    matrix[:3, :3], matrix[:3, 3] = ROTATION, TRANSLATION
    msg = pyigtl.TransformMessage(matrix, timestamp=T_NS / 1e9, device_name="ToolToTracker")
    msg.header_version, msg.metadata = version, metadata
    packed: bytes = msg.pack()
    return packed


@pytest.mark.parametrize("version", [1, 2])
def test_a_transform_is_byte_for_byte_pyigtls(version: int) -> None:
    metadata = {"TransformStatus": "OK", "FRE_mm": "0.0412"} if version == 2 else {}
    ours = pack_message(
        "TRANSFORM", "ToolToTracker", T_NS,
        content.transform(ROTATION.reshape(-1).tolist(), TRANSLATION),
        version=version, metadata=list(metadata.items()),
    )  # fmt: skip
    assert ours == _pyigtl_transform(version, metadata)


def test_pyigtl_decodes_our_transform_as_the_pose_column_major() -> None:
    data = pack_message("TRANSFORM", "ToolToTracker", T_NS,
                        content.transform(ROTATION.reshape(-1).tolist(), TRANSLATION))  # fmt: skip
    header = pyigtl_messages.MessageBase.parse_header(data[:58])
    decoded = pyigtl.TransformMessage()
    decoded.unpack(header, data[58:])
    np.testing.assert_array_equal(decoded.matrix[:3, :3], ROTATION.astype(np.float32))
    np.testing.assert_array_equal(decoded.matrix[:3, 3], np.float32(TRANSLATION))
    # the content is column by column: the second float is R21, not R12
    (first, second) = struct.unpack_from(">2f", data, 58)
    assert (first, second) == (np.float32(ROTATION[0, 0]), np.float32(ROTATION[1, 0]))
    rotation, translation = content.unpack_transform(data[58:])
    np.testing.assert_allclose(np.reshape(rotation, (3, 3)), ROTATION, atol=1e-7)
    assert translation == tuple(np.float32(TRANSLATION).tolist())


@pytest.mark.parametrize("version", [1, 2])
def test_points_and_strings_are_byte_for_byte_pyigtls(version: int) -> None:
    entries = [
        Point("F1", "Selected", (0, 200, 0, 255), (-180.5, 180.25, 1230.0), 2.0, "own"),
        Point("F2 reconstructed", "Unselected", (255, 170, 0, 160), (170.0, -150.0, 1229.5)),
    ]
    ours = pack_message("POINT", "ToolFiducials", T_NS, content.points(entries), version=version)
    msg = pyigtl.PointMessage(
        positions=[p.xyz for p in entries], names=[p.name for p in entries],
        rgba_colors=[p.rgba for p in entries], diameters=[p.diameter for p in entries],
        groups=[p.group for p in entries], owners=[p.owner for p in entries],
        timestamp=T_NS / 1e9, device_name="ToolFiducials",
    )  # fmt: skip
    msg.header_version = version
    assert ours == msg.pack()
    assert content.unpack_points(content.points(entries)) == entries

    text = '{"kind":"occluded","active":true}'
    ours = pack_message("STRING", "KfAlert", T_NS, content.string(text), version=version)
    msg = pyigtl.StringMessage(text, timestamp=T_NS / 1e9, device_name="KfAlert")
    msg.header_version = version
    assert ours == msg.pack()
    assert content.unpack_string(content.string("shifted by 0.5 µm")) == "shifted by 0.5 µm"


def test_a_status_laid_out_by_hand() -> None:
    data = content.status(Status(7, 2, "stale", "no frame"))
    assert data == (
        b"\x00\x07" + (2).to_bytes(8, "big", signed=True) + b"stale" + b"\0" * 15 + b"no frame\0"
    )
    assert content.unpack_status(data) == Status(7, 2, "stale", "no frame")


def test_version_2_metadata_round_trips_and_pyigtl_reads_it() -> None:
    metadata = [("TransformStatus", "MISSING"), ("Seq", "42"), ("Note", "σ in mm")]
    data = pack_message("POINT", "ToolFiducials", T_NS, b"", version=2, metadata=metadata)
    header = parse_header(data)
    body = split_body(header, data[58:])
    assert body.metadata == dict(metadata) and body.content == b""
    assert crc64(data[58:]) == header.crc
    theirs = pyigtl.PointMessage()
    theirs.unpack(pyigtl_messages.MessageBase.parse_header(data[:58]), data[58:])
    assert theirs.metadata["TransformStatus"] == "MISSING" and theirs.metadata["Seq"] == "42"


@pytest.mark.parametrize(
    ("patch", "why"),
    [
        ((0, b"\x00\x00"), "version"),
        ((0, b"\x00\x03"), "version"),
        ((2, b"transform\0\0\0"), "type"),
        ((14, b"Tool\x07"), "device"),
        ((14, b"Tool\0x"), "NUL"),
    ],
)
def test_a_header_that_is_not_openigtlink_is_refused(patch: tuple[int, bytes], why: str) -> None:
    data = bytearray(pack_message("TRANSFORM", "ToolToTracker", T_NS, b"\0" * 48))
    at, replacement = patch
    data[at : at + len(replacement)] = replacement
    with pytest.raises(CodecError, match=why):
        parse_header(bytes(data))


def test_what_no_message_can_carry_is_refused() -> None:
    with pytest.raises(CodecError, match="device name"):
        pack_message("STATUS", "x" * 21, T_NS, b"")
    with pytest.raises(CodecError, match="before 1970"):
        pack_message("STATUS", "Dev", -1, b"")
    with pytest.raises(CodecError, match="at most 65535"):
        content.string("x" * 70_000)
    with pytest.raises(CodecError, match="body"):
        parse_header(pack_message("STATUS", "Dev", T_NS, b"\0" * 40), max_body=10)
