"""The motion-adaptive filter: a still model and a moving model, one array-wide switch.

Why two banks and a switch rather than one adaptive ``Q`` or a per-fiducial IMM:

* The whole array moves rigidly, so "is it moving?" is one question per array, answered
  from every fiducial's innovations at once (a trimmed mean, so one covered fiducial
  cannot answer it alone). Each bank keeps every fiducial in one covariance group, so
  both stay on the FilterBank's frozen-gain fast path.
* The still model is exactly the paper's filter (``Q = q·I``), whose covariance after
  seconds of stillness is tiny. Raising its ``Q`` when motion starts would need tens of
  frames for ``P`` and the gain to grow while the lag keeps growing; the moving bank
  (white jerk) has been tracking all along, so the switch costs nothing.
* When the moving bank sees the array slow down, the still bank is restarted (the
  paper's initialisation: ``x = [z, 0, 0]``, ``P = P0``) and the output returns to it
  once it has settled (``settle_frames``) with innovations that say "still". A still bank
  carried through motion would hold a velocity it cannot unlearn quickly.

Units: NIS is dimensionless (3 dof per fiducial), speeds mm/s, frames are counts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from .kalman import FilterBank, Proposal, StepResult
from .noise import ProcessNoise

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True)
class SwitchSettings:
    """Thresholds of the still/moving switch.

    Attributes:
        enter_nis: the still bank's smoothed trimmed-mean NIS above which the array is
            moving (about 2.3 on average when still; a common lag of ~0.3 mm gives ~6).
        smoothing: EWMA weight of the newest frame in that statistic, (0, 1].
        still_speed_mm_s: the moving bank's median fiducial speed below which the
            array may be still again, mm/s.
        still_frames: frames the speed must stay below that before the still bank restarts.
        settle_frames: frames the restarted still bank runs before it is used.
    """

    enter_nis: float = 6.0
    smoothing: float = 0.3
    still_speed_mm_s: float = 5.0
    still_frames: int = 20
    settle_frames: int = 60


def trimmed_mean_nis(nis: FloatArray) -> float:
    """Mean NIS of the updated fiducials without the largest one (NaN entries ignored).

    Dropping the largest keeps one shifted or spiking fiducial from looking like motion.
    Returns NaN when no fiducial was updated.
    """
    # Plain floats: at N = 4 one ``tolist`` beats the four numpy reductions it replaces.
    # The sum runs left to right from 0.0, as numpy's does for fewer than 8 values, so
    # the result is the same to the bit.
    finite: list[float] = [value for value in nis.tolist() if math.isfinite(value)]
    count = len(finite)
    if count == 0:
        return float("nan")
    total = 0.0
    for value in finite:
        total += value
    if count >= 3:
        return (total - max(finite)) / (count - 1)
    return total / count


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


def _median_speed(result: StepResult) -> float:
    """Median fiducial speed of a bank's result, mm/s (0 when no filter holds a state)."""
    v = result.velocity_mm_s
    speeds = sorted(math.sqrt(x * x + y * y + z * z) for x, y, z in v.tolist())
    finite = [speed for speed in speeds if math.isfinite(speed)]
    if not finite:
        return 0.0
    mid = len(finite) // 2
    return finite[mid] if len(finite) % 2 else 0.5 * (finite[mid - 1] + finite[mid])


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


class PairProposal(NamedTuple):
    """Both banks' steps of one frame, computed and not taken
    (``MotionAdaptiveFilter.propose``).

    Attributes:
        moving: the moving bank's step.
        still: the still bank's, or None while it waits to be restarted.
        output_nis: NIS of the bank that was the output before this frame, (N,).
    """

    moving: Proposal
    still: Proposal | None
    output_nis: FloatArray


