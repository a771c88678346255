"""Configuration errors name the file and the field, before anything starts."""

from __future__ import annotations

from pathlib import Path

import pytest

from kf_service.config import ConfigError, load_config


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("alerts:\n  missing_after_frame: 3\n", "alerts.missing_after_frame: Extra inputs"),
        ("filter:\n  r_mm2: [0.02, -1, 0.04]\n", "filter.r_mm2.1: Input should be greater"),
        ("filter:\n  model: kalman\n", "filter.model: Input should be"),
        ("metrics:\n  port: 70000\n", "metrics.port: Input should be less"),
        ("alerts:\n  missing_after_frames: 50\n", "alerts: Value error, missing_after_frames"),
        ("alerts: {}\nalerts: {}\n", "key 'alerts' appears twice"),
        ("zenoh:\n  prefix: 'kf/*'\n", "zenoh.prefix: Value error"),
        ("zenoh:\n  config_file: absent.json5\n", "zenoh.config_file: no such file"),
        (
            "arrays:\n  - name: a\n    fiducials: {1: [.nan, 0, 0], 2: [1, 0, 0], 3: [0, 1, 0]}\n",
            "arrays.0.fiducials.1.0: Input should be a finite number",
        ),
        ("arrays:\n  - name: a\n    fiducials: {1: [0, 0, 0], 2: [1, 0, 0]}\n", "at least 3"),
        (
            "arrays:\n  - name: a\n    fiducials: {1: [0, 0, 0], 2: [0, 0, 0.5], 3: [0, 50, 0]}\n",
            "arrays.0.fiducials: Value error, two fiducials are 0.5 mm apart",
        ),
        (
            "arrays:\n  - name: a\n    fiducials: {1: [0, 0, 0], 2: [0, 40, 0], 3: [0, 80.5, 0]}\n",
            "arrays.0.fiducials: Value error, the fiducials lie on one line",
        ),
        (
            "arrays:\n  - name: a/b\n    fiducials: {1: [0, 0, 0], 2: [50, 0, 0], 3: [0, 50, 0]}\n",
            "arrays.0.name: Value error, must be one key chunk",
        ),
        ("alerts:\n  stale_after_s: 1.0e-9\n", "alerts.stale_after_s: Input should be greater"),
        ("- just\n- a list\n", "(top level): must be a mapping"),
    ],
)
def test_each_error_names_the_file_and_the_field(tmp_path: Path, text: str, expected: str) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert str(info.value).startswith(f"{path}: ")
    assert expected in str(info.value)


def test_a_missing_file_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "nowhere.yaml")


def test_the_loaded_config_is_frozen(tmp_path: Path) -> None:
    path = tmp_path / "ok.yaml"
    path.write_text("alerts:\n  lost_after_frames: 80\n")
    loaded = load_config(path)
    assert loaded.service.alerts.lost_after_frames == 80
    with pytest.raises(ValueError, match="frozen"):
        loaded.service.alerts.lost_after_frames = 5  # type: ignore[misc]
