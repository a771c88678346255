"""A bank of per-fiducial constant-acceleration Kalman filters (the paper's model).

``N`` fiducials, 3 axes (x, y, z), state ``[p, v, a]`` per axis in mm, mm/s, mm/s²;
``x`` has shape (N, 3, 3): fiducial × axis × state. Exactly the paper's filter, and
fast (``docs/method.md``, "Why the fast bank is exactly this filter"): the 9×9 filter
is three 3-state filters with a scalar measurement each (``equations.py``); filters
with the same history share one covariance (``groups.py``); while every filter shares
one and every fiducial is seen, a step is one matrix product (``steps.product``),
frozen once the covariance has converged, or replayed from the start path that banks
of one configuration share (``cache.py``). An interval within ``DT_JITTER_RTOL`` of
the reference (the one the covariance was last propagated with) is the same camera
interval timed a little differently: the state moves by the exact ``A(dt)``, the
covariance and gain by the reference, so that ``P`` converges under jitter.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from .cache import FilterCache, StartPath
from .fused import WIDTH, Blocks, FusedStep
from .groups import UNINITIALISED, CovarianceGroups
from .noise import ProcessNoise, transition_block
from .settings import ModelSettings
from .steps import Prior, Proposal, StepResult, general_step, group_products, product

__all__ = ["DT_JITTER_RTOL", "FilterBank", "Prior", "Proposal", "StepResult"]

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.intp]

#: Relative deviation from the reference frame interval below which an interval counts
#: as timing jitter of the same camera interval (see point 4 above): 10 %, 0.5 ms at
#: 200 fps. A dropped frame (twice the interval) is far outside it.
DT_JITTER_RTOL = 0.1
#: Distinct frame intervals whose (A, Q) blocks are kept.
_BLOCK_CACHE_SIZE = 16


class FilterBank:
    """``N`` independent constant-acceleration filters stepped together.

    Args:
        n: number of fiducials.
        noise: the process-noise model (``Q`` per axis).
        r_mm2: measurement noise variance per axis, shape (3,), mm².
        p0_diag: initial covariance diagonal per axis for ``[p, v, a]``, shape (3,),
            in mm², (mm/s)², (mm/s²)². The paper uses ones.
        cache: start paths shared with other banks (one per service instance); None
            for one of this bank's own.
    """

    def __init__(
        self,
        n: int,
        noise: ProcessNoise,
        r_mm2: FloatArray | tuple[float, float, float],
        p0_diag: FloatArray | tuple[float, float, float] = ModelSettings.p0_diag,
        cache: FilterCache | None = None,
    ) -> None:
        if n < 0:
            raise ValueError("n must be non-negative")
        self.n = n
        self._z_shape = (n, 3)
        self.noise = noise
        self.r_mm2 = np.asarray(r_mm2, dtype=np.float64).reshape(3)
        self.p0 = np.diag(np.asarray(p0_diag, dtype=np.float64).reshape(3))
        self._cache = cache if cache is not None else FilterCache()
        # One row per fiducial: [state (axis-major, 9) | this frame's z (3) | y (3) |
        # S⁻¹ y (3)], so the steady step is one product whose result is the next buffer.
        # The slots after the state must be finite: NaN × 0 in the product would poison
        # every row.
        self._w = np.zeros((n, WIDTH))
        self._w[:, :9] = np.nan
        self.groups = CovarianceGroups(n, self.p0)
        # The reference interval, and the blocks of the last few distinct ones (a
        # dropped frame comes and goes): building them costs more than a lookup.
        self._dt_ref = math.nan
        self._a = np.eye(3)
        self._q = np.zeros((3, 3))
        self._blocks: dict[float, Blocks] = {}
        self._all_true = np.broadcast_to(True, (n,))
        self._all_false = np.broadcast_to(False, (n,))

    # -- the filters' state ---------------------------------------------------------

    @property
    def x(self) -> FloatArray:
        """The filter states, shape (N, 3, 3): fiducial × axis × ``[p, v, a]`` (a view)."""
        return self._w[:, :9].reshape(self.n, 3, 3)

    @property
    def initialised(self) -> BoolArray:
        """Rows whose filter holds a state, shape (N,)."""
        mask: BoolArray = self.groups.group != UNINITIALISED
        return mask

    def reset(self, rows: BoolArray | IntArray | slice) -> None:
        """Forget the filters of ``rows``; they restart at their next measurement."""
        self.x[rows] = np.nan
        self.groups.reset(rows)

    def start(self, rows: IntArray, state: FloatArray) -> None:
        """Start the filters of ``rows`` (M,), which must hold none, at ``state``.

        ``state`` is (M, 3, 3): axis × ``[p, v, a]`` per fiducial. The covariance is
        ``P0``, as for a filter started at a measurement, in a group of its own (so the
        group follows the start path from its next update). Used to start one bank from
        another's estimates (the fast model from the moving one) when the fiducial is
        not seen on the frame it is needed. Not part of the paper's filter.
        """
        if self.initialised[rows].any():
            raise ValueError("start: some rows already hold a filter")
        self._w = self._w.copy()  # the last result may hold views of this buffer
        self.x[rows] = state
        self.groups.start(rows)

    def set_motion(
        self, rows: IntArray, velocity_mm_s: FloatArray, accel_mm_s2: FloatArray
    ) -> None:
        """Replace the velocity and acceleration of the live filters ``rows`` (M,).

        ``velocity_mm_s`` and ``accel_mm_s2`` are (M, 3). The covariance is left as it
        is: this seeds a filter that has just (re)started at its measurement (``v = a =
        0``, ``P = P0``) with the motion its array's other fiducials show, which ``P0``
        then treats as its prior mean. Not part of the paper's filter.
        """
        self._w = self._w.copy()
        x = self.x
        x[rows, :, 1] = velocity_mm_s
        x[rows, :, 2] = accel_mm_s2

    def damp(self, rows: IntArray, keep_velocity: float, keep_accel: float) -> None:
        """Shrink the velocity and acceleration of the coasting filters ``rows`` (M,).

        Multiplies them by ``keep_velocity`` and ``keep_accel`` (in [0, 1]) once: a
        fiducial that is not seen is predicted with less and less of the motion it last
        had, rather than a constant acceleration carried for seconds. The covariance is
        left as it is. Not part of the paper's filter.
        """
        self._w = self._w.copy()
        x = self.x
        x[rows, :, 1] *= keep_velocity
        x[rows, :, 2] *= keep_accel

    # -- the steps --------------------------------------------------------------------

    def predict(self, dt_s: float) -> Prior:
        """What the bank expects to measure after ``dt_s`` seconds; nothing changes.

        ``p⁻ = H·A·x`` and ``S = H·A·P·Aᵀ·Hᵀ + Q₀₀ + R`` per fiducial and axis. When
        ``dt_s`` is jitter of the reference interval (``is_jitter``) the state moves by
        ``dt_s`` and the covariance by the reference, as the step does, so the
        prediction is the step's innovation exactly (a unit test checks it).
        """
        h = _first_row_of_a(dt_s)
        dt_cov = self._dt_ref if self.is_jitter(dt_s) else dt_s
        h_cov = h if dt_cov == dt_s else _first_row_of_a(dt_cov)
        # p⁻ = H A x
        position = self.x @ h
        var = np.full((self.n, 3), np.nan)
        groups = self.groups
        live = groups.live
        if live.any():
            q00 = self._blocks_at(dt_cov).q[0, 0]
            # S = H A P Aᵀ Hᵀ + H Q Hᵀ + R, per group and axis
            s_group = (groups.pg @ h_cov) @ h_cov + (q00 + self.r_mm2)
            var[live] = s_group[groups.group[live]]
        return Prior(position, var)

    def step(self, z_mm: FloatArray, dt_s: float) -> StepResult:
        """Advance every filter by ``dt_s`` seconds and apply this frame's measurements.

        Args:
            z_mm: measured positions, shape (N, 3), mm. A row with any non-finite
                coordinate (NaN, ±inf) means the fiducial was not seen (or was gated
                out by the caller): its filter predicts only. A seen row of an
                uninitialised filter starts it.
            dt_s: time since the previous step, seconds, > 0.
        """
        if z_mm.shape != self._z_shape:
            raise ValueError(f"z_mm must have shape ({self.n}, 3), got {z_mm.shape}")
        proposal = self.propose(z_mm, dt_s)
        if proposal is not None:
            # The common case: one covariance for every filter, every fiducial seen.
            return self.take(proposal)
        if dt_s != self._dt_ref:
            self._set_interval(dt_s)
        groups = self.groups
        if groups.steady is None:
            if groups.all_live and groups.pg.shape[0] == 1:
                # One covariance, not yet converged, after a new interval or a start:
                # the single product with this step's matrix built first (unless a
                # fiducial is not seen).
                fused = self._next_step(0)
                if math.isfinite(z_mm.sum()):
                    return self.take(
                        product(self._w, z_mm, fused, False, self._all_true, self._all_false)
                    )
            elif groups.pg.shape[0]:
                # Several groups, or rows without a filter: one product per group, as
                # long as no group splits and nothing starts on this frame.
                stepped = group_products(
                    self._w,
                    z_mm,
                    groups,
                    self._blocks[self._dt_ref],
                    self._next_step,
                    self._took,
                    self._all_false,
                )
                if stepped is not None:
                    self._w, result = stepped
                    return result
        self._w, result = general_step(
            self._w, z_mm, groups, self._a, self._q, self.r_mm2, self._start_path
        )
        return result

    def propose(self, z_mm: FloatArray, dt_s: float) -> Proposal | None:
        """This frame's step as a single product, computed but not taken; or None.

        Arguments as for ``step``. The step exists when every filter shares one
        covariance, every fiducial is seen (a finite row) and ``dt_s`` is the reference
        interval or jitter of it. No filter changes until ``take``: a caller can look at
        the innovations first (the spike gate) and, if it dislikes them, ``step`` with
        other measurements instead. (``z_mm`` is written into the buffer's scratch
        columns, which every step overwrites before reading; the start path may gain
        the step, the same for every bank that reaches it.)
        """
        # Any non-finite coordinate (not seen) makes the sum non-finite. (Checked before
        # the product: inf × 0 in it would be NaN.)
        if not math.isfinite(z_mm.sum()):
            return None
        return self.propose_finite(z_mm, dt_s)

    def propose_finite(self, z_mm: FloatArray, dt_s: float) -> Proposal | None:
        """``propose`` for ``z_mm`` that the caller knows is finite throughout (several
        banks on one frame check it once)."""
        groups = self.groups
        frozen = groups.steady
        # One product: the gain is frozen, or every filter is in one covariance group
        # that has joined its path (or has none).
        if frozen is None and not (
            groups.all_live and len(groups.sources) == 1 and not groups.sources[0].pending
        ):
            return None
        if z_mm.shape != self._z_shape:
            raise ValueError(f"z_mm must have shape ({self.n}, 3), got {z_mm.shape}")
        if dt_s == self._dt_ref:
            w = self._w
        elif self.is_jitter(dt_s):
            # A(dt) = A(dt_ref) · A(dt − dt_ref): the state alone moves by the small
            # difference first (in a copy), and the product moves it by the reference.
            w = self._advanced(self._cache.jitter_block(dt_s - self._dt_ref))
        else:
            return None
        fused = frozen if frozen is not None else self._next_step(0)
        return product(w, z_mm, fused, frozen is not None, self._all_true, self._all_false)

    def take(self, proposal: Proposal) -> StepResult:
        """Take the step ``propose`` computed on this frame, and return its result."""
        # The product is the next buffer; earlier results keep their own arrays.
        self._w = proposal.buffer
        if not proposal.frozen:
            fused = proposal.fused
            groups = self.groups
            groups.pg = fused.p_next[None]
            groups.took(0, fused, self.r_mm2, self._blocks[self._dt_ref])
        return proposal.result

    def is_jitter(self, dt_s: float) -> bool:
        """Whether a step of ``dt_s`` keeps the covariance's reference interval.

        True when ``dt_s`` is within ``DT_JITTER_RTOL`` of the interval the covariance
        was last propagated with (and differs from it): the state then moves by
        ``dt_s`` exactly and ``P`` and the gain by the reference interval.
        """
        reference = self._dt_ref
        return dt_s != reference and abs(dt_s - reference) <= DT_JITTER_RTOL * reference

    @property
    def covariance_interval_s(self) -> float:
        """The frame interval the covariance was last propagated with, s (NaN before)."""
        return self._dt_ref

    # -- one covariance for every filter: the step is a single product ----------------

    def _next_step(self, g: int) -> FusedStep:
        """Group ``g``'s fused step for this frame: frozen, replayed or built."""
        source = self.groups.sources[g]
        if source.frozen is not None:
            return source.frozen
        if source.pending:
            source.pending = False
            source.path, source.step = self._join_path(), 0
        blocks = self._blocks[self._dt_ref]
        if source.path is not None:
            return source.path.step(source.step, self.groups.pg[g])
        return FusedStep.out_of(self.groups.pg[g], self.r_mm2, blocks)

    def _took(self, g: int, fused: FusedStep) -> None:
        """Group ``g`` updated by ``fused``."""
        self.groups.took(g, fused, self.r_mm2, self._blocks[self._dt_ref])

    def _join_path(self) -> StartPath | None:
        """The start path of a group that started on the last frame.

        A whole bank whose reference interval is not a whole number of microseconds (a
        jittering tracker's; a regular one's is, e.g., 5000 µs) joins a path within
        ``DT_JITTER_RTOL`` of it and takes that path's interval as its reference, so
        that the streams of one jittering tracker share one path. Any other group joins
        the path of its exact interval, and stays the exact filter.
        """
        dt_s = self._dt_ref
        jittered = len(self.groups.sources) == 1 and not _whole_microseconds(dt_s)
        path = self._start_path(DT_JITTER_RTOL if jittered else 0.0)
        if path is not None and path.dt_s != dt_s:
            # The state has moved by (frame − old reference) and the step will move it
            # by the path's: make up the difference, so that it still moves by the frame.
            self._w = self._advanced(transition_block(dt_s - path.dt_s))
            self._use_reference(path.dt_s)
        return path

    def _start_path(self, near_rtol: float = 0.0) -> StartPath | None:
        """The start path of this bank's configuration at its reference interval."""
        dt_s = self._dt_ref
        return self._cache.paths.path(
            self.noise,
            self.r_mm2,
            self.p0.diagonal(),
            dt_s,
            self._blocks[dt_s],
            near_rtol=near_rtol,
        )

    # -- the reference interval ------------------------------------------------------

    def _set_interval(self, dt_s: float) -> None:
        """Prepare a step of ``dt_s`` that differs from the reference interval."""
        if self.is_jitter(dt_s):
            # A(dt) = A(dt_ref) · A(dt − dt_ref): the state alone moves by the small
            # difference now, and the step proper moves it by the reference interval.
            self._w = self._advanced(transition_block(dt_s - self._dt_ref))
            return
        if not dt_s > 0.0:
            raise ValueError("dt_s must be positive")
        self._use_reference(dt_s)
        self.groups.new_interval()

    def _use_reference(self, dt_s: float) -> None:
        """Make ``dt_s`` the interval the covariance moves by, with its blocks."""
        blocks = self._blocks_at(dt_s)
        self._a, self._q = blocks.a, blocks.q
        self._dt_ref = dt_s

    def _blocks_at(self, dt_s: float) -> Blocks:
        """The blocks of an interval of ``dt_s``, kept for the next few intervals."""
        blocks = self._blocks.get(dt_s)
        if blocks is None:
            if len(self._blocks) >= _BLOCK_CACHE_SIZE:
                self._blocks.clear()
            blocks = self._blocks[dt_s] = Blocks.over(dt_s, self.noise)
        return blocks

    def _advanced(self, a: FloatArray) -> FloatArray:
        """A copy of the buffer with every state moved by ``a`` (3, 3); the covariance
        is not touched."""
        # A fresh buffer: the last result handed out views of this one.
        w: FloatArray = self._w.copy()
        x = w[:, :9].reshape(self.n, 3, 3)
        x[...] = x.dot(a.T)
        return w


def _first_row_of_a(dt_s: float) -> FloatArray:
    """``H·A`` over ``dt_s``: the first row of the transition block, (3,)."""
    return np.array([1.0, dt_s, 0.5 * dt_s * dt_s])


def _whole_microseconds(dt_s: float) -> bool:
    """Whether ``dt_s`` is a whole number of microseconds (to a nanosecond)."""
    us = dt_s * 1e6
    return abs(us - round(us)) < 1e-3
