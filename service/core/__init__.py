"""The pure numeric heart of kf-service: numpy and the standard library only.

No Zenoh, no clock, no logging, no configuration library: time and parameters come
in as arguments, so everything here is tested frame by frame without I/O.
"""

from .cache import FilterCache
from .kalman import FilterBank, StepResult
from .noise import PaperNoise, ProcessNoise, WhiteJerkNoise, transition_block

__all__ = [
    "FilterBank",
    "FilterCache",
    "PaperNoise",
    "ProcessNoise",
    "StepResult",
    "WhiteJerkNoise",
    "transition_block",
]
