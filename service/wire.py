"""The wire contract: message types, their codecs and the key expressions.

Everything a tracker host, a navigation UI or a client needs to speak to kf-service
is here and in ``docs/protocol.md`` (the two are kept equal by a test). Messages are
JSON, encoded and decoded by msgspec codecs built once at import. Unknown fields are
ignored on decode and every field added after version 1 carries a default, so older
and newer peers keep understanding each other.
"""

from __future__ import annotations

from typing import Literal, get_args

import msgspec

#: The payload version this module writes and the only one it accepts.
PROTOCOL_VERSION = 1
ENCODING = "application/json"
DEFAULT_PREFIX = "kf"

Status = Literal["init", "tracking", "coasting", "rejected", "reconstructed", "lost"]
Severity = Literal["info", "warning", "critical"]
AlertKind = Literal["missing", "lost", "stale", "occluded", "geometry", "overload"]
#: Why a raw frame was rejected: the label values of ``kf_frames_rejected_total``.
RejectReason = Literal["malformed", "invalid", "duplicate", "out_of_order"]
STREAMS = ("raw", "truth", "filtered", "alerts")

# The enumerations as tuples, for the metrics' label values and the pipeline's tables:
# one source, the Literals above.
STATUSES: tuple[Status, ...] = get_args(Status)
ALERT_KINDS: tuple[AlertKind, ...] = get_args(AlertKind)
REJECT_REASONS: tuple[RejectReason, ...] = get_args(RejectReason)

#: The severity of each alert kind (docs/protocol.md's table).
SEVERITY: dict[AlertKind, Severity] = {
    "missing": "warning",
    "lost": "critical",
    "stale": "critical",
    "occluded": "warning",
    "geometry": "warning",
    "overload": "warning",
}
#: Longest key chunk ({tracker}, {array}) the service accepts, characters.
MAX_KEY_CHUNK = 64


class RawFiducial(msgspec.Struct, frozen=True):
    """One fiducial of a raw frame: ``xyz`` in mm (tracker frame), or None if not seen."""

    id: int
    xyz: tuple[float, float, float] | None = None


class RawFrame(msgspec.Struct, frozen=True):
    """One camera frame of one array, from the tracker host (also the shape of truth).

    ``seq`` counts frames of this array (+1 per frame); ``t_ns`` is the capture time in
    ns since the Unix epoch on the tracker's clock.
    """

    seq: int
    t_ns: int
    fiducials: list[RawFiducial]
    v: int = PROTOCOL_VERSION


class FilteredFiducial(msgspec.Struct, frozen=True):
    """One filtered fiducial: position (mm), velocity (mm/s), 1-σ per axis (mm)."""

    id: int
    xyz: tuple[float, float, float] | None
    vel: tuple[float, float, float] | None
    std: tuple[float, float, float] | None
    status: Status
    nis: float | None = None


class Pose(msgspec.Struct, frozen=True):
    """The array's rigid pose: ``p_tracker = R · p_array + t``.

    ``R`` is row-major (9 numbers), ``t`` in mm, ``fre_mm`` the RMS fit residual of the
    fiducials used.
    """

    R: tuple[float, float, float, float, float, float, float, float, float]
    t: tuple[float, float, float]
    fre_mm: float
    fiducials_used: list[int]


class OwnEstimate(msgspec.Struct, frozen=True):
    """One fiducial's own estimate (its filter, or its reconstruction from the pose),
    published beside the fused one where the rigid fusion runs: position and 1-σ per
    axis, mm; None where the fiducial is lost."""

    id: int
    xyz: tuple[float, float, float] | None
    std: tuple[float, float, float] | None


class FilteredFrame(msgspec.Struct, frozen=True):
    """The service's answer to one accepted RawFrame (same ``seq`` and ``t_ns``)."""

    seq: int
    t_ns: int
    t_pub_ns: int
    fiducials: list[FilteredFiducial]
    pose: Pose | None = None
    v: int = PROTOCOL_VERSION
    #: The service instance that published it (added in v1, so "" from older services).
    instance: str = ""
    #: The stream's filters began anew with this frame (its first from this instance: a
    #: start, a takeover by a standby, a tracker restart, a new tool definition); added
    #: in v1.
    restarted: bool = False
    #: With the rigid fusion on this frame, every fiducial's own estimate, in the order
    #: of ``fiducials`` (whose ``xyz`` are then the fused pose's placements, but a
    #: covered fiducial's); None otherwise (added in v1).
    own: list[OwnEstimate] | None = None


class Alert(msgspec.Struct, frozen=True):
    """An edge-triggered alert: one message when raised (``active``), one when cleared.

    While active it is published again every ``alerts.repeat_s`` with ``repeat`` true,
    so that a UI that missed the edge converges without asking.
    """

    seq: int
    t_ns: int
    kind: AlertKind
    active: bool
    fiducial: int | None = None
    severity: Severity = "warning"
    value: float | None = None
    message: str = ""
    v: int = PROTOCOL_VERSION
    #: The service instance that published it (added in v1, so "" from older services).
    instance: str = ""
    #: A repetition of an active alert, not a new edge (added in v1).
    repeat: bool = False


class ToolFiducial(msgspec.Struct, frozen=True):
    """One fiducial of a tool definition: its id and position in the array's frame, mm."""

    id: int
    xyz: tuple[float, float, float]


