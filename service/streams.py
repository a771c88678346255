"""What the worker keeps of each stream: its pipeline, its publisher, its counts."""

from __future__ import annotations

from dataclasses import dataclass

from .assembly import build_tracker
from .config import ArrayConfig, ServiceConfig
from .core import FilterCache
from .pipeline import ArrayPipeline
from .transport import Bus, Publisher


def new_pipeline(
    config: ServiceConfig,
    tracker: str,
    array: str,
    geometry: ArrayConfig | None,
    instance: str,
    cache: FilterCache | None = None,
) -> ArrayPipeline:
    """A new pipeline for ``tracker/array`` with ``geometry`` (from the YAML or the
    tracker's tool definition), or none; its trackers share ``cache`` (one per service
    instance: the start paths' memory budget is the instance's, not each stream's)."""
    # The configuration as this stream sees it: its own geometry, or none.
    seen = config.model_copy(update={"arrays": () if geometry is None else (geometry,)})
    return ArrayPipeline(
        tracker,
        array,
        seen,
        lambda ids: build_tracker(seen, array, ids, cache),
        fixed_ids=list(geometry.fiducials) if geometry is not None else None,
        instance=instance,
    )


class StreamPublisher:
    """A stream's publisher of filtered frames, declared at its first put (a stream whose
    first frame is refused never declares one) and undeclared by ``close`` (a stream
    dropped from the table must not leave its publisher behind)."""

    def __init__(self, bus: Bus, key: str) -> None:
        self._bus = bus
        self._key = key
        self._publisher: Publisher | None = None

    @property
    def open(self) -> bool:
        """Whether a publisher is declared now."""
        return self._publisher is not None

    def __call__(self, payload: bytes) -> None:
        if self._publisher is None:
            self._publisher = self._bus.publisher(self._key)
        self._publisher(payload)

    def close(self) -> None:
        """Undeclare the publisher, if one was declared."""
        if self._publisher is not None:
            self._publisher.close()
            self._publisher = None


@dataclass
class Stream:
    """The worker's state of one (tracker, array) stream.

    Attributes:
        key: its raw key, ``{prefix}/raw/{tracker}/{array}``.
        pipeline: its sequence rules, tracker and alert state.
        publish: its filtered frames' publisher.
        shed_pending: frames shed since the last frame the pipeline accepted: they are
            in its next seq gap, and neither dropped nor absences.
    """

    key: str
    pipeline: ArrayPipeline
    publish: StreamPublisher
    shed_pending: int = 0
