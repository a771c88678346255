"""The shedding rule, without a bus: newest wins per stream, streams in turn, exact counts.

``Ingest`` is what Zenoh's callback feeds; ``ArrayPipeline`` is what the worker gives the
frames it takes. Together they are the service's frame path minus the sockets.
"""

from __future__ import annotations

from kf_service.assembly import build_tracker
from kf_service.config import ServiceConfig
from kf_service.ingest import Ingest
from kf_service.pipeline import ArrayPipeline
from kf_service.telemetry import StreamCounts
from kf_service.wire import RAW_DECODER, RawFiducial, RawFrame, RejectReason, encode

PERIOD_NS = 5_000_000
T0_NS = 1_700_000_000_000_000_000


class Clock:
    def __init__(self) -> None:
        self.now_ns = 1_000_000_000

    def __call__(self) -> int:
        return self.now_ns


class Refusals:
    def __init__(self) -> None:
        self.seen: list[tuple[RejectReason, str, str]] = []

    def __call__(self, reason: RejectReason, key: str, detail: str) -> None:
        self.seen.append((reason, key, detail))


def make_ingest(
    clock: Clock, refusals: Refusals, max_streams: int = 8, forget_after_ns: int = 10**9
) -> tuple[Ingest, StreamCounts]:
    unassigned = StreamCounts()
    ingest = Ingest(
        "kf", StreamCounts, unassigned, refusals, max_streams, forget_after_ns, clock
    )
    return ingest, unassigned


def raw(seq: int) -> bytes:
    fiducials = [RawFiducial(1, (0.0, 0.0, 1000.0)), RawFiducial(2, (50.0, 0.0, 1000.0))]
    return encode(RawFrame(seq=seq, t_ns=T0_NS + seq * PERIOD_NS, fiducials=fiducials))


def test_a_burst_filters_only_the_newest_and_the_counts_add_up() -> None:
    clock, refusals = Clock(), Refusals()
    ingest, _ = make_ingest(clock, refusals)
    config = ServiceConfig()
    pipeline = ArrayPipeline(
        "cam", "femur", config, lambda ids: build_tracker(config, "femur", ids)
    )
    key = "kf/raw/cam/femur"
    ingest.offer(key, raw(0))
    first = ingest.take(0.0)
    assert first is not None and first.shed == 0
    assert pipeline.on_frame(RAW_DECODER.decode(first.payload), first.arrival_ns).filtered
    # Five frames arrive before the worker's next turn: only the fifth is filtered.
    for seq in range(1, 6):
        clock.now_ns += 100_000
        ingest.offer(key, raw(seq))
    taken = ingest.take(0.0)
    assert taken is not None and taken.shed == 4
    assert RAW_DECODER.decode(taken.payload).seq == 5
    assert taken.arrival_ns == clock.now_ns
    assert ingest.take(0.0) is None  # nothing else waits
    assert pipeline.on_shed(clock.now_ns, taken.shed)[0].kind == "overload"
    outcome = pipeline.on_frame(RAW_DECODER.decode(taken.payload), taken.arrival_ns, taken.shed)
    assert outcome.filtered is not None and outcome.filtered.seq == 5
    # The shed frames were received: not dropped, and no fiducial was absent.
    assert outcome.dropped == 0
    assert {f.status for f in outcome.filtered.fiducials} == {"tracking"}
    assert not any(a.kind in ("missing", "lost") for a in outcome.alerts)
    counts = taken.inbox.counts
    published = 2  # seq 0 and seq 5
    assert counts.received == 6 == published + counts.rejected + counts.shed
    assert not refusals.seen


def test_a_flooding_stream_sheds_its_own_frames_only() -> None:
    clock, refusals = Clock(), Refusals()
    ingest, _ = make_ingest(clock, refusals)
    taken_order: list[tuple[str, int]] = []
    for turn in range(50):
        for seq in range(100):  # the flood: 100 frames of "loud" per turn
            ingest.offer("kf/raw/cam/loud", raw(turn * 100 + seq))
        ingest.offer("kf/raw/cam/quiet", raw(turn))
        while (taken := ingest.take(0.0)) is not None:
            taken_order.append((taken.inbox.array, RAW_DECODER.decode(taken.payload).seq))
    quiet = [seq for array, seq in taken_order if array == "quiet"]
    loud = [seq for array, seq in taken_order if array == "loud"]
    assert quiet == list(range(50))  # every frame of the quiet array, in order
    assert loud == [turn * 100 + 99 for turn in range(50)]  # the newest of each burst
    counts = {i.array: i.counts for i in ingest.inboxes()}
    assert counts["quiet"].shed == 0 and counts["quiet"].received == 50
    assert counts["loud"].received == 5000 and counts["loud"].shed == 5000 - 50


def test_bad_keys_are_malformed_and_belong_to_no_stream() -> None:
    clock, refusals = Clock(), Refusals()
    ingest, unassigned = make_ingest(clock, refusals)
    for key in ("kf/raw/a", "kf/raw/a/b/c", "kf/raw/*/femur", "kf/raw/cam/" + "x" * 65):
        ingest.offer(key, raw(0))
    ingest.offer("kf/raw/cam/" + "x" * 64, raw(0))  # 64 characters is still a chunk
    assert [reason for reason, _, _ in refusals.seen] == ["malformed"] * 4
    assert unassigned.received == unassigned.rejected == 4
    assert [i.array for i in ingest.inboxes()] == ["x" * 64]


