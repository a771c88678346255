"""Key expressions and codecs of the contract."""

from __future__ import annotations

import msgspec
import pytest

from kf_service.wire import (
    FILTERED_DECODER,
    RAW_DECODER,
    FilteredFiducial,
    FilteredFrame,
    KeyExpressionError,
    OwnEstimate,
    alert_key,
    encode,
    parse_stream_key,
    stream_key,
)


def test_stream_keys_round_trip() -> None:
    key = stream_key("kf", "raw", "cam0", "femur")
    assert key == "kf/raw/cam0/femur"
    assert parse_stream_key("kf", "raw", key) == ("cam0", "femur")
    assert parse_stream_key("site/or3", "raw", "site/or3/raw/c/a") == ("c", "a")


@pytest.mark.parametrize(
    "key",
    [
        "kf/raw/cam0", "kf/raw/a/b/c", "kf/raw//b", "kf/filtered/a/b",
        # wildcards reach a kf/raw/** subscriber, and would fan out to every array
        "kf/raw/*/femur", "kf/raw/cam0/*", "kf/raw/**/femur", "kf/raw/cam0/fe$*",
    ],
)  # fmt: skip
def test_keys_of_another_shape_are_refused(key: str) -> None:
    with pytest.raises(KeyExpressionError):
        parse_stream_key("kf", "raw", key)


def test_alert_keys() -> None:
    assert alert_key("kf", "c", "a", None) == "kf/alerts/c/a"
    assert alert_key("kf", "c", "a", 3) == "kf/alerts/c/a/3"


def test_unknown_fields_are_ignored_and_v_defaults_to_1() -> None:
    frame = RAW_DECODER.decode(
        b'{"seq": 1, "t_ns": 2, "fiducials": [{"id": 1, "xyz": [1, 2, 3], "extra": 0}],'
        b' "from_the_future": true}'
    )
    assert frame.v == 1 and frame.fiducials[0].xyz == (1.0, 2.0, 3.0)


@pytest.mark.parametrize(
    "payload",
    [
        b"[]",
        b'{"seq": 1}',
        b'{"seq": 1, "t_ns": 2, "fiducials": [{"id": 1, "xyz": [1, 2]}]}',
        b'{"seq": 1.5, "t_ns": 2, "fiducials": []}',
        b'{"seq": 1, "t_ns": 2, "fiducials": [{"id": true}]}',
    ],
)
def test_wrong_shapes_do_not_decode(payload: bytes) -> None:
    with pytest.raises(msgspec.DecodeError):
        RAW_DECODER.decode(payload)


def test_filtered_frames_carry_the_own_estimates_beside_the_fused_ones() -> None:
    fused = FilteredFiducial(1, (1.0, 2.0, 3.0), (0.0, 0.0, 0.0), (0.01, 0.01, 0.02), "tracking")
    frame = FilteredFrame(
        seq=5, t_ns=10, t_pub_ns=11, fiducials=[fused],
        own=[OwnEstimate(1, (1.004, 2.0, 2.99), (0.02, 0.02, 0.03))],
    )  # fmt: skip
    decoded = FILTERED_DECODER.decode(encode(frame))
    assert decoded == frame and decoded.own is not None
    assert decoded.own[0].xyz == (1.004, 2.0, 2.99)
    # A payload without the field (an older service, or no fusion) decodes to None.
    older = b'{"seq": 5, "t_ns": 10, "t_pub_ns": 11, "fiducials": [], "pose": null, "v": 1}'
    assert FILTERED_DECODER.decode(older).own is None
