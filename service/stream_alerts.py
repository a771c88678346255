"""The alert state of one stream: which alerts are active, and the rules of their edges.

``StreamAlerts`` turns what happened to a stream (fiducials absent, the tracker's
judgement, frames shed, silence) into alert edges, once each: ``missing`` and ``lost``
from absences, ``occluded`` and ``geometry`` from the tracker, ``overload`` from
shedding, ``stale`` from the timer. It keeps the active ones for the state reply and
their repetitions. No I/O and no clock: times come in as arguments.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import msgspec
import numpy as np
from numpy.typing import NDArray

from .config import ServiceConfig
from .core.tracker import TrackResult
from .wire import SEVERITY, Alert, AlertKind

#: Where an edge belongs: the (seq, t_ns) of a frame.
At = tuple[int, int]


@dataclass
class _FiducialTrack:
    """Alert bookkeeping of one fiducial (its filter lives in the tracker)."""

    seen_before: bool = False
    absent_frames: int = 0
    missing: bool = False
    lost: bool = False
    occluded: bool = False


class StreamAlerts:
    """The alerts of one (tracker, array) stream.

    Args:
        config: the service configuration (``alerts`` and ``overload`` sections).
        instance: the publishing instance, written into every alert.
    """

    def __init__(self, config: ServiceConfig, instance: str) -> None:
        self._cfg = config.alerts
        self._overload_clear_ns = round(config.overload.clear_after_s * 1e9)
        self._instance = instance
        #: Active alerts by (kind, fiducial); the state reply lists them.
        self.active: dict[tuple[str, int | None], Alert] = {}
        self._tracks: list[_FiducialTrack] = []
        self._stale = False
        self._geometry = False
        #: Some fiducial is absent, pending an alert, or not yet seen: check absences.
        self.absence_pending = True
        #: Some fiducial is flagged occluded: check its edges every frame.
        self._any_occluded = False
        #: Frames shed while ``overload`` is active, and when the last one was (ns).
        self._shed_run = 0
        self._last_shed_ns: int | None = None

    def edge(
        self,
        at: At,
        kind: AlertKind,
        fiducial: int | None,
        active: bool,
        value: float | None,
        message: str,
    ) -> Alert:
        """An alert edge on the frame ``at``; tracks what is active."""
        alert = Alert(
            seq=at[0],
            t_ns=at[1],
            kind=kind,
            active=active,
            fiducial=fiducial,
            severity=SEVERITY[kind],
            value=value,
            message=message,
            instance=self._instance,
        )
        if active:
            self.active[(kind, fiducial)] = alert
        else:
            self.active.pop((kind, fiducial), None)
        return alert

    # -- the fiducials ------------------------------------------------------------------

    def added(self, rows: int) -> None:
        """``rows`` new fiducials joined the stream; every filter restarts with them."""
        self._tracks += [_FiducialTrack() for _ in range(rows)]
        for track in self._tracks:
            track.absent_frames = 0
        self.absence_pending = True

    def reset(self) -> None:
        """The stream restarted: no fiducials yet."""
        self._tracks = []
        self._any_occluded = False

    def absences(
        self, at: At, ids: list[int], seen: list[bool], gap: int
    ) -> tuple[list[Alert], NDArray[np.bool_]]:
        """``missing`` and ``lost`` edges, and the rows newly lost (their filters must go).

        ``gap``: frames never received before this one (they count as absences). Only
        needed while ``absence_pending`` or when a fiducial is absent now.
        """
        cfg = self._cfg
        alerts: list[Alert] = []
        lost_rows = np.zeros(len(ids), dtype=bool)
        for row, (fid, track) in enumerate(zip(ids, self._tracks, strict=True)):
            if seen[row]:
                track.absent_frames = 0
                if track.missing:
                    track.missing = False
                    alerts.append(self.edge(at, "missing", fid, False, None, "seen again"))
                if track.lost:
                    track.lost = False
                    alerts.append(self.edge(at, "lost", fid, False, None, "re-acquired"))
                track.seen_before = True
                continue
            if not track.seen_before:
                continue
            track.absent_frames += 1 + gap
            if not track.missing and track.absent_frames >= cfg.missing_after_frames:
                track.missing = True
                alerts.append(
                    self.edge(
                        at, "missing", fid, True, float(track.absent_frames),
                        f"not seen for {track.absent_frames} frames",
                    )
                )  # fmt: skip
            if not track.lost and track.absent_frames > cfg.lost_after_frames:
                track.lost = True
                lost_rows[row] = True
                alerts.append(
                    self.edge(
                        at, "lost", fid, True, float(track.absent_frames),
                        f"coasted {track.absent_frames} frames: filter dropped",
                    )
                )  # fmt: skip
        self.absence_pending = any(t.absent_frames or t.missing or t.lost for t in self._tracks)
        self.absence_pending |= not all(t.seen_before for t in self._tracks)
        return alerts, lost_rows

    def judgement(self, at: At, ids: list[int], result: TrackResult) -> list[Alert]:
        """``occluded`` and ``geometry`` edges from the tracker's judgement."""
        alerts: list[Alert] = []
        if result.occluded is not None and (self._any_occluded or result.occluded.any()):
            shift = result.occlusion_shift_mm
            for row, (fid, track) in enumerate(zip(ids, self._tracks, strict=True)):
                now = bool(result.occluded[row])
                if now == track.occluded:
                    continue
                track.occluded = now
                value = None
                if now and shift is not None and math.isfinite(shift[row]):
                    value = round(float(shift[row]), 4)
                message = f"shifted by {value} mm" if now else "no longer shifted"
                alerts.append(self.edge(at, "occluded", fid, now, value, message))
            self._any_occluded = bool(result.occluded.any())
        if result.geometry_alarm != self._geometry:
            self._geometry = result.geometry_alarm
            fre = result.pose.fre_mm if result.pose is not None else None
            value = round(fre, 4) if fre is not None and math.isfinite(fre) else None
            message = "fit residual above limit" if self._geometry else "fit residual back in limit"
            alerts.append(self.edge(at, "geometry", None, self._geometry, value, message))
        return alerts

    # -- the stream -----------------------------------------------------------------------

    def frames_again(self, at: At) -> list[Alert]:
        """An accepted frame arrived: ``stale`` clears if it was raised."""
        if not self._stale:
            return []
        self._stale = False
        return [self.edge(at, "stale", None, False, None, "frames again")]

    @property
    def shedding(self) -> bool:
        """Frames were shed since ``overload`` last cleared (or was never raised)."""
        return self._last_shed_ns is not None

    def shed(self, at: At, now_ns: int, frames: int) -> list[Alert]:
        """``frames`` were shed at ``now_ns``: raises ``overload``."""
        self._last_shed_ns = now_ns
        self._shed_run += frames
        if ("overload", None) in self.active:
            return []
        message = "frames shed: they came faster than they could be filtered in time"
        return [self.edge(at, "overload", None, True, float(self._shed_run), message)]

    def tick(self, at: At, now_ns: int, last_arrival_ns: int | None) -> list[Alert]:
        """Raise ``stale`` after ``stale_after_s`` without a frame, and clear ``overload``
        after ``overload.clear_after_s`` without a shed frame (service clock, ns)."""
        alerts = []
        shed_ns = self._last_shed_ns
        if shed_ns is not None and now_ns - shed_ns >= self._overload_clear_ns:
            self._last_shed_ns, self._shed_run = None, 0
            if ("overload", None) in self.active:
                message = f"no frame shed for {(now_ns - shed_ns) * 1e-9:.1f} s"
                alerts.append(self.edge(at, "overload", None, False, 0.0, message))
        if self._stale or last_arrival_ns is None:
            return alerts
        silent_s = (now_ns - last_arrival_ns) * 1e-9
        if silent_s < self._cfg.stale_after_s:
            return alerts
        self._stale = True
        message = f"no frame for {silent_s * 1e3:.0f} ms"
        alerts.append(self.edge(at, "stale", None, True, round(silent_s, 6), message))
        return alerts

    def repeats(self) -> list[Alert]:
        """Every active alert again, marked ``repeat`` (``overload`` with its count now)."""
        out = []
        for (kind, _fiducial), alert in self.active.items():
            if kind == "overload":
                alert = msgspec.structs.replace(alert, value=float(self._shed_run))
            out.append(msgspec.structs.replace(alert, repeat=True))
        return out

    def clear_all(self, at: At, message: str) -> list[Alert]:
        """The clear edges of every active alert (a restart, a stream dropped)."""
        cleared = [
            self.edge(at, alert.kind, alert.fiducial, False, None, message)
            for alert in list(self.active.values())
        ]
        self._stale = self._geometry = False
        return cleared
