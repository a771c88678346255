"""What a filter bank expects to measure next: the spike gate's prediction.

``predict(bank, dt_s)`` is the prior ``p⁻ = H·A·x`` and its innovation variance
``S = H·A·P·Aᵀ·Hᵀ + Q₀₀ + R`` per fiducial and axis, without changing the bank; the
spike gate (``tracker.ArrayTracker``) judges each measurement by it. When the interval
is timing jitter of the bank's reference interval (``FilterBank.is_jitter``) the state
moves by the interval itself and the covariance by the reference, as the bank's own
step does, so the prediction is the step's innovation exactly (a unit test checks it).

Units: mm, mm², s.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from .kalman import FilterBank
from .noise import ProcessNoise

FloatArray = NDArray[np.float64]


class Prior(NamedTuple):
    """One bank's prediction for the coming frame, per fiducial.

    Attributes:
        position_mm: ``H·A·x``, (N, 3); NaN for uninitialised filters.
        var_mm2: innovation variance ``S = H·P⁻·Hᵀ + R`` per axis, (N, 3).
    """

    position_mm: FloatArray
    var_mm2: FloatArray


def predict(bank: FilterBank, dt_s: float) -> Prior:
    """What ``bank`` expects to measure after ``dt_s`` seconds (no state is changed)."""
    dt_cov = _covariance_interval(bank, dt_s)
    # p⁻ = H A x
    position = bank.x @ _first_row_of_a(dt_s)
    return Prior(position, _innovation_var(bank, dt_cov, _first_row_of_a(dt_cov)))


def _covariance_interval(bank: FilterBank, dt_s: float) -> float:
    """The interval ``bank``'s covariance will move by on a step of ``dt_s``, s.

    ``dt_s`` itself, unless it is timing jitter of the bank's reference interval
    (``FilterBank.is_jitter``): then the state moves by ``dt_s`` and the covariance by
    the reference.
    """
    return bank.covariance_interval_s if bank.is_jitter(dt_s) else dt_s


def _first_row_of_a(dt_s: float) -> FloatArray:
    """``H·A`` over ``dt_s``: the first row of the transition block, (3,)."""
    return np.array([1.0, dt_s, 0.5 * dt_s * dt_s])


def _innovation_var(bank: FilterBank, dt_s: float, h: FloatArray) -> FloatArray:
    """``S = H A P Aᵀ Hᵀ + Q₀₀ + R`` per fiducial and axis, (N, 3); NaN where not live."""
    var = np.full((bank.n, 3), np.nan)
    live = bank.initialised
    if live.any():
        q00 = _q00(bank.noise, dt_s)
        # S = H A P Aᵀ Hᵀ + H Q Hᵀ + R, per group and axis
        s_group = (bank.pg @ h) @ h + (q00 + bank.r_mm2)
        var[live] = s_group[bank.group[live]]
    return var


_Q00_CACHE: dict[tuple[ProcessNoise, float], float] = {}


def _q00(noise: ProcessNoise, dt_s: float) -> float:
    """``Q[0, 0]`` of ``noise`` over ``dt_s``, cached: the frame interval rarely changes.

    The noise models are frozen dataclasses, so equal models share an entry; a model
    that is not hashable is simply computed every time.
    """
    key = (noise, dt_s)
    try:
        value = _Q00_CACHE.get(key)
    except TypeError:
        return float(noise.q_block(dt_s)[0, 0])
    if value is None:
        if len(_Q00_CACHE) > 256:  # a stream of jittery dt must not grow it forever
            _Q00_CACHE.clear()
        value = float(noise.q_block(dt_s)[0, 0])
        _Q00_CACHE[key] = value
    return value
