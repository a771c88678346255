"""Tool definitions from the bus: validated as the YAML's arrays are; the YAML wins."""

from __future__ import annotations

from kf_service.config import ArrayConfig
from kf_service.tools import ToolBook
from kf_service.wire import ToolDefinition, ToolFiducial, encode

PAPER = {1: (-157.5, 157.5, 0.0), 2: (192.5, -172.5, 0.0), 3: (72.5, -152.5, 0.0),
         4: (92.5, -132.5, 0.0)}  # fmt: skip


def definition(points: dict[int, tuple[float, float, float]], fre_max_mm: float = 0.5) -> bytes:
    return encode(
        ToolDefinition([ToolFiducial(i, xyz) for i, xyz in points.items()], fre_max_mm)
    )


def test_a_valid_definition_gives_its_array_a_geometry() -> None:
    book = ToolBook((), capacity=8)
    assert book.geometry("cam0", "femur") == (None, "none")
    heard = book.offer("cam0", "femur", definition(PAPER, 0.4))
    assert heard.accepted and heard.changed
    geometry, source = book.geometry("cam0", "femur")
    assert source == "bus" and geometry is not None
    assert geometry.fiducials == PAPER and geometry.fre_max_mm == 0.4
    # Only that tracker's array: another tracker's femur is another tool.
    assert book.geometry("cam1", "femur") == (None, "none")
    # The same definition again changes nothing.
    assert not book.offer("cam0", "femur", definition(PAPER, 0.4)).changed
    state = book.state("cam0", "femur")
    assert (state.source, state.fiducial_ids, state.refused) == ("bus", [1, 2, 3, 4], None)


def test_bad_definitions_are_refused_with_the_reason_and_change_nothing() -> None:
    book = ToolBook((), capacity=8)
    book.offer("cam0", "femur", definition(PAPER))
    cases = {
        b"not json": "JSON",
        definition({1: (0.0, 0.0, 0.0), 2: (10.0, 0.0, 0.0), 3: (20.0, 0.0, 0.0)}): "one line",
        definition({1: (0.0, 0.0, 0.0), 2: (0.5, 0.0, 0.0), 3: (0.0, 9.0, 0.0)}): "apart",
        definition({1: (0.0, 0.0, 0.0), 2: (10.0, 0.0, 0.0)}): "at least 3",
        definition(PAPER, fre_max_mm=-1.0): "fre_max_mm",
        encode(ToolDefinition([ToolFiducial(1, (0.0, 0.0, 0.0)), ToolFiducial(1, (5.0, 0, 0)),
                               ToolFiducial(2, (0.0, 9.0, 0.0))])): "duplicate",
    }  # fmt: skip
    for payload, reason in cases.items():
        heard = book.offer("cam0", "femur", payload)
        assert not heard.accepted and not heard.changed, reason
        assert reason in heard.message, (reason, heard.message)
        refused = book.state("cam0", "femur").refused
        assert refused is not None and reason in refused
    # The refused ones never replaced the good geometry.
    geometry, source = book.geometry("cam0", "femur")
    assert source == "bus" and geometry is not None and geometry.fiducials == PAPER


def test_the_yaml_wins_and_a_disagreement_is_noted() -> None:
    yaml = ArrayConfig(name="femur", fiducials=PAPER)
    book = ToolBook((yaml,), capacity=8)
    agrees = book.offer("cam0", "femur", definition(PAPER))
    assert agrees.accepted and not agrees.changed and "agrees" in agrees.message
    moved = {**PAPER, 4: (92.5, -132.5, 3.0)}
    disagrees = book.offer("cam0", "femur", definition(moved))
    assert disagrees.accepted and not disagrees.changed and "YAML, which wins" in disagrees.message
    assert book.geometry("cam0", "femur") == (yaml, "yaml")
    assert book.state("cam0", "femur").refused == "the YAML's arrays entry differs and wins"


def test_the_book_is_bounded_and_the_oldest_makes_room() -> None:
    book = ToolBook((), capacity=2)
    for name in ("a", "b"):
        assert book.offer("cam0", name, definition(PAPER)).accepted
    book.offer("cam0", "a", definition(PAPER))  # a heard again: b is now the oldest
    assert book.offer("cam0", "c", definition(PAPER)).accepted
    assert book.heard() == [("cam0", "a"), ("cam0", "c")]
    assert book.geometry("cam0", "b") == (None, "none")


def test_definitions_keep_within_a_raw_frames_limits() -> None:
    book = ToolBook((), capacity=8)
    many = {i: (float(i), float(i * i % 97), float(i % 7)) for i in range(1, 66)}
    assert "65 fiducials (> 64)" in book.offer("cam0", "big", definition(many)).message
    far = {**PAPER, 4: (92.5, -132.5, 1e200)}
    assert "beyond" in book.offer("cam0", "far", definition(far)).message
    v2 = encode(ToolDefinition([ToolFiducial(i, xyz) for i, xyz in PAPER.items()], v=2))
    assert "version" in book.offer("cam0", "v2", v2).message
    # Any key chunk names an array, as raw keys do (not only the YAML's characters).
    assert book.offer("cam0", "fémur:1", definition(PAPER)).accepted
    geometry, _ = book.geometry("cam0", "fémur:1")
    assert geometry is not None and geometry.name == "fémur:1"


def test_the_same_tool_again_within_float_jitter_changes_nothing() -> None:
    book = ToolBook((), capacity=8)
    assert book.offer("cam0", "femur", definition(PAPER)).changed
    jitter = {i: (x + 1e-9, y, z) for i, (x, y, z) in PAPER.items()}
    assert not book.offer("cam0", "femur", definition(jitter)).changed
    moved = {**PAPER, 1: (-157.5, 157.5, 2.0)}
    assert book.offer("cam0", "femur", definition(moved)).changed
