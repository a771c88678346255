"""The paper's Table 1 reproduction (``benchmarks/paper_table.py``) keeps its findings.

These are the claims ``docs/method.md`` makes from the script, checked on fewer seeds
than the documented run (20 rather than 100) so that they stay cheap.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "paper_table.py"


@pytest.fixture(scope="module")
def paper_table() -> ModuleType:
    spec = importlib.util.spec_from_file_location("paper_table", SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def stats(paper_table: ModuleType) -> dict[str, object]:
    result: dict[str, object] = paper_table.compute(n_seeds=20, first_seed=0)
    return result


def medians(stats: dict[str, object], reading: str, measure: str = "mse") -> np.ndarray:
    section = stats[reading]
    assert isinstance(section, dict)
    return np.asarray(section[measure]["median"])  # (4 fiducials, 3 axes)


def test_raw_error_is_the_noise_read_as_standard_deviations(stats: dict[str, object]) -> None:
    raw = medians(stats, "raw")
    np.testing.assert_allclose(raw[:, :2], 0.15**2, rtol=0.08)
    np.testing.assert_allclose(raw[:, 2], 0.21**2, rtol=0.08)


def test_matching_reading_reproduces_the_papers_kf_column(stats: dict[str, object]) -> None:
    kf = medians(stats, "matching")
    assert np.all((kf[:, :2] > 3e-4) & (kf[:, :2] < 6e-4)), kf  # ≈ 4e-4 mm² in x, y
    assert np.all((kf[:, 2] > 6e-4) & (kf[:, 2] < 1.1e-3)), kf  # ≈ 8e-4 mm² in z
    matching = stats["matching"]
    assert isinstance(matching, dict)
    assert 4.5e-4 < matching["cell_mean_mse_median"] < 7.5e-4  # the paper: 5.35e-4


def test_literal_reading_is_five_times_the_paper(stats: dict[str, object]) -> None:
    literal = stats["literal"]
    assert isinstance(literal, dict)
    assert 2.5e-3 < literal["cell_mean_mse_median"] < 3.4e-3
    # No cell of the literal reading comes near the paper's largest KF value (9.46e-4).
    assert medians(stats, "literal").min() > 2e-3


def test_markdown_table_has_every_cell(paper_table: ModuleType, stats: dict[str, object]) -> None:
    text = paper_table.markdown(stats)
    for fiducial in range(1, 5):
        for axis in "XYZ":
            assert text.count(f"| {fiducial} {axis} |") == 2  # MSE and error variance
    assert "5.35e-04" in text  # the paper's mean KF MSE over the 12 cells
