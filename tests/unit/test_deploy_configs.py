"""The shipped configurations say what the code does."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from kf_service.config import ServiceConfig, load_config

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"


def test_or_yaml_states_exactly_the_built_in_defaults() -> None:
    loaded = load_config(DEPLOY / "or.yaml")
    assert loaded.service == ServiceConfig()


def test_or_yaml_comments_every_key_with_its_default() -> None:
    lines = (DEPLOY / "or.yaml").read_text().splitlines()
    for number, line in enumerate(lines):
        key = re.match(r"^\s*([a-z_0-9]+):(.*)$", line)
        if not key or not key.group(2).strip():  # a section header, not a setting
            continue
        comment = []
        for previous in reversed(lines[:number]):
            if not previous.lstrip().startswith("#"):
                break
            comment.append(previous)
        assert comment, f"or.yaml line {number + 1}: {key.group(1)} has no comment"
        assert "Default" in " ".join(comment), f"or.yaml: {key.group(1)} states no default"


def test_paper_yaml_is_exactly_the_paper() -> None:
    f = load_config(DEPLOY / "paper.yaml").service.filter
    assert f.model == "paper" and f.q == 1e-6
    assert f.r_mm2 == pytest.approx((0.15**2, 0.15**2, 0.21**2), rel=1e-12)
    assert f.p0_diag == (1.0, 1.0, 1.0)
    assert not f.gate_on and not f.occlusion_on and not f.fusion_on
