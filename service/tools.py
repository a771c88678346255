"""Which geometry each (tracker, array) uses: the YAML's, else its tracker's definition.

Trackers know their tools (an NDI ROM file, an Atracsys geometry file, a PLUS tool
definition all carry the marker layout), so a tracker host publishes each array's
``ToolDefinition`` on ``{prefix}/geometry/{tracker}/{array}`` and answers queries there.
``ToolBook`` holds what the service heard: a definition is validated exactly as an
``arrays:`` entry of the YAML is (``config.ArrayConfig``: at least three fiducials, 1 mm
apart, not collinear) and refused with the reason otherwise. Where the YAML defines the
array, the YAML wins, and a definition that disagrees with it is noted.

No I/O here: the service hands payloads in and asks which geometry a stream gets.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass
from typing import Literal

import msgspec
from pydantic import ValidationError

from .acceptance import MAX_ABS_COORD_MM, MAX_FIDUCIALS
from .config import ArrayConfig
from .wire import PROTOCOL_VERSION, TOOL_DECODER, ToolDefinition, ToolState

Source = Literal["yaml", "bus", "none"]


@dataclass(frozen=True)
class Heard:
    """What ``ToolBook.offer`` made of a definition.

    Attributes:
        accepted: the definition is valid (it is used unless the YAML defines the array).
        message: for the log: why it was refused, or how it relates to the YAML.
        changed: the geometry a stream of that (tracker, array) uses changed.
    """

    accepted: bool
    message: str
    changed: bool


@dataclass(frozen=True)
class _Entry:
    geometry: ArrayConfig | None
    refused: str | None


class ToolBook:
    """The tool definitions heard on the bus, beside the YAML's arrays.

    Args:
        yaml_arrays: the configuration's ``arrays`` (by array name, for every tracker).
        capacity: definitions kept at most (one per stream the service may track); past
            it, the one heard longest ago makes room.
    """

    def __init__(self, yaml_arrays: tuple[ArrayConfig, ...], capacity: int) -> None:
        self._yaml = {entry.name: entry for entry in yaml_arrays}
        self._capacity = capacity
        self._heard: OrderedDict[tuple[str, str], _Entry] = OrderedDict()

    def offer(self, tracker: str, array: str, payload: bytes) -> Heard:
        """Take the definition ``payload`` (JSON) published for ``tracker/array``."""
        key = (tracker, array)
        before = self.geometry(tracker, array)[0]
        try:
            definition = TOOL_DECODER.decode(payload)
            geometry = _validated(array, definition)
        except (msgspec.DecodeError, ValueError) as exc:
            refused = str(exc)
            previous = self._heard.get(key)
            # A refused definition replaces nothing: a valid earlier one stays in use.
            self._keep(key, _Entry(None if previous is None else previous.geometry, refused))
            return Heard(False, f"definition of {tracker}/{array} refused: {refused}", False)
        yaml = self._yaml.get(array)
        if yaml is not None:
            same = _same_geometry(yaml, geometry)
            note = None if same else "the YAML's arrays entry differs and wins"
            self._keep(key, _Entry(geometry, note))
            message = f"definition of {tracker}/{array} " + (
                "agrees with the YAML" if same else "disagrees with the YAML, which wins"
            )
            return Heard(True, message, False)
        self._keep(key, _Entry(geometry, None))
        # The same tool published again (with float jitter, say) changes nothing.
        changed = before is None or not _same_geometry(before, geometry)
        return Heard(True, f"using the definition of {tracker}/{array}", changed)

    def _keep(self, key: tuple[str, str], entry: _Entry) -> None:
        """Keep ``entry`` as the newest; the one heard longest ago goes past capacity."""
        self._heard[key] = entry
        self._heard.move_to_end(key)
        while len(self._heard) > self._capacity:
            self._heard.popitem(last=False)

    def geometry(self, tracker: str, array: str) -> tuple[ArrayConfig | None, Source]:
        """The geometry ``tracker/array`` uses and where it came from."""
        yaml = self._yaml.get(array)
        if yaml is not None:
            return yaml, "yaml"
        entry = self._heard.get((tracker, array))
        if entry is not None and entry.geometry is not None:
            return entry.geometry, "bus"
        return None, "none"

    def state(self, tracker: str, array: str) -> ToolState:
        """``tracker/array``'s geometry for the state reply."""
        geometry, source = self.geometry(tracker, array)
        entry = self._heard.get((tracker, array))
        return ToolState(
            tracker=tracker,
            array=array,
            source=source,
            fiducial_ids=[] if geometry is None else list(geometry.fiducials),
            refused=None if entry is None else entry.refused,
        )

    def heard(self) -> list[tuple[str, str]]:
        """The (tracker, array) of every definition kept, heard longest ago first."""
        return list(self._heard)


def _validated(array: str, definition: ToolDefinition) -> ArrayConfig:
    """``definition`` as an ``arrays:`` entry named ``array``, validated as the YAML's,
    within the limits of a raw frame (at most ``MAX_FIDUCIALS`` fiducials, coordinates
    within ±``MAX_ABS_COORD_MM``).

    Raises:
        ValueError: with the first reason (pydantic's message, or a limit's).
    """
    if definition.v != PROTOCOL_VERSION:
        raise ValueError(f"unsupported payload version v={definition.v}")
    ids = [f.id for f in definition.fiducials]
    if len(ids) > MAX_FIDUCIALS:
        raise ValueError(f"{len(ids)} fiducials (> {MAX_FIDUCIALS})")
    if len(set(ids)) != len(ids):
        raise ValueError(f"duplicate fiducial ids in {ids}")
    if not all(abs(c) <= MAX_ABS_COORD_MM for f in definition.fiducials for c in f.xyz):
        raise ValueError("a coordinate is non-finite or beyond ±10 m")
    try:
        # Validated under a placeholder name: the array's name is the key's chunk,
        # already a valid one, and may hold characters the YAML's names do not.
        validated = ArrayConfig.model_validate(
            {
                "name": "tool",
                "fiducials": {f.id: f.xyz for f in definition.fiducials},
                "fre_max_mm": definition.fre_max_mm,
            }
        )
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(part) for part in first["loc"]) or "definition"
        raise ValueError(f"{where}: {first['msg']}") from exc
    return validated.model_copy(update={"name": array})


#: Two geometries whose fiducials agree this closely are the same tool, mm.
SAME_GEOMETRY_MM = 1e-3


def _same_geometry(a: ArrayConfig, b: ArrayConfig) -> bool:
    """The same ids at the same places (to ``SAME_GEOMETRY_MM``) and the same limit."""
    if a.fiducials.keys() != b.fiducials.keys() or a.fre_max_mm != b.fre_max_mm:
        return False
    return all(
        math.dist(a.fiducials[fid], b.fiducials[fid]) <= SAME_GEOMETRY_MM for fid in a.fiducials
    )
