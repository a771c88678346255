"""Contract messages to OpenIGTLink messages (pure: no sockets, no clock of its own).

For each (tracker, array), a FilteredFrame becomes:

- a TRANSFORM ``<Array>ToTracker``: the pose as a 4×4 matrix in mm,
  ``p_tracker = R·p_array + t``. Version 2 clients get it on every frame with metadata
  ``TransformStatus`` (``OK``, or ``MISSING`` when the frame has no pose, with the last
  valid matrix so that a model does not jump to the origin), ``TransformValid``,
  ``Seq``, and while valid ``FRE_mm`` and ``FiducialsUsed``. Version 1 clients cannot
  see a status, so, as PLUS does by default, they get valid transforms only and a
  missing pose shows as a transform that stops updating. ``valid_only`` does the same
  for version 2 clients.
- a POINT ``<Array>Fiducials``: one point per fiducial, in the frame's order, named
  ``F<id>`` and, when not measured, ``F<id> <status>`` (coasting, rejected,
  reconstructed, occluded, lost). Slicer draws a POINT list in two colours only (the
  first selected and the first unselected point's), so measured and estimated are
  told apart by group and colour and the kinds of estimate by alpha (Slicer shows any
  alpha above 0 alike) and label:

  | fiducial | group | RGB | alpha |
  |---|---|---|---|
  | measured (`init`, `tracking`) | Selected | green 0,200,0 | 255 |
  | predicted (`coasting`, `rejected`) | Unselected | amber 255,170,0 | 255 |
  | `reconstructed` | Unselected | amber | 160 |
  | occluded (its `occluded` alert is active) | Unselected | amber | 96 |
  | `lost` (hidden; at its last known position) | Unselected | amber | 0 |

An Alert becomes a STRING ``KfAlert`` (the alert's JSON with ``tracker`` and ``array``
first) and the array's STATUS ``<Array>Status`` (``alerts.AlertBoard``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

from kf_service.wire import Alert, FilteredFiducial, FilteredFrame, encode

from . import content
from .alerts import AlertBoard
from .content import Point, Vector3
from .messages import Outgoing
from .naming import ALERT_DEVICE, DeviceNames

IDENTITY = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
GREEN, AMBER = (0, 200, 0), (255, 170, 0)
ALPHA = {"measured": 255, "predicted": 255, "reconstructed": 160, "occluded": 96, "lost": 0}
_CLASS = {
    "init": "measured",
    "tracking": "measured",
    "coasting": "predicted",
    "rejected": "predicted",
    "reconstructed": "reconstructed",
    "lost": "lost",
}


def fiducial_class(status: str, occluded: bool) -> str:
    """``measured``, ``predicted``, ``reconstructed``, ``occluded`` or ``lost``."""
    if status == "lost":
        return "lost"
    return "occluded" if occluded else _CLASS.get(status, "predicted")


def fiducial_point(fiducial: FilteredFiducial, occluded: bool, last_xyz: Vector3 | None) -> Point:
    """The POINT entry of one fiducial (see the module's table)."""
    kind = fiducial_class(fiducial.status, occluded)
    # a prediction says which (coasting or rejected); the other kinds are their name
    suffix = {"measured": "", "predicted": f" {fiducial.status}"}.get(kind, f" {kind}")
    label = f"F{fiducial.id}{suffix}"
    xyz = fiducial.xyz or last_xyz or (0.0, 0.0, 0.0)
    rgb = GREEN if kind == "measured" else AMBER
    group = "Selected" if kind == "measured" else "Unselected"
    return Point(label, group, (*rgb, ALPHA[kind]), xyz)


@dataclass
class _Stream:
    names: DeviceNames
    rotation: tuple[float, ...] = IDENTITY
    translation: Vector3 = (0.0, 0.0, 0.0)
    last_xyz: dict[int, Vector3] = field(default_factory=dict)


@dataclass
class Translator:
    """Builds the OpenIGTLink messages of each stream, keeping what a frame alone lacks
    (the last valid pose, each fiducial's last position, the active alerts).

    Args:
        board: the active alerts (shared with whoever expires them).
        valid_only: send version 2 clients valid transforms only, like version 1.
    """

    board: AlertBoard = field(default_factory=AlertBoard)
    valid_only: bool = False
    _streams: dict[tuple[str, str], _Stream] = field(default_factory=dict)

    def _stream(self, tracker: str, array: str) -> _Stream:
        stream = self._streams.get((tracker, array))
        if stream is None:
            stream = self._streams[(tracker, array)] = _Stream(DeviceNames.of(array))
        return stream

    def frame(
        self, tracker: str, array: str, frame: FilteredFrame, arrival_ns: int
    ) -> list[Outgoing]:
        """The TRANSFORM (if any client may get one) and POINT of one filtered frame."""
        stream = self._stream(tracker, array)
        out = []
        pose = frame.pose
        seq = str(frame.seq)
        if pose is not None:
            stream.rotation, stream.translation = pose.R, pose.t
            metadata = [
                ("TransformStatus", "OK"),
                ("TransformValid", "true"),
                ("Seq", seq),
                ("FRE_mm", f"{pose.fre_mm:.4f}"),
                ("FiducialsUsed", ",".join(str(i) for i in pose.fiducials_used)),
            ]
            matrix = content.transform(pose.R, pose.t)
            out.append(Outgoing("TRANSFORM", stream.names.transform, frame.t_ns, matrix,
                                metadata=metadata, arrival_ns=arrival_ns))  # fmt: skip
        elif not self.valid_only:
            metadata = [("TransformStatus", "MISSING"), ("TransformValid", "false"), ("Seq", seq)]
            matrix = content.transform(stream.rotation, stream.translation)
            out.append(Outgoing("TRANSFORM", stream.names.transform, frame.t_ns, matrix,
                                metadata=metadata, arrival_ns=arrival_ns, v1=False))  # fmt: skip
        occluded = self.board.occluded(tracker, array)
        entries = []
        for fiducial in frame.fiducials:
            entries.append(
                fiducial_point(fiducial, fiducial.id in occluded, stream.last_xyz.get(fiducial.id))
            )
            if fiducial.xyz is not None:
                stream.last_xyz[fiducial.id] = fiducial.xyz
        if entries:
            out.append(Outgoing("POINT", stream.names.fiducials, frame.t_ns,
                                content.points(entries), metadata=[("Seq", seq)],
                                arrival_ns=arrival_ns))  # fmt: skip
        return out

    def alert(
        self, tracker: str, array: str, alert: Alert, arrival_ns: int, now_s: float
    ) -> list[Outgoing]:
        """The ``KfAlert`` STRING of one alert message and the array's new STATUS."""
        self.board.apply(tracker, array, alert, now_s)
        where = json.dumps({"tracker": tracker, "array": array}, separators=(",", ":"))
        text = where[:-1] + "," + encode(alert).decode()[1:]
        return [
            Outgoing("STRING", ALERT_DEVICE, alert.t_ns, content.string(text),
                     arrival_ns=arrival_ns, coalesce=False),
            self.status(tracker, array, alert.t_ns, arrival_ns),
        ]  # fmt: skip

    def status(self, tracker: str, array: str, t_ns: int, arrival_ns: int = 0) -> Outgoing:
        """The array's STATUS now."""
        names = self._stream(tracker, array).names
        value = self.board.status(tracker, array)
        return Outgoing("STATUS", names.status, t_ns, content.status(value), arrival_ns=arrival_ns)
