"""The core's outputs on fixed streams are the recorded ones, bit for bit.

``tests/reference/core_streams.py`` defines the streams (every ``kf-sim`` scenario,
two seeds, the paper, adaptive and white-jerk models, with and without geometry,
through ``ArrayTracker.step`` and through ``ArrayPipeline``, and the bank alone) and
wrote ``core_digests.json`` from the core before issue 13's restructure. A restructure
that changes no output leaves every digest as it is.
"""

from __future__ import annotations

import pytest

from tests.reference import core_streams

RECORDED = core_streams.load()
STREAMS = core_streams.streams()
_SCENARIOS: dict[tuple[str, int], core_streams.Scenario] = {}


def test_every_stream_was_recorded() -> None:
    assert sorted(RECORDED) == sorted(stream.key for stream in STREAMS)


@pytest.mark.parametrize("stream", STREAMS, ids=[stream.key for stream in STREAMS])
def test_outputs_are_the_recorded_ones(stream: core_streams.Stream) -> None:
    chunks = core_streams.run(stream, _SCENARIOS)
    recorded = RECORDED[stream.key]
    assert len(chunks) == len(recorded)
    first = next((i for i, (a, b) in enumerate(zip(chunks, recorded, strict=True)) if a != b), None)
    frames = core_streams.CHUNK
    assert first is None, f"differs from frame {first * frames} (chunk of {frames} frames)"
