"""Which (tracker, array) streams the bridge serves, and under which device names.

A stream is served when its tracker was chosen (``--tracker``, default all) and its
device names (``naming.DeviceNames``) are not already another stream's: two trackers
with an array of the same name would otherwise overwrite each other's nodes in Slicer.
The first stream heard keeps the names; a later one is refused and logged once.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

from .naming import DeviceNames

log = logging.getLogger("kf_igtl")
Stream = tuple[str, str]


@dataclass
class StreamGate:
    """Decides, once per stream, whether it is bridged.

    Args:
        trackers: the trackers to bridge (empty: all).
    """

    trackers: frozenset[str] = frozenset()
    _served: set[Stream] = field(default_factory=set)
    _refused: set[Stream] = field(default_factory=set)
    _owners: dict[str, Stream] = field(default_factory=dict)

    def admits(self, stream: Stream) -> bool:
        """Whether ``stream``'s messages are bridged (decided at its first message)."""
        if stream in self._served:
            return True
        if stream in self._refused:
            return False
        tracker, array = stream
        if self.trackers and tracker not in self.trackers:
            self._refused.add(stream)
            return False
        names = DeviceNames.of(array)
        owner = self._owners.get(names.transform)
        if owner is not None:
            log.warning("not bridging %s/%s: its device names (%s...) are those of %s/%s; "
                        "run one kf-igtl per tracker (--tracker) or rename the array",
                        tracker, array, names.transform, *owner)  # fmt: skip
            self._refused.add(stream)
            return False
        self._owners[names.transform] = stream
        self._served.add(stream)
        log.info("bridging %s/%s as %s, %s, %s", tracker, array,
                 names.transform, names.fiducials, names.status)  # fmt: skip
        return True

    def served(self, stream: Stream) -> bool:
        """Whether ``stream`` was admitted (without deciding it now)."""
        return stream in self._served