class ToolDefinition(msgspec.Struct, frozen=True):
    """A surgical array's geometry as its tracker knows it (from an NDI ROM file, an
    Atracsys geometry file, a PLUS tool definition), on ``{prefix}/geometry/{tracker}/{array}``.

    ``fre_max_mm`` is the fit residual above which ``geometry`` is raised.
    """

    fiducials: list[ToolFiducial]
    fre_max_mm: float = 0.5
    v: int = PROTOCOL_VERSION


class ToolState(msgspec.Struct, frozen=True):
    """Which geometry a (tracker, array) uses, and where it came from (state reply).

    ``source``: ``yaml`` (the service's configuration), ``bus`` (the tracker's
    definition) or ``none``; ``refused``: why the tracker's last definition was refused
    (or overridden by the YAML), else None.
    """

    tracker: str
    array: str
    source: Literal["yaml", "bus", "none"]
    fiducial_ids: list[int]
    refused: str | None = None


class FiducialState(msgspec.Struct, frozen=True):
    """One fiducial's status in the service's state reply."""

    id: int
    status: Status


class ArrayState(msgspec.Struct, frozen=True):
    """One tracked (tracker, array) in the service's state reply."""

    tracker: str
    array: str
    last_seq: int
    last_t_ns: int
    fiducials: list[FiducialState]


class ActiveAlert(msgspec.Struct, frozen=True):
    """An alert that is raised now, with where it was published."""

    tracker: str
    array: str
    alert: Alert


class ServiceState(msgspec.Struct, frozen=True):
    """The reply of ``{prefix}/service/{instance}/state``."""

    version: str
    instance: str
    uptime_s: float
    config_digest: str
    arrays: list[ArrayState]
    active_alerts: list[ActiveAlert]
    v: int = PROTOCOL_VERSION
    #: Streams tracked, of which ``arrays`` lists at most ``limits.state_max_arrays``
    #: (added in v1; 0 from older services, whose lists were complete).
    arrays_total: int = 0
    #: The tool definitions heard on the bus, and the geometry each listed array uses
    #: (added in v1), at most ``limits.state_max_arrays`` of them.
    tools: list[ToolState] = []
    #: The streams this instance serves, ``K/N`` (added in v1).
    shard: str = "0/1"
    #: ``active`` while it serves them, ``standby`` while another instance does.
    role: Literal["active", "standby"] = "active"
    #: When it began serving (ns since the epoch; its filters began anew then), or None.
    serving_since_ns: int | None = None


# -- codecs, built once ------------------------------------------------------------------

ENCODER = msgspec.json.Encoder()
RAW_DECODER = msgspec.json.Decoder(RawFrame)
FILTERED_DECODER = msgspec.json.Decoder(FilteredFrame)
ALERT_DECODER = msgspec.json.Decoder(Alert)
STATE_DECODER = msgspec.json.Decoder(ServiceState)
TOOL_DECODER = msgspec.json.Decoder(ToolDefinition)


def encode(message: msgspec.Struct) -> bytes:
    """JSON bytes of any contract message."""
    return ENCODER.encode(message)


# -- key expressions -----------------------------------------------------------------------


class KeyExpressionError(ValueError):
    """A key expression that does not have the contract's shape."""


def stream_key(prefix: str, stream: str, tracker: str, array: str) -> str:
    """``{prefix}/{stream}/{tracker}/{array}`` for stream in raw, truth, filtered, alerts,
    geometry."""
    return f"{prefix}/{stream}/{tracker}/{array}"


def fiducial_alert_key(prefix: str, tracker: str, array: str, fiducial: int) -> str:
    """``{prefix}/alerts/{tracker}/{array}/{fiducial}``."""
    return f"{prefix}/alerts/{tracker}/{array}/{fiducial}"


def alert_key(prefix: str, tracker: str, array: str, fiducial: int | None) -> str:
    """The key an alert is published on: per fiducial, or array-level when None."""
    if fiducial is None:
        return stream_key(prefix, "alerts", tracker, array)
    return fiducial_alert_key(prefix, tracker, array, fiducial)


def liveliness_key(prefix: str, instance: str) -> str:
    """``{prefix}/service/{instance}``: the service's liveliness token."""
    return f"{prefix}/service/{instance}"


def state_key(prefix: str, instance: str) -> str:
    """``{prefix}/service/{instance}/state``: the queryable answering ServiceState."""
    return f"{prefix}/service/{instance}/state"


def parse_stream_key(prefix: str, stream: str, key: str) -> tuple[str, str]:
    """``(tracker, array)`` of ``{prefix}/{stream}/{tracker}/{array}``.

    Raises:
        KeyExpressionError: the key has another depth, does not start with prefix/stream,
            or a chunk is a wildcard (``*``, ``**``, ``$*``): a put on ``kf/raw/*/femur``
            reaches the service's subscriber, and must not become a stream whose
            output every ``femur`` subscriber would receive; or a chunk is longer than
            ``MAX_KEY_CHUNK``.
    """
    head = f"{prefix}/{stream}/"
    if not key.startswith(head):
        raise KeyExpressionError(f"key {key[:200]!r} is not under {head}")
    parts = key[len(head) :].split("/")
    if len(parts) != 2 or not all(parts):
        raise KeyExpressionError(f"key {key[:200]!r} must be {head}{{tracker}}/{{array}}")
    if "*" in key or "$" in key:
        raise KeyExpressionError(f"key {key!r} has a wildcard: name one tracker and one array")
    if len(parts[0]) > MAX_KEY_CHUNK or len(parts[1]) > MAX_KEY_CHUNK:
        raise KeyExpressionError(f"key {key[:100]!r}...: a chunk over {MAX_KEY_CHUNK} characters")
    return parts[0], parts[1]
