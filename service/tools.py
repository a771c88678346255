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
from dataclasses import dataclass
from typing import Literal

import msgspec
from pydantic import ValidationError

from .config import ArrayConfig
from .wire import TOOL_DECODER, ToolDefinition, ToolState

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
        capacity: definitions kept at most (one per stream the service may track).
    """

    def __init__(self, yaml_arrays: tuple[ArrayConfig, ...], capacity: int) -> None:
        self._yaml = {entry.name: entry for entry in yaml_arrays}
        self._capacity = capacity
        self._heard: dict[tuple[str, str], _Entry] = {}

    def offer(self, tracker: str, array: str, payload: bytes) -> Heard:
        """Take the definition ``payload`` (JSON) published for ``tracker/array``."""
        key = (tracker, array)
        before = self.geometry(tracker, array)
        try:
            definition = TOOL_DECODER.decode(payload)
            geometry = _validated(array, definition)
        except (msgspec.DecodeError, ValueError) as exc:
            refused = str(exc)
            previous = self._heard.get(key)
            if previous is not None or len(self._heard) < self._capacity:
                # A refused definition replaces nothing: a valid earlier one stays in use.
                kept = None if previous is None else previous.geometry
                self._heard[key] = _Entry(kept, refused)
            return Heard(False, f"definition of {tracker}/{array} refused: {refused}", False)
        if key not in self._heard and len(self._heard) >= self._capacity:
            return Heard(False, f"definition of {tracker}/{array} refused: too many", False)
        yaml = self._yaml.get(array)
        if yaml is not None:
            same = _same_geometry(yaml, geometry)
            note = None if same else "the YAML's arrays entry differs and wins"
            self._heard[key] = _Entry(geometry, note)
            message = f"definition of {tracker}/{array} " + (
                "agrees with the YAML" if same else "disagrees with the YAML, which wins"
            )
            return Heard(True, message, False)
        self._heard[key] = _Entry(geometry, None)
        changed = before[0] != geometry
        return Heard(True, f"using the definition of {tracker}/{array}", changed)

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
        """The (tracker, array) of every definition heard, in the order first heard."""
        return list(self._heard)


def _validated(array: str, definition: ToolDefinition) -> ArrayConfig:
    """``definition`` as an ``arrays:`` entry named ``array``, validated as the YAML's.

    Raises:
        ValueError: with the first reason (pydantic's message, or a duplicate id).
    """
    ids = [f.id for f in definition.fiducials]
    if len(set(ids)) != len(ids):
        raise ValueError(f"duplicate fiducial ids in {ids}")
    try:
        return ArrayConfig.model_validate(
            {
                "name": array,
                "fiducials": {f.id: f.xyz for f in definition.fiducials},
                "fre_max_mm": definition.fre_max_mm,
            }
        )
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(part) for part in first["loc"]) or "definition"
        raise ValueError(f"{where}: {first['msg']}") from exc


#: Two geometries whose fiducials agree this closely are the same tool, mm.
SAME_GEOMETRY_MM = 1e-3


def _same_geometry(a: ArrayConfig, b: ArrayConfig) -> bool:
    """The same ids at the same places (to ``SAME_GEOMETRY_MM``) and the same limit."""
    if a.fiducials.keys() != b.fiducials.keys() or a.fre_max_mm != b.fre_max_mm:
        return False
    return all(
        math.dist(a.fiducials[fid], b.fiducials[fid]) <= SAME_GEOMETRY_MM for fid in a.fiducials
    )
