"""OpenIGTLink device names of a (tracker, array), following PLUS's conventions.

PLUS names a transform ``<Tool>To<Reference>`` (``StylusToTracker``) and Slicer splits
such names at ``To`` followed by a capital letter, so a frame name starts with a capital
and never contains that pattern. A device name is at most 20 ASCII characters, and the
longest suffix here, ``ToTracker`` or ``Fiducials``, is 9, which leaves 11 for the array.

``femur`` becomes ``Femur``: ``FemurToTracker``, ``FemurFiducials``, ``FemurStatus``.
Characters other than ASCII letters and digits are left out, ``To`` before a capital is
written ``to``, and a name longer than 11 characters keeps its first 7 and four hex digits
of its CRC-32 (``verylongarrayname`` → ``Verylon3f2a``), so that two long names that
share a beginning stay apart.
"""

from __future__ import annotations

import re
import zlib
from dataclasses import dataclass

MAX_FRAME_NAME = 11
_PLUS_SPLIT = re.compile(r"To(?=[A-Z])")


def frame_name(array: str) -> str:
    """The PLUS-style frame name of ``array`` (1 to 11 characters, capitalised)."""
    kept = "".join(ch for ch in array if ch.isascii() and ch.isalnum()) or "Array"
    name = _PLUS_SPLIT.sub("to", kept[0].upper() + kept[1:])
    if len(name) > MAX_FRAME_NAME:
        name = f"{name[:7]}{zlib.crc32(array.encode('utf-8')) & 0xFFFF:04x}"
    return name


@dataclass(frozen=True)
class DeviceNames:
    """The three per-array device names and the shared alert name."""

    transform: str
    fiducials: str
    status: str

    @classmethod
    def of(cls, array: str) -> DeviceNames:
        """The names of ``array``'s messages."""
        name = frame_name(array)
        return cls(f"{name}ToTracker", f"{name}Fiducials", f"{name}Status")


#: The STRING every alert is sent as (the alert's JSON names its tracker and array).
ALERT_DEVICE = "KfAlert"
