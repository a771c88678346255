"""Per-fiducial status codes, shared by the tracker and the array judge."""

from __future__ import annotations

from enum import IntEnum

import numpy as np
from numpy.typing import NDArray


class FiducialStatus(IntEnum):
    """Per-fiducial status codes; the wire names are the lower-case member names."""

    INIT = 0
    TRACKING = 1
    COASTING = 2
    REJECTED = 3
    RECONSTRUCTED = 4
    LOST = 5


# Plain ints for per-frame status arrays (an IntEnum member lookup costs more per frame).
INIT = int(FiducialStatus.INIT)
TRACKING = int(FiducialStatus.TRACKING)
COASTING = int(FiducialStatus.COASTING)
REJECTED = int(FiducialStatus.REJECTED)
RECONSTRUCTED = int(FiducialStatus.RECONSTRUCTED)
LOST = int(FiducialStatus.LOST)


def status_codes(
    live: list[bool], rejected: list[bool], started: list[bool], updated: list[bool]
) -> NDArray[np.int8]:
    """Each fiducial's code, (N,), from its masks (N bools each), in the codes'
    precedence: lost (no filter), then rejected, then init (started on this frame),
    then tracking (updated), else coasting."""
    return np.array(
        [
            LOST
            if not alive
            else REJECTED
            if spike
            else INIT
            if start
            else TRACKING
            if took
            else COASTING
            for alive, spike, start, took in zip(live, rejected, started, updated, strict=True)
        ],
        dtype=np.int8,
    )
