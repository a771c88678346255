"""The acceptance and alert rules of one stream, frame by frame (no bus, no clock)."""

from __future__ import annotations

import numpy as np
import pytest

from kf_service.assembly import build_tracker
from kf_service.config import AlertConfig, ServiceConfig
from kf_service.core import FilterCache
from kf_service.pipeline import ArrayPipeline, FrameOutcome
from kf_service.streams import new_pipeline
from kf_service.wire import RawFiducial, RawFrame

PERIOD_NS = 5_000_000
T0_NS = 1_700_000_000_000_000_000


def make_pipeline(config: ServiceConfig | None = None) -> ArrayPipeline:
    cfg = config or ServiceConfig()
    return ArrayPipeline("trk", "arr", cfg, lambda ids: build_tracker(cfg, "arr", ids))


def frame(
    seq: int,
    seen: dict[int, tuple[float, float, float] | None] | None = None,
    t_ns: int | None = None,
) -> RawFrame:
    seen = {1: (0.0, 0.0, 1000.0), 2: (50.0, 0.0, 1000.0)} if seen is None else seen
    return RawFrame(
        seq=seq,
        t_ns=T0_NS + seq * PERIOD_NS if t_ns is None else t_ns,
        fiducials=[RawFiducial(i, xyz) for i, xyz in seen.items()],
    )


def feed(pipeline: ArrayPipeline, frames: list[RawFrame]) -> list[FrameOutcome]:
    return [pipeline.on_frame(f, arrival_ns=i * PERIOD_NS) for i, f in enumerate(frames)]


def edges(outcomes: list[FrameOutcome]) -> list[tuple[int, str, int | None, bool]]:
    out = []
    for outcome in outcomes:
        out += [(a.seq, a.kind, a.fiducial, a.active) for a in outcome.alerts]
    return out


def test_every_accepted_frame_is_filtered_like_the_core() -> None:
    pipeline = make_pipeline()
    rng = np.random.default_rng(3)
    truth = np.array([[0.0, 0.0, 1000.0], [50.0, 0.0, 1000.0]])
    zs = truth + rng.normal(scale=0.15, size=(30, 2, 3))
    frames = [frame(k, {1: tuple(zs[k, 0]), 2: tuple(zs[k, 1])}) for k in range(30)]
    outcomes = feed(pipeline, frames)
    reference = build_tracker(ServiceConfig(), "arr", [1, 2])
    for k, outcome in enumerate(outcomes):
        assert outcome.filtered is not None and outcome.rejected is None
        expected = reference.step(zs[k], 1.0 if k == 0 else PERIOD_NS * 1e-9)
        got = np.array([f.xyz for f in outcome.filtered.fiducials])
        np.testing.assert_allclose(got, expected.position_mm, rtol=0, atol=1e-12)
    assert outcomes[0].filtered is not None
    assert [f.status for f in outcomes[0].filtered.fiducials] == ["init", "init"]
    assert outcomes[-1].filtered is not None
    assert {f.status for f in outcomes[-1].filtered.fiducials} == {"tracking"}


