"""The tool definitions of the simulated arrays, published as a tracker host would.

A tracker knows its tools' marker layout; kf-sim, playing the tracker, publishes each
scenario array's ``ToolDefinition`` on ``{prefix}/geometry/{tracker}/{array}`` before its
first frame, and answers queries there for a service that starts later. The service then
has each array's geometry (pose, occlusion tests, reconstruction) without a line of
YAML (docs/protocol.md, "Tool definitions").
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import partial

from kf_service.transport import Bus
from kf_service.wire import ToolDefinition, ToolFiducial, encode, stream_key

from .scenarios.base import Scenario


def tool_definition(scenario: Scenario) -> ToolDefinition:
    """The scenario's array as a tool definition (ids and positions in its frame, mm)."""
    return ToolDefinition(
        fiducials=[
            ToolFiducial(int(fid), (float(x), float(y), float(z)))
            for fid, (x, y, z) in zip(
                scenario.fiducial_ids.tolist(), scenario.geometry_mm.tolist(), strict=True
            )
        ]
    )


def publish_tools(
    bus: Bus, prefix: str, tracker: str, arrays: Sequence[str], scenarios: Sequence[Scenario]
) -> None:
    """Put each scenario array's definition and answer queries for it."""
    publish_tool_payloads(
        bus,
        prefix,
        {
            (tracker, array): encode(tool_definition(scenario))
            for array, scenario in zip(arrays, scenarios, strict=True)
        },
    )


def publish_tool_payloads(bus: Bus, prefix: str, payloads: dict[tuple[str, str], bytes]) -> None:
    """Put each ``(tracker, array)``'s definition bytes (blocking, so that none is lost
    on a busy link) and answer queries with them for as long as the bus is open."""
    for (tracker, array), payload in payloads.items():
        key = stream_key(prefix, "geometry", tracker, array)
        bus.publisher(key, drop_when_congested=False)(payload)
        bus.queryable(key, partial(bytes, payload))
