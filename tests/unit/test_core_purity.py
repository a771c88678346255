"""The numeric core is pure: numpy and the standard library, no I/O, no clock."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

CORE = Path(__file__).resolve().parents[2] / "service" / "core"
#: Modules a core file may import (relative imports of the core itself are fine).
ALLOWED = {"__future__", "dataclasses", "math", "typing", "collections", "enum", "numpy"}


def test_core_loads_no_service_library() -> None:
    code = (
        "import sys, pkgutil, importlib, kf_service.core as c;"
        "[importlib.import_module('kf_service.core.' + m.name)"
        " for m in pkgutil.iter_modules(c.__path__)];"
        "bad = {'zenoh', 'prometheus_client', 'pydantic', 'msgspec', 'yaml', 'logging', 'sqlite3'};"
        "print(sorted(bad & set(sys.modules)))"
    )
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True)
    assert out.stdout.strip() == "[]"


def test_core_sources_import_only_pure_modules() -> None:
    offenders = []
    for path in sorted(CORE.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            offenders += [f"{path.name}: {n}" for n in names if n.split(".")[0] not in ALLOWED]
    assert offenders == []


def test_the_pipeline_loads_neither_the_bus_nor_the_metrics() -> None:
    code = (
        "import sys, kf_service.pipeline, kf_service.assembly;"
        "print(sorted({'zenoh', 'prometheus_client'} & set(sys.modules)))"
    )
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True)
    assert out.stdout.strip() == "[]"