@pytest.mark.parametrize(
    ("bad", "reason"),
    [
        (RawFrame(seq=5, t_ns=T0_NS + 5 * PERIOD_NS, fiducials=[], v=1), "invalid"),
        (RawFrame(seq=5, t_ns=T0_NS + 5 * PERIOD_NS, fiducials=[RawFiducial(1)], v=2), "malformed"),
        (frame(5, {1: (float("nan"), 0.0, 0.0)}), "invalid"),
        (frame(5, {1: (float("inf"), 0.0, 0.0)}), "invalid"),
        (frame(5, {1: (0.0, 0.0, 10_000.5)}), "invalid"),
        (RawFrame(seq=5, t_ns=T0_NS + 5 * PERIOD_NS,
                  fiducials=[RawFiducial(1, (0.0, 0.0, 0.0)), RawFiducial(1, None)]), "invalid"),
        (frame(-1), "invalid"),
        (frame(5, t_ns=T0_NS + 2 * PERIOD_NS), "invalid"),
        (frame(2), "duplicate"),
        (frame(1), "out_of_order"),
        (frame(0, t_ns=T0_NS), "out_of_order"),
    ],
)  # fmt: skip
def test_rejected_frames_change_nothing(bad: RawFrame, reason: str) -> None:
    pipeline = make_pipeline()
    feed(pipeline, [frame(0), frame(1), frame(2)])
    before = (pipeline.last_seq, pipeline.last_t_ns, pipeline.ids, dict(pipeline.active))
    probe = np.array([[0.0, 0.0, 1000.0], [50.0, 0.0, 1000.0]])
    outcome = pipeline.on_frame(bad, arrival_ns=0)
    assert outcome.rejected is not None and outcome.rejected.reason == reason
    assert outcome.filtered is None and outcome.alerts == []
    assert (pipeline.last_seq, pipeline.last_t_ns, pipeline.ids, dict(pipeline.active)) == before
    # ... and the stream goes on with the next good frame, exactly as if nothing came
    twin = make_pipeline()
    feed(twin, [frame(0), frame(1), frame(2)])
    after_bad = pipeline.on_frame(frame(3, {1: tuple(probe[0]), 2: tuple(probe[1])}), 0)
    after_none = twin.on_frame(frame(3, {1: tuple(probe[0]), 2: tuple(probe[1])}), 0)
    assert after_bad.filtered is not None and after_none.filtered is not None
    assert after_bad.filtered.fiducials == after_none.filtered.fiducials


def test_seq_gap_is_counted_and_predicted_across_the_real_dt() -> None:
    pipeline = make_pipeline()
    outcomes = feed(pipeline, [frame(0), frame(1), frame(7)])
    assert [o.dropped for o in outcomes] == [0, 0, 5]
    assert outcomes[2].filtered is not None and outcomes[2].filtered.seq == 7


def test_tracker_restart_reinitialises_the_filters() -> None:
    pipeline = make_pipeline()
    feed(pipeline, [frame(k) for k in range(10)])
    restart = frame(0, t_ns=T0_NS + 100 * PERIOD_NS)
    outcome = pipeline.on_frame(restart, arrival_ns=0)
    assert outcome.restarted and outcome.filtered is not None
    assert {f.status for f in outcome.filtered.fiducials} == {"init"}
    assert pipeline.on_frame(frame(1, t_ns=T0_NS + 101 * PERIOD_NS), 0).filtered is not None


def test_missing_raised_after_two_frames_and_cleared_when_seen() -> None:
    pipeline = make_pipeline()
    both = {1: (0.0, 0.0, 1000.0), 2: (50.0, 0.0, 1000.0)}
    only1: dict[int, tuple[float, float, float] | None] = {1: (0.0, 0.0, 1000.0), 2: None}
    frames = [frame(0, both), frame(1, only1), frame(2, only1), frame(3, only1), frame(4, both)]
    assert edges(feed(pipeline, frames)) == [(2, "missing", 2, True), (4, "missing", 2, False)]


def test_a_fiducial_never_seen_is_not_missing() -> None:
    pipeline = make_pipeline()
    never2: dict[int, tuple[float, float, float] | None] = {1: (0.0, 0.0, 1000.0), 2: None}
    assert edges(feed(pipeline, [frame(k, never2) for k in range(60)])) == []


def test_lost_after_coasting_too_long_then_reinitialised() -> None:
    config = ServiceConfig(alerts=AlertConfig(missing_after_frames=2, lost_after_frames=5))
    pipeline = make_pipeline(config)
    both = {1: (0.0, 0.0, 1000.0), 2: (50.0, 0.0, 1000.0)}
    gone: dict[int, tuple[float, float, float] | None] = {1: (0.0, 0.0, 1000.0), 2: None}
    frames = [frame(0, both)] + [frame(k, gone) for k in range(1, 8)] + [frame(8, both)]
    outcomes = feed(pipeline, frames)
    assert edges(outcomes) == [
        (2, "missing", 2, True),
        (6, "lost", 2, True),
        (8, "missing", 2, False),
        (8, "lost", 2, False),
    ]
    statuses = [o.filtered.fiducials[1].status for o in outcomes if o.filtered]
    assert statuses[5] == "coasting" and statuses[6] == "lost" and statuses[8] == "init"
    assert outcomes[6].filtered is not None and outcomes[6].filtered.fiducials[1].xyz is None