class MotionAdaptiveFilter:
    """Two filter banks over the same measurements and a still/moving switch.

    Args:
        n: fiducials in the array.
        still_noise: the still model (the paper's ``Q``).
        moving_noise: the moving model (white jerk).
        r_mm2: measurement variance per axis, mm², (3,).
        p0_diag: initial covariance diagonal of ``[p, v, a]`` of the still bank.
        settings: switch thresholds.
        moving_p0_diag: the moving bank's, mm², (mm/s)², (mm/s²)²: a filter restarted on
            a hand-held array may be moving at 100 mm/s, so ``P0 = 1`` would make it
            trust ``v = 0`` and lag for a second.
    """

    def __init__(
        self,
        n: int,
        still_noise: ProcessNoise,
        moving_noise: ProcessNoise,
        r_mm2: tuple[float, float, float],
        p0_diag: tuple[float, float, float],
        settings: SwitchSettings,
        moving_p0_diag: tuple[float, float, float] = (1.0, 1e4, 1e6),
    ) -> None:
        self.still = FilterBank(n, still_noise, r_mm2, p0_diag)
        self.moving_bank = FilterBank(n, moving_noise, r_mm2, moving_p0_diag)
        self.settings = settings
        self.moving = False
        self.motion_stat = float("nan")
        self._slow_frames = 0
        self._settled = settings.settle_frames  # the still bank starts with the stream
        #: Consecutive frames the still bank has been the output (0 while moving).
        self.still_run = 0

    @property
    def output_bank(self) -> FilterBank:
        """The bank whose estimates are published this frame."""
        return self.moving_bank if self.moving else self.still

    def reset(self, rows: BoolArray) -> None:
        """Drop the filters of ``rows`` in both banks."""
        self.still.reset(rows)
        self.moving_bank.reset(rows)

    def step(self, z_mm: FloatArray, dt_s: float) -> StepResult:
        """Step both banks on ``z_mm`` (N, 3) and return the output bank's result."""
        moving = self.moving_bank.step(z_mm, dt_s)
        # Moving, with the still bank waiting to be restarted: it is not stepped, which
        # also spares the frame a second filter step.
        still = self.still.step(z_mm, dt_s) if self._settled >= 0 else None
        return self._switch(moving, still)

    def propose(self, z_mm: FloatArray, dt_s: float) -> PairProposal | None:
        """Both banks' steps as single products, not taken (``FilterBank.propose``).

        ``output_nis`` is the NIS of the bank that is the output before this frame, the
        one whose prediction the spike gate judges. None when either bank needs
        another step.
        """
        if not math.isfinite(z_mm.sum()):  # some fiducial not seen: checked once for both
            return None
        moving = self.moving_bank.propose_finite(z_mm, dt_s)
        if moving is None:
            return None
        if self._settled < 0:
            return PairProposal(moving, None, moving.result.nis)
        still = self.still.propose_finite(z_mm, dt_s)
        if still is None:
            return None
        output = moving if self.moving else still
        return PairProposal(moving, still, output.result.nis)

    def take(self, proposal: PairProposal) -> StepResult:
        """Take both steps of ``proposal`` and return the output bank's result."""
        moving = self.moving_bank.take(proposal.moving)
        still = self.still.take(proposal.still) if proposal.still is not None else None
        return self._switch(moving, still)

    def _switch(self, moving: StepResult, still: StepResult | None) -> StepResult:
        """Decide still or moving from this frame's results (``still`` None: that bank
        was not stepped) and return the output bank's."""
        result = self._decide(moving, still)
        self.still_run = 0 if self.moving else self.still_run + 1
        return result

    def _decide(self, moving: StepResult, still: StepResult | None) -> StepResult:
        s = self.settings
        if still is None:
            self._slow_frames = (
                self._slow_frames + 1 if _median_speed(moving) < s.still_speed_mm_s else 0
            )
            if self._slow_frames >= s.still_frames:
                self.still.reset(np.ones(self.still.n, dtype=bool))
                self.motion_stat = float("nan")
                self._settled = 0
            return moving
        frame_stat = trimmed_mean_nis(still.nis)
        if math.isfinite(frame_stat):
            if math.isfinite(self.motion_stat):
                self.motion_stat += s.smoothing * (frame_stat - self.motion_stat)
            else:
                self.motion_stat = frame_stat
        self._settled += 1
        if self.motion_stat > s.enter_nis and self._settled >= s.settle_frames // 2:
            # The still bank lags: it is motion (or a restarted bank caught it moving).
            self.moving = True
            self._slow_frames = 0
            self._settled = -1  # must be restarted before it is trusted again
            return moving
        if self.moving and self._settled >= s.settle_frames:
            self.moving = False
        return moving if self.moving else still
