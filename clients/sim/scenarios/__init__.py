"""Simulator scenarios: pure generators of raw positions and truth (numpy arrays).

Each module has ``generate(seed=..., **options) -> Scenario``; tests and benchmarks
call them directly, ``kf-sim`` publishes what they return.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable

from .base import PAPER_NOISE_STD_MM, Scenario

NAMES = ("paper", "static", "motion", "occlusion", "dropout", "fast", "drift")


def generator(name: str) -> Callable[..., Scenario]:
    """The ``generate`` function of scenario ``name``."""
    if name not in NAMES:
        raise ValueError(f"unknown scenario {name!r}; choose from {', '.join(NAMES)}")
    module = importlib.import_module(f"{__name__}.{name}")
    generate: Callable[..., Scenario] = module.generate
    return generate


__all__ = ["NAMES", "PAPER_NOISE_STD_MM", "Scenario", "generator"]
