"""Process-noise models for the constant-acceleration fiducial filter.

Each model gives the per-axis process covariance ``Q`` as a 3×3 block over the
state ``[p, v, a]`` (mm, mm/s, mm/s²) for one step of ``dt_s`` seconds. The
paper's 9×9 ``Q`` is block-diagonal with three equal blocks, so one block is
the whole story.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

Float64Array = NDArray[np.float64]


class ProcessNoise(Protocol):
    """A process-noise model: ``q_block(dt_s)`` is the 3×3 Q of one axis."""

    def q_block(self, dt_s: float) -> Float64Array:
        """Return Q for one axis over a step of ``dt_s`` seconds, shape (3, 3)."""
        ...


@dataclass(frozen=True)
class PaperNoise:
    """The paper's model: ``Q = q·I`` regardless of ``dt``.

    ``q`` is the per-state variance (mm², (mm/s)², (mm/s²)², all the same number
    as printed in the paper). Our reading of the paper is ``q = 1e-6``; see
    ``docs/method.md``.
    """

    q: float

    def q_block(self, dt_s: float) -> Float64Array:
        # Q = q·I (the paper: "covariance of zero-mean Gaussian noise").
        return self.q * np.eye(3)


@dataclass(frozen=True)
class WhiteJerkNoise:
    """Discretised continuous white-jerk noise with spectral density ``q_j`` (mm²/s⁵).

    ``Q = q_j · ∫₀^dt Φ(τ) G Gᵀ Φ(τ)ᵀ dτ`` with ``G = [0, 0, 1]ᵀ``, which gives the
    familiar block of powers of ``dt`` below. Unlike the paper's ``q·I`` it scales
    with the frame interval, so a dropped frame widens the covariance correctly.
    """

    q_j: float

    def q_block(self, dt_s: float) -> Float64Array:
        dt = dt_s
        return self.q_j * np.array(
            [
                [dt**5 / 20.0, dt**4 / 8.0, dt**3 / 6.0],
                [dt**4 / 8.0, dt**3 / 3.0, dt**2 / 2.0],
                [dt**3 / 6.0, dt**2 / 2.0, dt],
            ]
        )


def transition_block(dt_s: float) -> Float64Array:
    """The paper's constant-acceleration transition for one axis, shape (3, 3)."""
    dt = dt_s
    # t_k = t_{k-1} + v·dt + ½·a·dt²;  v_k = v_{k-1} + a·dt;  a_k = a_{k-1}
    return np.array([[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