def test_a_long_seq_gap_counts_towards_lost() -> None:
    config = ServiceConfig(alerts=AlertConfig(lost_after_frames=5))
    pipeline = make_pipeline(config)
    gone: dict[int, tuple[float, float, float] | None] = {1: (0.0, 0.0, 1000.0), 2: None}
    outcomes = feed(pipeline, [frame(0), frame(10, gone)])
    kinds = [(a.kind, a.active) for a in outcomes[1].alerts]
    assert ("missing", True) in kinds and ("lost", True) in kinds


def test_stale_raised_by_the_timer_and_cleared_by_the_next_frame() -> None:
    pipeline = make_pipeline()
    assert pipeline.on_tick(now_ns=10**9) == []  # nothing heard yet: nothing stale
    pipeline.on_frame(frame(0), arrival_ns=0)
    assert pipeline.on_tick(now_ns=99_000_000) == []
    raised = pipeline.on_tick(now_ns=100_000_000)
    assert [(a.kind, a.active, a.fiducial) for a in raised] == [("stale", True, None)]
    assert pipeline.on_tick(now_ns=200_000_000) == []  # edge-triggered: once
    assert ("stale", None) in pipeline.active
    cleared = pipeline.on_frame(frame(1), arrival_ns=210_000_000).alerts
    assert [(a.kind, a.active) for a in cleared] == [("stale", False)]
    assert pipeline.active == {}


def test_state_lists_fiducials_and_active_alerts() -> None:
    pipeline = make_pipeline()
    gone: dict[int, tuple[float, float, float] | None] = {1: (0.0, 0.0, 1000.0), 2: None}
    feed(pipeline, [frame(0), frame(1, gone), frame(2, gone)])
    state = pipeline.state()
    assert state.last_seq == 2
    assert [(f.id, f.status) for f in state.fiducials] == [(1, "tracking"), (2, "coasting")]
    assert all(a.active and a.kind == "missing" for a in pipeline.active.values())
    assert list(pipeline.active) == [("missing", 2)]


def test_a_new_fiducial_id_joins_the_stream() -> None:
    pipeline = make_pipeline()
    feed(pipeline, [frame(0), frame(1)])
    three = {1: (0.0, 0.0, 1000.0), 2: (50.0, 0.0, 1000.0), 3: (0.0, 50.0, 1000.0)}
    outcome = pipeline.on_frame(frame(2, three), arrival_ns=0)
    assert outcome.filtered is not None
    assert [f.id for f in outcome.filtered.fiducials] == [1, 2, 3]


def test_a_far_future_t_ns_is_invalid_and_does_not_shut_the_stream_out() -> None:
    pipeline = make_pipeline()
    feed(pipeline, [frame(0), frame(1)])
    future = frame(2, t_ns=T0_NS + 3600 * 10**9)  # an hour ahead, 5 ms after the last
    outcome = pipeline.on_frame(future, arrival_ns=2 * PERIOD_NS)
    assert outcome.rejected is not None and outcome.rejected.reason == "invalid"
    assert pipeline.on_frame(frame(2), arrival_ns=2 * PERIOD_NS).filtered is not None


def test_an_implausible_seq_jump_is_invalid() -> None:
    pipeline = make_pipeline()
    feed(pipeline, [frame(0), frame(1)])
    jump = frame(10**15, t_ns=T0_NS + 2 * PERIOD_NS)
    outcome = pipeline.on_frame(jump, arrival_ns=2 * PERIOD_NS)
    assert outcome.rejected is not None and outcome.rejected.reason == "invalid"
    assert outcome.dropped == 0
    assert pipeline.on_frame(frame(2), arrival_ns=2 * PERIOD_NS).filtered is not None


def test_a_clock_stepped_back_is_believed_after_resync_frames() -> None:
    from kf_service.acceptance import RESYNC_FRAMES

    pipeline = make_pipeline()
    feed(pipeline, [frame(k) for k in range(10)])
    back = T0_NS - 10**9  # the tracker's clock stepped back one second
    outcomes = [
        pipeline.on_frame(frame(10 + k, t_ns=back + k * PERIOD_NS), arrival_ns=0)
        for k in range(RESYNC_FRAMES)
    ]
    assert all(o.rejected is not None for o in outcomes[:-1])
    assert outcomes[-1].restarted and outcomes[-1].filtered is not None
    after = pipeline.on_frame(frame(10 + RESYNC_FRAMES, t_ns=back + RESYNC_FRAMES * PERIOD_NS), 0)
    assert after.filtered is not None and after.rejected is None


