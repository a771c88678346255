"""Per-fiducial status codes, shared by the tracker and the array judge."""

from __future__ import annotations

from enum import IntEnum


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
