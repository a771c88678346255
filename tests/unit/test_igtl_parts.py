"""The bridge's pure parts: decimation, the client queue, inbound checks, alerts, naming,
translation. No sockets, no sleeps: clocks are passed in."""

from __future__ import annotations

import itertools
import json
import random

import pytest

from kf_clients.igtl import content
from kf_clients.igtl.alerts import AlertBoard
from kf_clients.igtl.codec import pack_message, parse_header, split_body
from kf_clients.igtl.decimate import Decimator
from kf_clients.igtl.inbound import GarbageError, InboundParser
from kf_clients.igtl.messages import Outgoing
from kf_clients.igtl.naming import DeviceNames, frame_name
from kf_clients.igtl.queue import SendQueue
from kf_clients.igtl.server import alert_stream
from kf_clients.igtl.streams import StreamGate
from kf_clients.igtl.translate import Translator
from kf_service.wire import Alert, FilteredFiducial, FilteredFrame, KeyExpressionError, Pose

MS = 1_000_000


def test_without_a_rate_every_frame_goes() -> None:
    decimator: Decimator[str, int] = Decimator(None)
    assert [decimator.offer("a", k, k * 5 * MS) for k in range(10)] == list(range(10))
    assert decimator.next_due_ns() is None


@pytest.mark.parametrize("rate_hz", [60.0, 50.0, 30.0])
def test_decimation_sends_rate_frames_a_second_always_the_newest(rate_hz: float) -> None:
    decimator: Decimator[str, int] = Decimator(rate_hz)
    sent: list[tuple[int, int]] = []  # (frame, when)
    for k in range(1000):  # 5 s at 200 fps
        now = k * 5 * MS
        # the loop wakes at the due time of a held frame before the next arrival
        due = decimator.next_due_ns()
        if due is not None and due < now:
            sent += [(f, due) for f in decimator.due(due)]
        if decimator.offer("a", k, now) is not None:
            sent.append((k, now))
    frames = [f for f, _ in sent]
    assert abs(len(sent) - 5 * rate_hz) <= 1  # the rate, not every nth frame
    assert frames == sorted(frames) and len(set(frames)) == len(frames)
    for f, when in sent:
        assert when - f * 5 * MS < 5 * MS  # the newest frame when it went
    gaps = [b - a for (_, a), (_, b) in itertools.pairwise(sent)]
    assert min(gaps) >= 1e9 / rate_hz - 5 * MS  # never a burst
    assert decimator.next_due_ns() is not None  # the last frame waits for its turn
    assert decimator.skipped == 1000 - len(sent) - 1


def test_decimation_after_a_pause_neither_bursts_nor_loses_the_last_frame() -> None:
    decimator: Decimator[str, int] = Decimator(10.0)  # 100 ms
    assert decimator.offer("a", 0, 0) == 0
    assert decimator.offer("a", 1, 10 * MS) is None  # held
    assert decimator.next_due_ns() == 100 * MS
    assert decimator.due(99 * MS) == []
    assert decimator.due(100 * MS) == [1]  # the stream stopped: the newest still goes
    assert decimator.offer("a", 2, 5000 * MS) == 2  # after a pause: at once
    assert decimator.offer("a", 3, 5010 * MS) is None  # and then at the rate again
    assert decimator.offer("b", 0, 5010 * MS) == 0  # streams are independent


def _msg(device: str, coalesce: bool = True) -> Outgoing:
    return Outgoing("STATUS", device, 1, b"", coalesce=coalesce)


def test_the_queue_keeps_the_newest_state_per_device_and_every_event_up_to_its_bound() -> None:
    queue = SendQueue(max_events=3)
    first, newer, other = _msg("A"), _msg("A"), _msg("B")
    events = [_msg("KfAlert", coalesce=False) for _ in range(5)]
    for m in (first, other, events[0], newer, *events[1:]):
        queue.put(m)
    assert queue.take() == [*events[2:], other, newer]
    assert (queue.replaced, queue.events_dropped) == (1, 2)
    assert len(queue) == 0 and queue.take() == []


def _v2_status(device: str = "Hello") -> bytes:
    return pack_message("STATUS", device, 5, content.status(content.Status(1, 0, "OK", "")),
                        version=2)  # fmt: skip


def test_the_inbound_parser_reads_messages_in_any_split_and_learns_version_2() -> None:
    stream = (
        pack_message("STRING", "Hi", 5, content.string("x"))
        + pack_message("GET_STATUS", "Dev", 5, b"")  # an empty body
        + _v2_status()
    )
    parser = InboundParser()
    headers = []
    for i in range(0, len(stream), 7):
        headers += parser.feed(stream[i : i + 7])
    assert [(h.type_name, h.version) for h in headers] == [
        ("STRING", 1), ("GET_STATUS", 1), ("STATUS", 2),
    ]  # fmt: skip
    assert [h.type_name for h in InboundParser().feed(stream)] == ["STRING", "GET_STATUS", "STATUS"]


