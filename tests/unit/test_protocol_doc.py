"""docs/protocol.md and the code say the same thing.

Every ```json <Type>``` example on the page decodes with the service's own decoder and
uses no field the type lacks; the metric and flag tables list exactly what the code has.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import msgspec
import pytest
from prometheus_client import CollectorRegistry

from kf_service import wire
from kf_service.cli import _parser
from kf_service.telemetry import Metrics

DOC = Path(__file__).resolve().parents[2] / "docs" / "protocol.md"
TEXT = DOC.read_text()
EXAMPLES = re.findall(r"```json (\w+)\n(.*?)```", TEXT, flags=re.S)
TYPES: dict[str, type[msgspec.Struct]] = {
    "RawFrame": wire.RawFrame,
    "FilteredFrame": wire.FilteredFrame,
    "Alert": wire.Alert,
    "ServiceState": wire.ServiceState,
    "ToolDefinition": wire.ToolDefinition,
}


def _unknown_fields(value: object, struct: type) -> list[str]:
    """Field names in ``value`` that ``struct`` (recursively) does not declare."""
    if not (isinstance(value, dict) and isinstance(struct, type)):
        return []
    if not issubclass(struct, msgspec.Struct):
        return []
    hints = msgspec.structs.fields(struct)
    known = {f.name: f.type for f in hints}
    bad = [key for key in value if key not in known]
    for key, item in value.items():
        inner = known.get(key)
        for candidate in _struct_types(inner):
            items = item if isinstance(item, list) else [item]
            for element in items:
                bad += _unknown_fields(element, candidate)
    return bad


def _struct_types(annotation: object) -> list[type]:
    """Struct classes mentioned inside a field's annotation (list[X], X | None)."""
    found: list[type] = []
    if isinstance(annotation, type) and issubclass(annotation, msgspec.Struct):
        found.append(annotation)
    for arg in getattr(annotation, "__args__", ()):
        found += _struct_types(arg)
    return found


def test_the_page_has_an_example_of_every_message() -> None:
    assert {name for name, _ in EXAMPLES} == set(TYPES)


@pytest.mark.parametrize(("name", "body"), EXAMPLES, ids=[n for n, _ in EXAMPLES])
def test_every_example_decodes(name: str, body: str) -> None:
    struct = TYPES[name]
    message = msgspec.json.decode(body.encode(), type=struct)
    assert message.v == wire.PROTOCOL_VERSION
    assert _unknown_fields(json.loads(body), struct) == []
    # and what we encode from it decodes back to the same message
    assert msgspec.json.decode(wire.encode(message), type=struct) == message


def test_metric_table_matches_the_registry() -> None:
    registry = CollectorRegistry()
    Metrics(registry)
    exposed = set()
    for family in registry.collect():
        suffix = "_total" if family.type == "counter" else ""
        exposed.add(family.name + suffix)
    documented = set(re.findall(r"^\| `(kf_\w+)", TEXT, flags=re.M))
    assert documented == exposed


def test_histogram_buckets_match() -> None:
    from kf_service.telemetry import LATENCY_BUCKETS_S

    line = TEXT.split("Histogram buckets (seconds):", 1)[1].split("\n\n", 1)[0]
    scale = {"µs": 1e-6, "ms": 1e-3}
    documented = [float(n) * scale[u] for n, u in re.findall(r"(\d+) (µs|ms)", line)]
    assert documented == pytest.approx(list(LATENCY_BUCKETS_S), rel=1e-12)


def test_flag_table_matches_the_command_line() -> None:
    parser = _parser()
    flags = {
        option
        for action in parser._actions
        for option in action.option_strings
        if option.startswith("--") and option not in ("--help", "--version")
    }
    section = TEXT.split("## Command line", 1)[1].split("## Changelog", 1)[0]
    documented = set(re.findall(r"^\| `(--[\w-]+)", section, flags=re.M))
    assert documented == flags


def test_rejection_reasons_and_alert_kinds_match() -> None:
    from kf_service.telemetry import ALERT_KINDS, REJECT_REASONS

    reasons = set(re.findall(r"^\| `(\w+)` \| (?:not JSON|well-formed|`seq`)", TEXT, flags=re.M))
    assert reasons == set(REJECT_REASONS)
    kinds = set(re.findall(r"^\| `(\w+)` \| (?:fiducial|array) \|", TEXT, flags=re.M))
    assert kinds == set(ALERT_KINDS) == set(wire.AlertKind.__args__)
