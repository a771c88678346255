"""The motion-adaptive filter: still, moving and fast models, one array-wide choice.

Why banks and a switch rather than one adaptive ``Q`` or a per-fiducial IMM:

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
* "Still" means the still model is consistent, not that the array is slow: a drift of a
  few mm/s that keeps changing (a limb settling) is lagged by the paper's ``Q``, and
  its innovations say so by their whiteness (``consistency.Whiteness``) long before
  their NIS does when the configured ``R`` overstates the tracker's noise.
* Past the moving model (metres per second, tens of m/s²), a third, *fast* bank (white
  jerk a thousand times the moving one) runs while the array moves and becomes the
  output while the moving bank's innovations stay inconsistent (their smoothed trimmed
  NIS above ``fast_enter_nis``), and gives it back once they are consistent again. The
  moving bank keeps running, so its consistency stays observable: one bank whose ``Q``
  was raised could not tell when the lower ``Q`` would fit again.
* A fiducial that is not seen coasts; in the moving and fast banks its velocity and
  acceleration decay while it does (``coast_velocity_s``, ``coast_accel_s``), so that a
  constant-acceleration prediction does not carry it away for seconds.

Units: NIS and ρ are dimensionless (NIS: 3 dof per fiducial), speeds mm/s, times s,
frames are counts.
"""

from __future__ import annotations

import math
from typing import NamedTuple, TypeVar

import numpy as np
from numpy.typing import NDArray

from .cache import FilterCache
from .consistency import Whiteness, trimmed_mean_nis
from .kalman import FilterBank, Proposal, StepResult
from .noise import ProcessNoise
from .settings import ModelSettings, SwitchSettings

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.intp]

__all__ = ["MotionAdaptiveFilter", "Proposals", "SwitchSettings"]


def _median_speed(result: StepResult) -> float:
    """Median fiducial speed of a bank's result, mm/s (0 when no filter holds a state)."""
    v = result.velocity_mm_s
    speeds = sorted(math.sqrt(x * x + y * y + z * z) for x, y, z in v.tolist())
    finite = [speed for speed in speeds if math.isfinite(speed)]
    if not finite:
        return 0.0
    mid = len(finite) // 2
    return finite[mid] if len(finite) % 2 else 0.5 * (finite[mid - 1] + finite[mid])


class Proposals(NamedTuple):
    """Every running bank's step of one frame, computed and not taken
    (``MotionAdaptiveFilter.propose``).

    Attributes:
        moving: the moving bank's step.
        still: the still bank's, or None while it waits to be restarted.
        fast: the fast bank's, or None while it does not run.
        output_nis: NIS of the bank that was the output before this frame, (N,).
    """

    moving: Proposal
    still: Proposal | None
    fast: Proposal | None
    output_nis: FloatArray


_T = TypeVar("_T")