@pytest.mark.parametrize(
    ("garbage", "reason"),
    [
        (bytes(random.Random(3).getrandbits(8) for _ in range(200)), "header"),
        (b"GET / HTTP/1.1\r\nHost: localhost\r\n\r\n" + b"\0" * 30, "header"),
        (_v2_status()[:-1] + b"x", "crc"),
        (pack_message("IMAGE", "Big", 5, b"\0" * 70_000), "too_large"),
    ],
    ids=["random", "http", "crc", "too-large"],
)
def test_garbage_is_named(garbage: bytes, reason: str) -> None:
    with pytest.raises(GarbageError) as caught:
        InboundParser(max_body=65_536).feed(garbage)
    assert caught.value.reason == reason


def test_a_large_message_is_checked_as_it_comes_and_ignored() -> None:
    image = pack_message("IMAGE", "CT", 5, bytes(range(256)) * 4000)  # 1 MB a user pushes
    parser = InboundParser()
    headers = []
    for i in range(0, len(image), 60_000):
        headers += parser.feed(image[i : i + 60_000])
    assert [(h.type_name, h.body_size) for h in headers] == [("IMAGE", 1_024_000)]
    corrupt = bytearray(image)
    corrupt[-1] ^= 1
    with pytest.raises(GarbageError, match="CRC"):
        InboundParser().feed(bytes(corrupt))


def _alert(kind: str, active: bool, fiducial: int | None = None, repeat: bool = False,
           severity: str = "warning") -> Alert:  # fmt: skip
    return Alert(7, 100, kind, active, fiducial, severity, 0.5, f"{kind} happened",  # type: ignore[arg-type]
                 repeat=repeat)  # fmt: skip


def test_the_status_is_the_arrays_condition_worst_first() -> None:
    board = AlertBoard(expiry_s=3.5)
    assert board.status("t", "a") == content.Status(1, 0, "OK", "no active alert")
    board.apply("t", "a", _alert("occluded", True, 1), now_s=0.0)
    assert board.status("t", "a")[:3] == (2, 1, "occluded")
    assert board.occluded("t", "a") == {1}
    board.apply("t", "a", _alert("stale", True, severity="critical"), now_s=0.1)
    status = board.status("t", "a")
    assert status[:3] == (7, 2, "stale")
    assert status.message == "stale: stale happened; occluded fiducial 1: occluded happened"
    board.apply("t", "a", _alert("stale", False), now_s=0.2)
    assert board.status("t", "a")[:3] == (2, 1, "occluded")
    # repeated, it stays; not repeated for expiry_s, it was cleared unseen
    board.apply("t", "a", _alert("occluded", True, 1, repeat=True), now_s=3.0)
    assert board.expire(now_s=6.0) == []
    assert board.expire(now_s=6.6) == [("t", "a")]
    assert board.status("t", "a").code == 1 and board.occluded("t", "a") == set()


@pytest.mark.parametrize(
    ("array", "name"),
    [
        ("array0", "Array0"),
        ("femur", "Femur"),
        ("left-femur_2", "Leftfemur2"),
        ("ToolToRef", "TooltoRef"),
        ("", "Array"),
        ("élan", "Lan"),
    ],
)
def test_frame_names_follow_plus(array: str, name: str) -> None:
    assert frame_name(array) == name
    names = DeviceNames.of(array)
    assert names.transform == f"{name}ToTracker" and len(names.transform) <= 20


def test_long_array_names_stay_apart_within_twenty_characters() -> None:
    a, b = DeviceNames.of("verylongarrayname1"), DeviceNames.of("verylongarrayname2")
    assert a != b and max(len(a.transform), len(a.fiducials)) <= 20
    assert a.transform.startswith("Verylon")


def test_alert_keys_name_their_stream() -> None:
    assert alert_stream("kf", "kf/alerts/cam/tool/3") == ("cam", "tool")
    assert alert_stream("kf", "kf/alerts/cam/tool") == ("cam", "tool")
    for bad in ("kf/alerts/cam", "kf/alerts/cam/tool/3/4", "kf/alerts/*/tool", "x/alerts/a/b"):
        with pytest.raises(KeyExpressionError):
            alert_stream("kf", bad)


