"""The README's two commands are the ones CI and the package really have."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
README = (ROOT / "README.md").read_text()


def _shell_blocks(text: str) -> list[str]:
    return [block.strip() for block in re.findall(r"```sh\n(.*?)```", text, flags=re.S)]


def test_ci_runs_the_readme_test_command() -> None:
    ci = (ROOT / ".ci" / "run").read_text()
    found = re.search(r"^test_command='(.*)'$", ci, flags=re.M)
    assert found is not None, ".ci/run no longer names its test command"
    assert found.group(1) in _shell_blocks(README)


def test_the_run_command_names_an_installed_script() -> None:
    # (no tomllib: the package supports Python 3.10)
    section = (ROOT / "pyproject.toml").read_text().split("[project.scripts]", 1)[1]
    scripts = re.findall(r"^(kf-[a-z]+) = ", section.split("\n[", 1)[0], flags=re.M)
    first = _shell_blocks(README)[0]
    used = re.findall(r"\.venv/bin/(kf-[a-z]+)", first)
    assert used, first
    assert set(used) <= set(scripts)