def test_refused_before_copy_counts_against_its_stream() -> None:
    clock, refusals = Clock(), Refusals()
    ingest, unassigned = make_ingest(clock, refusals)
    ingest.offer("kf/raw/cam/femur", raw(0))
    ingest.refuse("kf/raw/cam/femur", "malformed", "payload of 70000 bytes")
    ingest.refuse("kf/raw/cam/tibia", "malformed", "payload of 70000 bytes")
    femur = ingest.inboxes()[0].counts
    assert (femur.received, femur.rejected) == (2, 1)
    assert (unassigned.received, unassigned.rejected) == (1, 1)


def test_a_full_table_makes_room_only_for_silence() -> None:
    clock, refusals = Clock(), Refusals()
    ingest, unassigned = make_ingest(clock, refusals, max_streams=2, forget_after_ns=10**9)
    ingest.offer("kf/raw/cam/a", raw(0))
    clock.now_ns += 10**8
    ingest.offer("kf/raw/cam/b", raw(0))
    clock.now_ns += 10**8
    ingest.offer("kf/raw/cam/c", raw(0))  # a has been silent 0.2 s only
    assert refusals.seen[-1][0] == "invalid" and unassigned.received == 1
    clock.now_ns += 9 * 10**8
    ingest.offer("kf/raw/cam/b", raw(1))  # b is alive; a is now silent 1.1 s
    ingest.offer("kf/raw/cam/c", raw(0))
    assert [i.array for i in ingest.inboxes()] == ["b", "c"]
    evicted = ingest.evictions()
    assert [i.array for i in evicted] == ["a"] and evicted[0].evicted
    assert ingest.evictions() == []
    # a's waiting frame went with it: the worker takes b and c only.
    arrays = []
    while (taken := ingest.take(0.0)) is not None:
        arrays.append(taken.inbox.array)
    assert arrays == ["b", "c"]


def test_a_stream_whose_first_frame_is_refused_holds_no_place() -> None:
    clock, refusals = Clock(), Refusals()
    ingest, _ = make_ingest(clock, refusals, max_streams=1)
    ingest.offer("kf/raw/cam/junk", b"not json")
    taken = ingest.take(0.0)
    assert taken is not None and ingest.discard(taken.inbox)
    ingest.offer("kf/raw/cam/femur", raw(0))  # the place is free again
    assert [i.array for i in ingest.inboxes()] == ["femur"]
    ingest.offer("kf/raw/cam/femur", raw(1))
    femur = ingest.inboxes()[0]
    assert not ingest.discard(femur)  # a frame waits in it: it stays


def test_stopping_to_serve_counts_the_waiting_frames_shed() -> None:
    clock, refusals = Clock(), Refusals()
    ingest, _ = make_ingest(clock, refusals)
    ingest.offer("kf/raw/cam/femur", raw(0))
    ingest.offer("kf/raw/cam/femur", raw(1))  # overtakes seq 0
    [inbox] = ingest.clear()
    counts = inbox.counts
    assert counts.received == 2 == counts.published + counts.rejected + counts.shed
    assert ingest.inboxes() == [] and ingest.take(0.0) is None


def test_nothing_is_taken_after_close() -> None:
    clock, refusals = Clock(), Refusals()
    ingest, _ = make_ingest(clock, refusals)
    ingest.close()
    ingest.offer("kf/raw/cam/femur", raw(0))
    assert ingest.take(0.0) is None and ingest.inboxes() == []


def test_another_shards_streams_are_ignored_and_not_counted() -> None:
    clock, refusals = Clock(), Refusals()
    unassigned = StreamCounts()
    ingest = Ingest(
        "kf", StreamCounts, unassigned, refusals, 8, 10**9, clock,
        owns=lambda _tracker, array: array != "theirs",
    )  # fmt: skip
    for seq in range(3):
        ingest.offer("kf/raw/cam/theirs", raw(seq))
        ingest.offer("kf/raw/cam/mine", raw(seq))
    assert [i.array for i in ingest.inboxes()] == ["mine"]
    assert ingest.inboxes()[0].counts.received == 3
    assert unassigned.received == 0 and not refusals.seen
    ingest.refuse("kf/raw/cam/theirs", "malformed", "too big")  # another shard's: not counted
    assert unassigned.received == 0 and not refusals.seen
    ingest.serving = False  # a standby files nothing at all, and counts nothing
    ingest.offer("kf/raw/cam/mine", raw(3))
    ingest.refuse("kf/raw/cam/mine", "malformed", "too big")
    assert ingest.inboxes()[0].counts.received == 3 and not refusals.seen


def test_a_stream_is_taken_at_most_once_per_interval_and_the_newest_waits() -> None:
    clock, refusals = Clock(), Refusals()
    unassigned = StreamCounts()
    ingest = Ingest("kf", StreamCounts, unassigned, refusals, 8, 10**9, clock,
                    min_interval_ns=1_000_000)  # fmt: skip
    ingest.offer("kf/raw/cam/flood", raw(0))
    first = ingest.take(0.0)
    assert first is not None and first.shed == 0
    for seq in range(1, 50):  # 49 frames within the next 0.49 ms
        clock.now_ns += 10_000
        ingest.offer("kf/raw/cam/flood", raw(seq))
    ingest.offer("kf/raw/cam/quiet", raw(0))
    quiet = ingest.take(0.0)  # the other stream is not held up by the flood's cap
    assert quiet is not None and quiet.inbox.array == "quiet"
    assert ingest.take(0.0) is None  # the flood waits for its interval
    clock.now_ns = first.arrival_ns + 1_000_000
    second = ingest.take(0.0)
    assert second is not None and RAW_DECODER.decode(second.payload).seq == 49
    assert second.shed == 48  # the newest waited; the 48 before it were overtaken
    flood = second.inbox.counts
    assert flood.received == 50 == 2 + flood.shed