def _fid(i: int, status: str, xyz: tuple[float, float, float] | None) -> FilteredFiducial:
    return FilteredFiducial(i, xyz, None, None, status)  # type: ignore[arg-type]


POSE = Pose((0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0), (1.0, 2.0, 3.0), 0.04, [1, 2, 3])


def test_a_frame_becomes_a_transform_and_points_told_apart() -> None:
    translator = Translator()
    translator.board.apply("cam", "tool", _alert("occluded", True, 3), now_s=0.0)
    frame = FilteredFrame(9, 5_000, 6_000, [
        _fid(1, "tracking", (1.0, 2.0, 3.0)), _fid(2, "coasting", (4.0, 5.0, 6.0)),
        _fid(3, "reconstructed", (7.0, 8.0, 9.0)), _fid(4, "reconstructed", (1.5, 2.5, 3.5)),
        _fid(5, "lost", None),
    ], POSE)  # fmt: skip
    transform, points = translator.frame("cam", "tool", frame, arrival_ns=1)
    assert (transform.device, transform.t_ns, transform.v1) == ("ToolToTracker", 5_000, True)
    assert dict(transform.metadata) == {
        "TransformStatus": "OK", "TransformValid": "true", "Seq": "9", "FRE_mm": "0.0400",
        "FiducialsUsed": "1,2,3",
    }  # fmt: skip
    assert content.unpack_transform(transform.content) == (POSE.R, POSE.t)
    got = content.unpack_points(points.content)
    assert [(p.name, p.group, p.rgba[3]) for p in got] == [
        ("F1", "Selected", 255), ("F2 coasting", "Unselected", 255),
        ("F3 occluded", "Unselected", 96), ("F4 reconstructed", "Unselected", 160),
        ("F5 lost", "Unselected", 0),
    ]  # fmt: skip
    assert got[0].rgba[:3] == (0, 200, 0) and {p.rgba[:3] for p in got[1:]} == {(255, 170, 0)}
    # without a pose: MISSING at the last valid matrix, for version 2 clients only
    frame = FilteredFrame(10, 10_000, 11_000, [_fid(1, "coasting", (1.0, 2.0, 3.0)),
                                               _fid(5, "lost", None)], None)  # fmt: skip
    transform, points = translator.frame("cam", "tool", frame, arrival_ns=2)
    assert dict(transform.metadata)["TransformStatus"] == "MISSING" and not transform.v1
    assert not transform.for_version(1) and transform.for_version(2)
    assert content.unpack_transform(transform.content) == (POSE.R, POSE.t)
    v2 = split_body(parse_header(transform.packed(2)), transform.packed(2)[58:])
    assert v2.metadata["TransformStatus"] == "MISSING"
    assert Translator(valid_only=True).frame("cam", "tool", frame, 2)[0].type_name == "POINT"


def test_a_lost_fiducial_is_hidden_where_it_was_last_seen() -> None:
    translator = Translator()
    seen = FilteredFrame(1, 1, 1, [_fid(1, "tracking", (4.0, 5.0, 6.0))])
    translator.frame("cam", "tool", seen, 0)
    *_, points = translator.frame("cam", "tool", FilteredFrame(2, 2, 2, [_fid(1, "lost", None)]), 0)
    [point] = content.unpack_points(points.content)
    assert point.xyz == (4.0, 5.0, 6.0) and point.rgba[3] == 0


def test_an_alert_becomes_its_json_and_the_arrays_status() -> None:
    translator = Translator()
    string, status = translator.alert("cam", "tool", _alert("occluded", True, 3), 1, now_s=0.0)
    assert (string.device, string.coalesce, status.device) == ("KfAlert", False, "ToolStatus")
    text = content.unpack_string(string.content)  # the alert's own JSON, its stream first
    assert text.startswith('{"tracker":"cam","array":"tool","seq":7,')
    assert json.loads(text)["kind"] == "occluded" and json.loads(text)["fiducial"] == 3
    assert content.unpack_status(status.content)[:3] == (2, 1, "occluded")


def test_streams_are_bridged_by_tracker_and_never_under_anothers_names() -> None:
    gate = StreamGate(frozenset({"cam0", "cam1"}))
    assert gate.admits(("cam0", "femur")) and gate.admits(("cam0", "femur"))
    assert not gate.admits(("cam2", "tibia"))  # a tracker not chosen
    assert not gate.admits(("cam1", "femur"))  # FemurToTracker is cam0's already
    assert not gate.admits(("cam1", "Femur"))  # the same names, written otherwise
    assert gate.admits(("cam1", "tibia"))
    assert gate.served(("cam0", "femur")) and not gate.served(("cam1", "femur"))
    assert StreamGate().admits(("any", "thing"))