def test_too_many_fiducials_are_invalid() -> None:
    from kf_service.acceptance import MAX_FIDUCIALS

    pipeline = make_pipeline()
    many = {i: (float(i), 0.0, 1000.0) for i in range(MAX_FIDUCIALS + 1)}
    outcome = pipeline.on_frame(frame(0, many), arrival_ns=0)
    assert outcome.rejected is not None and outcome.rejected.reason == "invalid"
    assert pipeline.ids == []


def test_an_array_with_geometry_keeps_its_rows_and_ignores_stray_ids() -> None:
    cfg = ServiceConfig()
    pipeline = ArrayPipeline(
        "trk", "arr", cfg, lambda ids: build_tracker(cfg, "arr", ids), fixed_ids=[1, 2, 3]
    )
    first = pipeline.on_frame(frame(0, {1: (0.0, 0.0, 1000.0), 2: (50.0, 0.0, 1000.0)}), 0)
    assert first.filtered is not None
    assert [f.id for f in first.filtered.fiducials] == [1, 2, 3]  # 3 has its row already
    stray = {1: (0.0, 0.0, 1000.0), 2: (50.0, 0.0, 1000.0), 77: (9.0, 9.0, 999.0)}
    outcome = pipeline.on_frame(frame(1, stray), arrival_ns=PERIOD_NS)
    assert outcome.ignored_ids == [77] and outcome.filtered is not None
    assert [f.id for f in outcome.filtered.fiducials] == [1, 2, 3]
    assert {f.status for f in outcome.filtered.fiducials[:2]} == {"tracking"}


def test_overload_is_raised_by_shedding_and_cleared_after_a_quiet_second() -> None:
    pipeline = make_pipeline()
    feed(pipeline, [frame(0), frame(1)])
    raised = pipeline.on_shed(10 * PERIOD_NS, 3)
    assert [(a.kind, a.active, a.fiducial, a.severity, a.value) for a in raised] == [
        ("overload", True, None, "warning", 3.0)
    ]
    assert pipeline.on_shed(11 * PERIOD_NS, 2) == []  # already active: no second edge
    assert pipeline.repeats()[0].value == 5.0  # its repetition says how many so far
    second_ns = round(ServiceConfig().overload.clear_after_s * 1e9)
    early = pipeline.on_tick(11 * PERIOD_NS + second_ns - 1)  # raises stale, not the clear
    assert [a.kind for a in early] == ["stale"]
    cleared = [a for a in pipeline.on_tick(11 * PERIOD_NS + second_ns) if a.kind == "overload"]
    assert [(a.active, a.value) for a in cleared] == [(False, 0.0)]
    assert ("overload", None) not in pipeline.active


def test_shed_frames_are_neither_dropped_nor_absences() -> None:
    pipeline = make_pipeline()
    feed(pipeline, [frame(0), frame(1)])
    # seq 2..9 were shed (8 frames), seq 10 arrives: the gap is all shed.
    outcome = pipeline.on_frame(frame(10), arrival_ns=10 * PERIOD_NS, shed=8)
    assert outcome.dropped == 0 and outcome.alerts == []
    # seq 11..14 missing: 2 shed, 2 lost on the way: 2 dropped.
    outcome = pipeline.on_frame(frame(15, {1: (0.0, 0.0, 1000.0), 2: None}), 15 * PERIOD_NS, 2)
    assert outcome.dropped == 2
    # fiducial 2 absent on this frame and in 2 dropped frames: 3 absences, so missing.
    assert [(a.kind, a.fiducial, a.value) for a in outcome.alerts] == [("missing", 2, 3.0)]


