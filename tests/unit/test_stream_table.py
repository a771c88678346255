"""The timer looks only at the streams due: silent ones, shedding ones, repetitions."""

from __future__ import annotations

from kf_service.assembly import build_tracker
from kf_service.config import ServiceConfig
from kf_service.pipeline import ArrayPipeline
from kf_service.stream_table import StreamTable
from kf_service.streams import Stream
from kf_service.wire import RawFiducial, RawFrame

MS = 1_000_000
STALE_NS, REPEAT_NS = 100 * MS, 1000 * MS


class _NoPublisher:
    open = False

    def __call__(self, payload: bytes) -> None:
        raise AssertionError("nothing is published here")

    def close(self) -> None:
        pass


def stream(name: str, arrival_ns: int) -> Stream:
    config = ServiceConfig()
    pipeline = ArrayPipeline("t", name, config, lambda ids: build_tracker(config, name, ids))
    frame = RawFrame(seq=0, t_ns=10**18, fiducials=[RawFiducial(1, (0.0, 0.0, 1000.0))])
    assert pipeline.on_frame(frame, arrival_ns).filtered is not None
    return Stream(f"kf/raw/t/{name}", pipeline, _NoPublisher())  # type: ignore[arg-type]


def test_only_the_streams_due_are_visited() -> None:
    table = StreamTable(STALE_NS, REPEAT_NS)
    streams = [stream(f"a{i}", arrival_ns=i * MS) for i in range(1000)]
    for s in streams:
        table.add(s.key, s)
    # 150 ms after the first arrival: the first 51 streams (arrivals 0 … 50 ms) are silent
    # for 100 ms or more, the other 949 are not looked at.
    due = table.due(150 * MS)
    assert [s.key for s, _ in due] == [f"kf/raw/t/a{i}" for i in range(51)]
    assert not any(repeat for _, repeat in due)
    # Once looked at (their stale raised), they are not again until they get a frame.
    assert [s.key for s, _ in table.due(151 * MS)] == ["kf/raw/t/a51"]
    table.accepted(streams[0].key, streams[0])  # a frame of a0 at 151 ms
    streams[0].pipeline.last_arrival_ns = 151 * MS
    assert table.due(200 * MS)[0][0].key == "kf/raw/t/a52"
    assert "kf/raw/t/a0" not in {s.key for s, _ in table.due(200 * MS)}


def test_shedding_streams_stay_due_until_overload_clears() -> None:
    table = StreamTable(STALE_NS, REPEAT_NS)
    s = stream("a", arrival_ns=0)
    table.add(s.key, s)
    table.accepted(s.key, s)
    s.pipeline.on_shed(10 * MS, 3)
    table.shedding(s.key, s)
    for now in (20 * MS, 50 * MS):
        s.pipeline.last_arrival_ns = now  # frames keep coming: not stale
        assert [x.key for x, _ in table.due(now)] == [s.key]
        s.pipeline.on_tick(now)
        table.ticked(s)
    s.pipeline.last_arrival_ns = 1020 * MS
    s.pipeline.on_tick(1020 * MS)  # a second without shedding: overload clears
    table.ticked(s)
    assert table.due(1020 * MS) == []


def test_active_alerts_are_repeated_once_a_period_each() -> None:
    table = StreamTable(STALE_NS, REPEAT_NS)
    s = stream("a", arrival_ns=0)
    table.add(s.key, s)
    assert s.pipeline.on_shed(0, 1)  # overload raised: an active alert
    table.alerting(s.key, s, now_ns=0)
    table.alerting(s.key, s, now_ns=5 * MS)  # once scheduled, not twice
    repeats = [now for now in range(0, 3100 * MS, 20 * MS)
               if any(repeat for _, repeat in table.due(now))]  # fmt: skip
    assert repeats == [1000 * MS, 2000 * MS, 3000 * MS]
    assert table.remove(s.key, s) and not table.remove(s.key, s)
    assert table.due(4000 * MS) == []


def test_a_stream_shed_after_it_was_forgotten_is_not_visited() -> None:
    """A frame taken before the table was cleared (the instance stood down) may still
    shed: the tick must not trip over the stream it names (it ended kf-service)."""
    table = StreamTable(stale_after_ns=10**9, repeat_ns=10**9)
    gone = stream("gone", 0)
    table.add(gone.key, gone)
    table.clear()
    table.shedding(gone.key, gone)
    assert table.due(5 * 10**9) == []
