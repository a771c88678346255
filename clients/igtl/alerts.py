"""The alerts active on each array, as a STATUS a Slicer status node can show.

An OpenIGTLink STATUS node holds one state, so ``<Array>Status`` tells the array's
condition rather than the last event (each event also goes out as a ``KfAlert``
STRING): code 1 ``OK`` when nothing is active, otherwise the code of the most severe
active alert (critical before warning, then the one raised last), its kind as the error
name, the number of active alerts as the sub-code, and every active alert in the
message, most severe first.

The board follows the contract's edges and repetitions: a raise or a repetition marks
an alert active, a clear removes it, and an alert not repeated for ``expiry_s`` (the
service repeats every ``alerts.repeat_s``, 1 s by default) was cleared while its clear
was lost, so it is dropped (docs/protocol.md, Repetition).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from kf_service.wire import Alert

from .content import Status

#: OpenIGTLink status codes (``igtl_status.h``) for each alert kind.
STATUS_CODE: dict[str, int] = {
    "stale": 7,  # IGTL_STATUS_TIME_OUT: time out / connection lost
    "lost": 16,  # IGTL_STATUS_NOT_PRESENT: device not present
    "missing": 4,  # IGTL_STATUS_NOT_FOUND
    "occluded": 2,  # IGTL_STATUS_UNKNOWN_ERROR: the generic error
    "geometry": 10,  # IGTL_STATUS_CONFIG_ERROR: the array does not match its geometry
    "overload": 6,  # IGTL_STATUS_BUSY
}
STATUS_OK = 1
#: A kind added to the contract later still maps to the generic error.
GENERIC_ERROR = 2
_SEVERITY_RANK = {"critical": 0, "warning": 1, "info": 2}
#: Longest STATUS message, characters (a few dozen alerts at most).
MAX_MESSAGE = 2000


def describe(alert: Alert) -> str:
    """``occluded fiducial 1: shifted by 0.48 mm`` or ``stale: no frame for 104 ms``."""
    where = "" if alert.fiducial is None else f" fiducial {alert.fiducial}"
    return f"{alert.kind}{where}: {alert.message}" if alert.message else f"{alert.kind}{where}"


@dataclass
class _Entry:
    alert: Alert
    seen_s: float
    order: int


@dataclass
class AlertBoard:
    """The active alerts of every (tracker, array) the bridge has heard of.

    Args:
        expiry_s: an active alert neither repeated nor cleared for this long is
            dropped, s.
    """

    expiry_s: float = 3.5
    _active: dict[tuple[str, str], dict[tuple[str, int | None], _Entry]] = field(
        default_factory=dict
    )
    _order: int = 0

    def apply(self, tracker: str, array: str, alert: Alert, now_s: float) -> None:
        """Take an edge or a repetition into account (``now_s``: a monotonic clock, s)."""
        active = self._active.setdefault((tracker, array), {})
        key = (alert.kind, alert.fiducial)
        if not alert.active:
            active.pop(key, None)
            return
        entry = active.get(key)
        if entry is None or not alert.repeat:
            self._order += 1
            active[key] = _Entry(alert, now_s, self._order)
        else:
            entry.alert, entry.seen_s = alert, now_s

    def expire(self, now_s: float) -> list[tuple[str, str]]:
        """Drop alerts not heard of for ``expiry_s``; the arrays whose state changed."""
        changed = []
        for stream, active in self._active.items():
            old = [key for key, e in active.items() if now_s - e.seen_s > self.expiry_s]
            for key in old:
                del active[key]
            if old:
                changed.append(stream)
        return changed

    def has_active(self, tracker: str, array: str) -> bool:
        """Whether any alert of the array is active."""
        return bool(self._active.get((tracker, array)))

    def streams(self) -> list[tuple[str, str]]:
        """Every (tracker, array) the board has heard an alert of."""
        return list(self._active)

    def occluded(self, tracker: str, array: str) -> set[int]:
        """The fiducials whose ``occluded`` alert is active."""
        active = self._active.get((tracker, array), {})
        return {fid for kind, fid in active if kind == "occluded" and fid is not None}

    def status(self, tracker: str, array: str) -> Status:
        """The array's condition as a STATUS (see the module's docstring)."""
        entries = sorted(
            self._active.get((tracker, array), {}).values(),
            key=lambda e: (_SEVERITY_RANK.get(e.alert.severity, 3), -e.order),
        )
        if not entries:
            return Status(STATUS_OK, 0, "OK", "no active alert")
        worst = entries[0].alert
        message = "; ".join(describe(e.alert) for e in entries)
        return Status(
            STATUS_CODE.get(worst.kind, GENERIC_ERROR),
            len(entries),
            worst.kind,
            message[:MAX_MESSAGE],
        )