def test_repeats_mark_every_active_alert_and_outputs_name_the_instance() -> None:
    cfg = ServiceConfig()
    pipeline = ArrayPipeline(
        "trk", "arr", cfg, lambda ids: build_tracker(cfg, "arr", ids), instance="or-3"
    )
    outcomes = feed(pipeline, [frame(0), frame(1, {1: (0.0, 0.0, 1000.0), 2: None}),
                               frame(2, {1: (0.0, 0.0, 1000.0), 2: None})])  # fmt: skip
    assert outcomes[0].filtered is not None and outcomes[0].filtered.instance == "or-3"
    (missing,) = outcomes[2].alerts
    assert (missing.kind, missing.instance, missing.repeat) == ("missing", "or-3", False)
    stale = pipeline.on_tick(2 * PERIOD_NS + 10**9)
    assert [a.kind for a in stale] == ["stale"]
    repeats = pipeline.repeats()
    assert {(a.kind, a.fiducial) for a in repeats} == {("missing", 2), ("stale", None)}
    assert all(a.repeat and a.active and a.instance == "or-3" for a in repeats)
    assert pipeline.repeats() == repeats  # repeating changes nothing
    cleared = pipeline.on_frame(frame(3), arrival_ns=3 * PERIOD_NS + 10**9).alerts
    assert {(a.kind, a.active) for a in cleared} == {("stale", False), ("missing", False)}
    assert pipeline.repeats() == []


def test_a_frame_that_waited_outside_the_service_is_measured_by_the_streams_cadence() -> None:
    pipeline = make_pipeline()
    assert pipeline.waited_ns(frame(0), arrival_ns=0) == 0  # nothing to compare with yet
    feed(pipeline, [frame(0), frame(1)])  # arrivals 0 and 5 ms, as captured
    # Frame 2 arrives 300 ms after frame 1 though captured 5 ms after it: it waited.
    assert pipeline.waited_ns(frame(2), arrival_ns=PERIOD_NS + 300_000_000) == 295_000_000
    # On time, or early (a burst after a wait), it did not.
    assert pipeline.waited_ns(frame(2), arrival_ns=2 * PERIOD_NS) == 0
    assert pipeline.waited_ns(frame(2), arrival_ns=PERIOD_NS + 10_000) == 0


def test_restarted_stays_until_a_frame_of_the_new_filters_is_published() -> None:
    pipeline = make_pipeline()
    first = pipeline.on_frame(frame(0), arrival_ns=0).filtered
    assert first is not None and first.restarted
    # That frame was shed after its step (not published): the next one says it.
    second = pipeline.on_frame(frame(1), arrival_ns=PERIOD_NS).filtered
    assert second is not None and second.restarted
    pipeline.published()
    third = pipeline.on_frame(frame(2), arrival_ns=2 * PERIOD_NS).filtered
    assert third is not None and not third.restarted


def test_a_restart_whose_first_frames_were_shed_is_still_a_restart() -> None:
    pipeline = make_pipeline()
    feed(pipeline, [frame(k) for k in range(10)])
    # The tracker restarts: seq 0, 1, 2 are shed by the service, seq 3 is taken.
    restart = pipeline.on_frame(frame(3, t_ns=T0_NS + 20 * PERIOD_NS), 20 * PERIOD_NS, shed=3)
    assert restart.rejected is None and restart.restarted
    # Without shedding, a lower seq than the last is out of order, as ever.
    late = pipeline.on_frame(frame(1, t_ns=T0_NS + 21 * PERIOD_NS), 21 * PERIOD_NS, shed=0)
    assert late.rejected is not None and late.rejected.reason == "out_of_order"


def test_the_streams_of_one_instance_share_one_start_path_budget() -> None:
    """One ``FilterCache`` per service instance: a second stream replays the first's
    start path instead of keeping its own copy of every step (~4 KB each)."""
    config = ServiceConfig()
    cache = FilterCache()
    frames = [frame(k) for k in range(200)]
    first = new_pipeline(config, "t", "a", None, "i", cache)
    feed(first, frames)
    kept = cache.paths.kept
    assert kept > 0
    second = new_pipeline(config, "t", "b", None, "i", cache)
    feed(second, frames)
    assert cache.paths.kept == kept
    alone = FilterCache()
    feed(new_pipeline(config, "t", "c", None, "i", alone), frames)
    assert alone.paths.kept == kept  # the same steps, kept once
