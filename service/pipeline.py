"""One (tracker, array) stream: sequence rules, the tracker, the published frame.

``ArrayPipeline.on_frame(frame, arrival_ns, shed)`` decides whether a RawFrame is
accepted, steps the array's numeric tracker (``service/core``), and returns what
happened: the FilteredFrame to publish, alert edges, rejection reason, frames dropped,
restarts. ``on_shed`` hears of frames the service shed (``overload``), ``on_tick(now_ns)``
raises ``stale`` and clears ``overload``, ``repeats`` gives the active alerts again. No
I/O and no clock of its own: the app passes times in and publishes and counts what
comes out, so every rule here is unit-tested frame by frame. The alert rules are
``stream_alerts.StreamAlerts``'s.

A rejected frame changes nothing, not even the expected seq.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from .acceptance import (
    MAX_CLOCK_LEAD_S,
    MAX_FIDUCIALS,
    MAX_FRAME_RATE_HZ,
    MIN_PLAUSIBLE_GAP,
    RESYNC_FRAMES,
    FrameRejectedError,
    check_frame,
)
from .config import ServiceConfig
from .core.tracker import ArrayTracker, FiducialStatus, TrackResult
from .stream_alerts import StreamAlerts
from .wire import (
    STATUSES,
    Alert,
    ArrayState,
    FiducialState,
    FilteredFiducial,
    FilteredFrame,
    OwnEstimate,
    Pose,
    RawFrame,
    Status,
)

# The core's status codes index the contract's names.
assert [s.name.lower() for s in FiducialStatus] == list(STATUSES)

TrackerFactory = Callable[[list[int]], ArrayTracker]
FloatArray = NDArray[np.float64]


@dataclass
class FrameOutcome:
    """What one raw frame did to the stream."""

    filtered: FilteredFrame | None = None
    alerts: list[Alert] = field(default_factory=list)
    rejected: FrameRejectedError | None = None
    dropped: int = 0
    restarted: bool = False
    #: Fiducial ids the frame carried that the array's configured geometry lacks.
    ignored_ids: list[int] = field(default_factory=list)


class ArrayPipeline:
    """The state of one (tracker, array) stream.

    Args:
        tracker_name, array_name: the key segments of the stream.
        config: the service configuration (alert thresholds).
        make_tracker: builds the numeric tracker for fiducial ids in row order.
    """

    def __init__(
        self,
        tracker_name: str,
        array_name: str,
        config: ServiceConfig,
        make_tracker: TrackerFactory,
        fixed_ids: list[int] | None = None,
        instance: str = "",
    ) -> None:
        self.tracker_name = tracker_name
        self.array_name = array_name
        self.instance = instance
        self.alerts = StreamAlerts(config, instance)
        self._make_tracker = make_tracker
        #: The configured geometry's ids: then these are the rows, and others are ignored.
        self._fixed_ids = list(fixed_ids) if fixed_ids else None
        #: Rejected frames that follow each other: (count, last seq, last t_ns).
        self._resync: tuple[int, int, int] = (0, -1, 0)
        self.ids: list[int] = []
        self._row: dict[int, int] = {}
        self._tracker: ArrayTracker | None = None
        self.last_seq = -1
        self.last_t_ns = 0
        self.last_arrival_ns: int | None = None
        self._status: list[Status] = []
        #: The next filtered frame is the first of these filters (``restarted``).
        self._fresh = True

    # -- the frame --------------------------------------------------------------------

    def on_frame(self, frame: RawFrame, arrival_ns: int, shed: int = 0) -> FrameOutcome:
        """Accept or reject ``frame``; ``arrival_ns`` is the service's monotonic clock.

        ``shed``: frames of this stream the service shed since the previous frame it
        gave here (each already told to ``on_shed``). They are part of any seq gap, but
        neither dropped (never received) nor absences of the fiducials: the filter
        simply predicts across them.
        """
        outcome = FrameOutcome()
        try:
            ids, z_frame, seen_frame, all_seen = check_frame(frame)
            ids, z_frame, seen_frame, outcome.ignored_ids = self._known(ids, z_frame, seen_frame)
            if outcome.ignored_ids:
                all_seen = all(seen_frame)  # of the configured fiducials only
        except FrameRejectedError as rejected:
            outcome.rejected = rejected
            return outcome
        try:
            gap = self._check_sequence(frame, arrival_ns, shed)
        except FrameRejectedError as rejected:
            if not self._believe_after_rejection(frame):
                outcome.rejected = rejected
                return outcome
            gap = None  # the stream has clearly moved on: start again from here
        self._resync = (0, -1, 0)
        at = (frame.seq, frame.t_ns)
        if gap is None:  # the tracker restarted: begin again from this frame
            outcome.restarted = True
            outcome.alerts += self.alerts.clear_all(at, "stream restarted")
            self._reset_stream()
            gap = 0
        gap = max(gap - shed, 0)  # shed frames were received: not dropped, not absences
        outcome.dropped = gap
        dt_s = (frame.t_ns - self.last_t_ns) * 1e-9 if self.last_seq >= 0 else 1.0
        outcome.alerts += self.alerts.frames_again(at)
        self._ensure_rows(ids)
        if ids == self.ids:  # the usual frame: every fiducial listed, in the usual order
            z_mm, seen = z_frame, seen_frame
        else:
            rows = [self._row[i] for i in ids]
            z_mm = np.full((len(self.ids), 3), np.nan)
            z_mm[rows] = z_frame
            seen = np.isfinite(z_mm[:, 0]).tolist()
            all_seen = all(seen)
        assert self._tracker is not None
        if self.alerts.absence_pending or not all_seen:
            alerts, lost_rows = self.alerts.absences(at, self.ids, seen, gap)
            outcome.alerts += alerts
            if lost_rows.any():  # their filters are dropped, to restart when seen again
                self._tracker.reset(lost_rows)
        result = self._tracker.step(z_mm, dt_s)
        outcome.alerts += self.alerts.judgement(at, self.ids, result)
        outcome.filtered = self._filtered(frame, result)
        self.last_seq, self.last_t_ns = frame.seq, frame.t_ns
        self.last_arrival_ns = arrival_ns
        return outcome

    def on_shed(self, now_ns: int, frames: int) -> list[Alert]:
        """``frames`` of this stream were shed at ``now_ns``: raises ``overload``."""
        return self.alerts.shed(self._last, now_ns, frames)

    def on_tick(self, now_ns: int) -> list[Alert]:
        """Raise ``stale`` if no frame arrived for ``stale_after_s``, and clear ``overload``
        after ``overload.clear_after_s`` without a shed frame (service clock)."""
        return self.alerts.tick(self._last, now_ns, self.last_arrival_ns)

    def repeats(self) -> list[Alert]:
        """Every active alert again, marked ``repeat``."""
        return self.alerts.repeats()

    def forget(self, message: str) -> list[Alert]:
        """The clear edges of every active alert, for a stream the service drops."""
        return self.alerts.clear_all(self._last, message)

    def waited_ns(self, frame: RawFrame, arrival_ns: int) -> int:
        """How much later than the stream's cadence ``frame`` arrived, ns (≥ 0).

        Frames of a stream arrive as far apart as they were captured: a frame whose
        arrival gap since the last accepted one exceeds its capture gap (``t_ns``) waited
        somewhere before the service stamped it (in the socket, while the process was
        stalled), by that much. No clock synchronisation is needed: both gaps are
        differences on one clock each.
        """
        if self.last_arrival_ns is None or frame.t_ns <= self.last_t_ns:
            return 0
        late = (arrival_ns - self.last_arrival_ns) - (frame.t_ns - self.last_t_ns)
        return late if late > 0 else 0

    def published(self) -> None:
        """The last filtered frame was published: the next is not these filters' first.

        (A first frame shed after its step leaves ``restarted`` on the next one, so that
        the frame a UI does get says the filters began anew.)"""
        self._fresh = False

    @property
    def shedding(self) -> bool:
        """Frames were shed since ``overload`` last cleared (the timer will clear it)."""
        return self.alerts.shedding

    @property
    def active(self) -> dict[tuple[str, int | None], Alert]:
        """Active alerts by (kind, fiducial)."""
        return self.alerts.active

    @property
    def _last(self) -> tuple[int, int]:
        """(seq, t_ns) of the last accepted frame: where edges between frames belong."""
        return self.last_seq, self.last_t_ns

    def state(self) -> ArrayState:
        """This stream for the service's state reply."""
        return ArrayState(
            tracker=self.tracker_name,
            array=self.array_name,
            last_seq=self.last_seq,
            last_t_ns=self.last_t_ns,
            fiducials=[
                FiducialState(id=i, status=s) for i, s in zip(self.ids, self._status, strict=True)
            ],
        )

    @property
    def live_filters(self) -> int:
        """Fiducials whose filter holds a state."""
        return sum(status != "lost" for status in self._status)

    # -- acceptance ---------------------------------------------------------------------

    def _known(
        self, ids: list[int], z_mm: FloatArray, seen: list[bool]
    ) -> tuple[list[int], FloatArray, list[bool], list[int]]:
        """Drop ids outside the configured geometry; refuse a stream that grows too big."""
        if self._fixed_ids is not None:
            unknown = [i for i in ids if i not in self._fixed_ids]
            if unknown:
                keep = [i not in unknown for i in ids]
                kept = [i for i in ids if i not in unknown]
                if not kept:
                    raise FrameRejectedError("invalid", f"no configured fiducial in {ids}")
                kept_seen = [s for s, k in zip(seen, keep, strict=True) if k]
                return kept, z_mm[np.array(keep)], kept_seen, unknown
            return ids, z_mm, seen, []
        new = sum(i not in self._row for i in ids)
        if new and len(self.ids) + new > MAX_FIDUCIALS:
            raise FrameRejectedError("invalid", f"stream would exceed {MAX_FIDUCIALS} fiducials")
        return ids, z_mm, seen, []

    def _believe_after_rejection(self, frame: RawFrame) -> bool:
        """Count rejected frames that follow each other; True once there are enough."""
        count, seq, t_ns = self._resync
        follows = count > 0 and 0 < frame.seq - seq <= MIN_PLAUSIBLE_GAP and frame.t_ns > t_ns
        self._resync = (count + 1 if follows else 1, frame.seq, frame.t_ns)
        return self._resync[0] >= RESYNC_FRAMES

    def _check_sequence(self, frame: RawFrame, arrival_ns: int, shed: int) -> int | None:
        """Frames skipped before this one, None for a tracker restart; or raise.

        ``shed`` frames of the gap were received and shed by the service itself: they
        do not make a jump implausible.
        """
        if self.last_seq < 0:
            return 0
        if frame.seq == self.last_seq:
            raise FrameRejectedError("duplicate", f"seq {frame.seq} again")
        if frame.seq < self.last_seq:
            # seq 0 with a later t_ns: the tracker restarted. If the service shed frames
            # since the last one it took, the restart's first frames may be among them.
            if frame.t_ns > self.last_t_ns and frame.seq <= shed:
                return None
            raise FrameRejectedError("out_of_order", f"seq {frame.seq} after {self.last_seq}")
        if frame.t_ns <= self.last_t_ns:
            raise FrameRejectedError("invalid", f"t_ns {frame.t_ns} not after {self.last_t_ns}")
        capture_gap_s = (frame.t_ns - self.last_t_ns) * 1e-9
        arrival_gap_s = (arrival_ns - (self.last_arrival_ns or arrival_ns)) * 1e-9
        if capture_gap_s > arrival_gap_s + MAX_CLOCK_LEAD_S:
            raise FrameRejectedError(
                "invalid", f"t_ns {capture_gap_s:.0f} s ahead, after {arrival_gap_s:.1f} s"
            )
        skipped = frame.seq - self.last_seq - 1
        if skipped - shed > max(MIN_PLAUSIBLE_GAP, MAX_FRAME_RATE_HZ * capture_gap_s):
            raise FrameRejectedError(
                "invalid", f"seq jumps by {skipped + 1} in {capture_gap_s:.3f} s"
            )
        return skipped

    def _reset_stream(self) -> None:
        self._fresh = True
        self.ids, self._row, self._tracker = [], {}, None
        self.last_seq, self.last_t_ns = -1, 0
        self._status = []
        self.alerts.reset()

    def _ensure_rows(self, ids: list[int]) -> None:
        """Give every fiducial id a row; a new id rebuilds the tracker with all ids."""
        if self._tracker is None and self._fixed_ids is not None:
            ids = self._fixed_ids  # every configured fiducial has its row from the start
        new = [i for i in ids if i not in self._row]
        if not new and self._tracker is not None:
            return
        self.ids = self.ids + new
        self._row = {fid: row for row, fid in enumerate(self.ids)}
        self._tracker = self._make_tracker(self.ids)
        self.alerts.added(len(new))  # every filter restarts with the new tracker
        self._status = ["lost"] * len(self.ids)

    # -- the published frame ---------------------------------------------------------------

    def _filtered(self, frame: RawFrame, result: TrackResult) -> FilteredFrame:
        positions = result.position_mm.tolist()
        velocities = result.velocity_mm_s.tolist()
        stds = result.std_mm.tolist()
        nis = result.nis.tolist()
        codes = result.status.tolist()
        fiducials = []
        statuses: list[Status] = []
        for row, fid in enumerate(self.ids):
            status = STATUSES[codes[row]]
            xyz, vel, std = positions[row], velocities[row], stds[row]
            # One sum per row: a NaN or an infinity anywhere makes it non-finite.
            if status == "lost" or not math.isfinite(sum(xyz) + sum(vel) + sum(std)):
                status = "lost"
                fiducials.append(FilteredFiducial(fid, None, None, None, "lost", None))
            else:
                n = nis[row]
                fiducials.append(
                    FilteredFiducial(
                        fid, tuple(xyz), tuple(vel), tuple(std), status,
                        n if math.isfinite(n) else None,
                    )
                )  # fmt: skip
            statuses.append(status)
        self._status = statuses
        return FilteredFrame(
            seq=frame.seq,
            t_ns=frame.t_ns,
            t_pub_ns=0,
            fiducials=fiducials,
            pose=self._pose(result),
            instance=self.instance,
            restarted=self._fresh,
            own=self._own(result, statuses) if result.fused else None,
        )

    def _own(self, result: TrackResult, statuses: list[Status]) -> list[OwnEstimate] | None:
        """Every fiducial's own estimate beside the fused ones (``statuses`` as
        published: a lost fiducial has none)."""
        if result.own_position_mm is None or result.own_std_mm is None:
            return None
        own = []
        for fid, xyz, std, status in zip(
            self.ids, result.own_position_mm.tolist(), result.own_std_mm.tolist(), statuses,
            strict=True,
        ):  # fmt: skip
            finite = status != "lost" and math.isfinite(sum(xyz) + sum(std))
            own.append(
                OwnEstimate(fid, tuple(xyz), tuple(std)) if finite else OwnEstimate(fid, None, None)
            )
        return own

    def _pose(self, result: TrackResult) -> Pose | None:
        pose = result.pose
        if pose is None:
            return None
        rotation = pose.rotation.ravel().tolist()
        translation = pose.translation_mm.tolist()
        if not all(map(math.isfinite, rotation + translation + [pose.fre_mm])):
            return None
        return Pose(
            R=tuple(rotation),
            t=tuple(translation),
            fre_mm=pose.fre_mm,
            fiducials_used=[
                fid for fid, used in zip(self.ids, pose.used.tolist(), strict=True) if used
            ],
        )