class MotionAdaptiveFilter:
    """Filter banks over the same measurements and an array-wide choice of output.

    Args:
        n: fiducials in the array.
        still_noise: the still model (the paper's ``Q``).
        moving_noise: the moving model (white jerk).
        r_mm2: measurement variance per axis, mm², (3,).
        p0_diag: initial covariance diagonal of ``[p, v, a]`` of the still bank.
        settings: switch thresholds.
        moving_p0_diag: the moving and fast banks', mm², (mm/s)², (mm/s²)²: a filter
            restarted on a moving array may be moving at metres per second, so a narrow
            ``P0`` would make it trust ``v = 0`` and lag.
        fast_noise: the fast model, run while the array moves; None for none.
        cache: start paths the banks share with others; None for their own.
    """

    def __init__(
        self,
        n: int,
        still_noise: ProcessNoise,
        moving_noise: ProcessNoise,
        r_mm2: tuple[float, float, float],
        p0_diag: tuple[float, float, float],
        settings: SwitchSettings,
        moving_p0_diag: tuple[float, float, float] = ModelSettings.moving_p0_diag,
        fast_noise: ProcessNoise | None = None,
        cache: FilterCache | None = None,
    ) -> None:
        self.n = n
        cache = cache if cache is not None else FilterCache()
        self.still = FilterBank(n, still_noise, r_mm2, p0_diag, cache)
        self.moving_bank = FilterBank(n, moving_noise, r_mm2, moving_p0_diag, cache)
        self.fast_bank = (
            FilterBank(n, fast_noise, r_mm2, moving_p0_diag, cache)
            if fast_noise is not None
            else None
        )
        self.settings = settings
        #: The array is not still: the output is the moving or the fast bank.
        self.moving = False
        #: The output is the fast bank.
        self.fast = False
        self.motion_stat = float("nan")
        #: The still bank's innovation whiteness, median ρ (NaN before enough frames).
        self.lag_stat = float("nan")
        #: The moving bank's smoothed trimmed NIS while the array moves (else NaN).
        self.fast_stat = float("nan")
        self._whiteness = Whiteness(n, settings.lag_smoothing, np.asarray(r_mm2, dtype=float))
        self._slow_frames = 0
        self._settled = settings.settle_frames  # the still bank starts with the stream
        # Frames the fast bank has been stepped since it (re)started; -1: not running.
        self._fast_run = -1
        # (dt, velocity kept, acceleration kept) of the last coasting frame's decay.
        self._keep = (math.nan, 1.0, 1.0)
        #: Consecutive frames the still bank has been the output (0 while moving).
        self.still_run = 0

    @property
    def waiting_still(self) -> bool:
        """Moving, and not yet slow enough to restart the still bank: the rigid fusion
        holds its moving pose model meanwhile (``rigid_fusion``)."""
        return self.moving and self._settled < 0

    @property
    def output_bank(self) -> FilterBank:
        """The bank whose estimates are published this frame."""
        return self._output_of(self.moving_bank, self.still, self.fast_bank)

    def banks(self) -> list[FilterBank]:
        """Every bank (still, moving and, if configured, fast)."""
        if self.fast_bank is None:
            return [self.still, self.moving_bank]
        return [self.still, self.moving_bank, self.fast_bank]

    def reset(self, rows: BoolArray) -> None:
        """Drop the filters of ``rows`` in every bank."""
        for bank in self.banks():
            bank.reset(rows)
        self._whiteness.forget(np.flatnonzero(rows).tolist())

    def seed(self, rows: IntArray, velocity_mm_s: FloatArray, accel_mm_s2: FloatArray) -> None:
        """Give the live filters of ``rows`` (M,) this velocity and acceleration, (M, 3)
        each, in the moving and fast banks (``FilterBank.set_motion``).

        Not in the still bank: the paper's ``P0`` holds ``v = 0`` to 1 mm/s, far
        tighter than a velocity guessed from the others (their noise times the lever
        arm), which it could then not unlearn; the moving banks' wide ``P0`` can.
        """
        for bank in (self.moving_bank, self.fast_bank):
            if bank is None:
                continue
            live = bank.initialised[rows]
            if live.any():
                bank.set_motion(rows[live], velocity_mm_s[live], accel_mm_s2[live])

    def step(self, z_mm: FloatArray, dt_s: float) -> StepResult:
        """Step the running banks on ``z_mm`` (N, 3) and return the output bank's result."""
        moving = self.moving_bank.step(z_mm, dt_s)
        # Moving, with the still bank waiting to be restarted: it is not stepped, which
        # also spares the frame a second filter step.
        still = self.still.step(z_mm, dt_s) if self._settled >= 0 else None
        fast = None
        if self.fast_bank is not None and self._fast_run >= 0:
            fast = self.fast_bank.step(z_mm, dt_s)
        return self._switch(moving, still, fast, dt_s, not moving.updated.all())

    def propose(self, z_mm: FloatArray, dt_s: float) -> Proposals | None:
        """The running banks' steps as single products, not taken (``FilterBank.propose``).

        ``output_nis`` is the NIS of the bank that is the output before this frame, the
        one whose prediction the spike gate judges. None when any bank needs another
        step.
        """
        if not math.isfinite(z_mm.sum()):  # some fiducial not seen: checked once for all
            return None
        moving = self.moving_bank.propose_finite(z_mm, dt_s)
        if moving is None:
            return None
        still = fast = None
        if self._settled >= 0:
            still = self.still.propose_finite(z_mm, dt_s)
            if still is None:
                return None
        if self.fast_bank is not None and self._fast_run >= 0:
            fast = self.fast_bank.propose_finite(z_mm, dt_s)
            if fast is None:
                return None
        output = self._output_of(moving, still, fast)
        return Proposals(moving, still, fast, output.result.nis)

    def take(self, proposal: Proposals, dt_s: float) -> StepResult:
        """Take every step of ``proposal`` and return the output bank's result."""
        moving = self.moving_bank.take(proposal.moving)
        still = self.still.take(proposal.still) if proposal.still is not None else None
        fast = None
        if proposal.fast is not None and self.fast_bank is not None:
            fast = self.fast_bank.take(proposal.fast)
        # A proposed step is every fiducial seen: nothing coasts.
        return self._switch(moving, still, fast, dt_s, False)

    def _output_of(self, moving: _T, still: _T | None, fast: _T | None) -> _T:
        """Which of this frame's three (bank, step, result) is the output's."""
        if self.fast and fast is not None:
            return fast
        if self.moving or still is None:
            return moving
        return still

    def _switch(
        self,
        moving: StepResult,
        still: StepResult | None,
        fast: StepResult | None,
        dt_s: float,
        coasting: bool,
    ) -> StepResult:
        """Decide the output from this frame's results (None: that bank was not stepped),
        look after the fast bank and the filters that coast (``coasting``: some do);
        return the output bank's result."""
        if fast is not None:
            self._fast_run += 1
            started = fast.initialised
            if started.any():
                self._seed_fast(started)
        self._decide(moving, still)
        if self.fast_bank is not None:
            self._decide_fast(moving, fast)
        if coasting:
            self._coast(moving, dt_s)
        self.still_run = 0 if self.moving else self.still_run + 1
        return self._output_of(moving, still, fast)

    def _decide(self, moving: StepResult, still: StepResult | None) -> None:
        """Still or moving (``self.moving``), and the still bank's restarts."""
        s = self.settings
        if still is None:
            self._slow_frames = (
                self._slow_frames + 1 if _median_speed(moving) < s.still_speed_mm_s else 0
            )
            if self._slow_frames >= s.still_frames:
                self.still.reset(np.ones(self.still.n, dtype=bool))
                self.motion_stat = self.lag_stat = float("nan")
                self._whiteness.reset()
                self._settled = 0
            return
        frame_stat = trimmed_mean_nis(still.nis)
        if math.isfinite(frame_stat):
            if math.isfinite(self.motion_stat):
                self.motion_stat += s.smoothing * (frame_stat - self.motion_stat)
            else:
                self.motion_stat = frame_stat
        self.lag_stat = self._whiteness.update(still.innovation_mm)
        self._settled += 1
        lags = self.motion_stat > s.enter_nis or self.lag_stat > s.lag_level
        if lags and self._settled >= s.settle_frames // 2:
            # The still bank lags: it is motion, or a drift the still model cannot
            # follow (or a restarted bank caught it moving).
            self.moving = True
            self._slow_frames = 0
            self._settled = -1  # must be restarted before it is trusted again
            return
        if self.moving and self._settled >= s.settle_frames:
            self.moving = False

    def _decide_fast(self, moving: StepResult, fast: StepResult | None) -> None:
        """Moving or fast (``self.fast``) from the moving bank's innovations, and whether
        the fast bank runs: while they are above ``fast_exit_nis`` or it is the output.

        A fast bank that starts takes the moving bank's estimates (``_start_fast``): the
        fast model forgets its state within frames, so it need not run while the moving
        model fits.
        """
        s = self.settings
        if not self.moving:
            self.fast = False
            self.fast_stat = float("nan")
            self._fast_run = -1
            return
        frame_stat = trimmed_mean_nis(moving.nis)
        if math.isfinite(frame_stat):
            if math.isfinite(self.fast_stat):
                self.fast_stat += s.smoothing * (frame_stat - self.fast_stat)
            else:
                self.fast_stat = frame_stat
        if self.fast:
            self.fast = not self.fast_stat < s.fast_exit_nis
        else:
            self.fast = (
                fast is not None
                and self._fast_run >= s.fast_warmup_frames
                and self.fast_stat > s.fast_enter_nis
            )
        needed = self.fast or self.fast_stat > s.fast_exit_nis
        if needed and self._fast_run < 0:
            self._start_fast()
        elif not needed:
            self._fast_run = -1

    def _start_fast(self) -> None:
        """Start the fast bank from the moving bank's estimates (state, ``P0``): every
        fiducial the moving bank holds is then in the fast bank too, seen or not."""
        assert self.fast_bank is not None
        self.fast_bank.reset(np.ones(self.n, dtype=bool))
        rows = np.flatnonzero(self.moving_bank.initialised)
        if rows.size:
            self.fast_bank.start(rows, self.moving_bank.x[rows])
        self._fast_run = 0

    def _seed_fast(self, started: BoolArray) -> None:
        """The fast bank's filters that started on this frame take the moving bank's
        velocity and acceleration (where it has them)."""
        assert self.fast_bank is not None
        rows = np.flatnonzero(started & self.moving_bank.initialised)
        if rows.size:
            x = self.moving_bank.x
            self.fast_bank.set_motion(rows, x[rows, :, 1], x[rows, :, 2])

    def _coast(self, moving: StepResult, dt_s: float) -> None:
        """Decay the motion of the moving and fast banks' coasting filters."""
        s = self.settings
        dt_keep, keep_v, keep_a = self._keep
        if dt_s != dt_keep:
            keep_v, keep_a = math.exp(-dt_s / s.coast_velocity_s), math.exp(-dt_s / s.coast_accel_s)
            self._keep = (dt_s, keep_v, keep_a)
        for bank in (self.moving_bank, self.fast_bank):
            if bank is None or (bank is self.fast_bank and self._fast_run <= 0):
                continue
            coasting = bank.initialised & ~moving.updated
            if coasting.any():
                bank.damp(np.flatnonzero(coasting), keep_v, keep_a)
