"""Which raw frames a stream accepts: the checks that need no memory of the stream.

``check_frame`` turns a decoded RawFrame into measurements or raises
``FrameRejectedError`` with its ``kf_frames_rejected_total`` reason; the limits here are
the contract's (docs/protocol.md). The rules that compare a frame with the stream's last
one (seq, t_ns, resync) live with the stream's state in ``pipeline.py``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from .wire import PROTOCOL_VERSION, RawFrame, RejectReason

FloatArray = NDArray[np.float64]

#: Coordinates beyond this are not a tracker's measurement (mm, any axis).
MAX_ABS_COORD_MM = 10_000.0
#: More fiducials than this in a frame, or in one stream, is not a surgical array.
MAX_FIDUCIALS = 64
#: A frame whose capture time runs this much further ahead than its arrival did is a
#: broken clock, not a pause: accepting it would make every later frame "in the past".
MAX_CLOCK_LEAD_S = 60.0
#: The fastest frame rate a seq gap is believed for (frames per second), and a floor.
MAX_FRAME_RATE_HZ = 1000.0
MIN_PLAUSIBLE_GAP = 10_000
#: Consecutive frames, each following the one before, that the sequence rules reject
#: before the service believes them over its memory (a clock stepped back, a seq that
#: jumped): the stream is then taken as restarted. 0.1 s at 200 fps.
RESYNC_FRAMES = 20
_NOT_SEEN = (math.nan, math.nan, math.nan)


class FrameRejectedError(Exception):
    """A frame that fails a check; ``reason`` is a kf_frames_rejected_total label."""

    def __init__(self, reason: RejectReason, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason
        self.detail = detail


class Measurements(NamedTuple):
    """The measurements of an accepted frame, in frame order.

    Attributes:
        ids: fiducial ids.
        z_mm: positions (M, 3), mm, NaN rows for fiducials not seen.
        seen: which rows were seen, M flags.
        all_seen: every row was.
    """

    ids: list[int]
    z_mm: FloatArray
    seen: list[bool]
    all_seen: bool


def check_frame(frame: RawFrame) -> Measurements:
    """Reject frames that are well-formed but impossible; else their measurements.

    Raises:
        FrameRejectedError: ``malformed`` (version) or ``invalid`` (values).
    """
    if frame.v != PROTOCOL_VERSION:
        raise FrameRejectedError("malformed", f"unsupported payload version v={frame.v}")
    if frame.seq < 0:
        raise FrameRejectedError("invalid", f"negative seq {frame.seq}")
    if not frame.fiducials:
        raise FrameRejectedError("invalid", "no fiducials")
    if len(frame.fiducials) > MAX_FIDUCIALS:
        raise FrameRejectedError("invalid", f"{len(frame.fiducials)} fiducials (> {MAX_FIDUCIALS})")
    ids = [f.id for f in frame.fiducials]
    if len(set(ids)) != len(ids):
        raise FrameRejectedError("invalid", f"duplicate fiducial ids in {ids}")
    # Plain floats for a handful of rows: cheaper than the numpy calls they replace.
    limit = MAX_ABS_COORD_MM
    rows: list[tuple[float, float, float]] = []
    seen: list[bool] = []
    bad: list[int] = []
    for fiducial in frame.fiducials:
        xyz = fiducial.xyz
        if xyz is None:
            rows.append(_NOT_SEEN)
            seen.append(False)
            continue
        x, y, z = xyz
        # Chained "<=" rather than ">": NaN and ±inf fail it, as they must.
        if not (-limit <= x <= limit and -limit <= y <= limit and -limit <= z <= limit):
            bad.append(fiducial.id)
        rows.append(xyz)
        seen.append(True)
    if bad:
        raise FrameRejectedError(
            "invalid", f"fiducials {bad}: coordinate non-finite or beyond ±10 m"
        )
    return Measurements(ids, np.array(rows), seen, all(seen))
