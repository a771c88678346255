"""A bank of per-fiducial constant-acceleration Kalman filters (the paper's model).

Shapes and units, everywhere in this module:

* ``N`` fiducials, 3 axes (x, y, z), state ``[p, v, a]`` per axis in mm, mm/s, mm/s².
* ``X`` has shape (N, 3, 3): fiducial × axis × state.
* A covariance *group* holds the per-axis covariances of every fiducial that shares
  the same history; ``Pg`` has shape (G, 3, 3, 3): group × axis × state × state.

Why it is fast, and still exactly the paper's filter:

1. With ``R`` diagonal, ``Q`` block-diagonal and ``P0`` diagonal, the paper's 9×9
   filter never couples the axes: it is three independent 3-state filters, and the
   measurement of one axis is a scalar, so ``S`` is a number and no matrix is inverted.
2. ``P`` never depends on the measured values, only on ``dt``, ``Q``, ``R`` and on
   which frames updated the filter. Fiducials initialised on the same frame and seen
   on the same frames therefore carry the *same* covariance and gain: we compute it
   once per group and apply it to all of them in one vectorised state update.
   Groups split when a fiducial is missed or re-initialised, and merge back once
   their covariances agree to ``MERGE_RTOL``, which keeps the group count small in
   a long session.
3. With a constant ``dt`` the covariance converges to its steady state. Once one
   step changes it by less than ``MERGE_RTOL`` (relative), the gain is frozen and the
   whole step, ``x_k = A x + K (z − H A x)`` for every fiducial and axis together with
   the innovation ``y`` and ``S⁻¹ y`` (for the NIS), is a single (N, 18) × (18, 18)
   product, until ``dt`` or the noise model changes, a fiducial is missed or a filter
   restarts. In a long session at 200 fps that is almost every frame. Before that,
   while every filter shares one covariance, each step is the same single product with
   its matrix built first, or replayed from the start path that banks of the same
   configuration share (``fused.start_path``: an array entering the view, a restart).
4. A tracker's timestamps jitter: consecutive intervals differ by microseconds (a
   software-stamped one, by tens or hundreds). An interval within ``DT_JITTER_RTOL`` of
   the one the covariance was last propagated with is the same camera interval, timed
   a little differently: the state moves with the exact ``A(dt)`` and the covariance
   and gain keep the reference interval. Without this, ``P`` would change on every
   frame, never converge, and the frozen-gain step above would never be used. Only
   the gain is approximated (by a relative amount of the order of the jitter, which
   costs a second-order amount of precision); the prediction of the state is exact.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple, cast

import numpy as np
from numpy.typing import NDArray

from .equations import predict_covariance, update_per_axis
from .fused import MERGE_RTOL, WIDTH, Blocks, FusedStep, StartPath, start_path
from .noise import ProcessNoise, transition_block

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.intp]


_UNINITIALISED = -1
#: Relative deviation from the reference frame interval below which an interval counts
#: as timing jitter of the same camera interval (see point 4 above): 10 %, 0.5 ms at
#: 200 fps. A dropped frame (twice the interval) is far outside it.
DT_JITTER_RTOL = 0.1
#: Relative agreement at which two *frozen* covariance groups are one. A group freezes
#: once a step moves its covariance by less than ``MERGE_RTOL``, which leaves it within
#: ``MERGE_RTOL / (1 − λ)`` of the steady state (λ the recursion's contraction per
#: step: 1 − λ ≈ 0.008 for the paper's Q at 200 fps, so ~10⁻¹¹); two frozen groups
#: at the same steady state agree to that, not to ``MERGE_RTOL``.
FROZEN_MERGE_RTOL = 1e-10
#: Distinct frame intervals whose (A, Q) blocks are kept.
_BLOCK_CACHE_SIZE = 16


def _row_dot_einsum(a: FloatArray, b: FloatArray) -> FloatArray:
    out: FloatArray = np.einsum("ij,ij->i", a, b)
    return out


#: Row-wise dot product, (N, k) · (N, k) -> (N,): numpy >= 2 does it in one ufunc call
#: (about half the cost of ``(a * b).sum(1)`` at small N); einsum on older numpy.
_row_dot: Callable[[FloatArray, FloatArray], FloatArray] = getattr(np, "vecdot", _row_dot_einsum)


class StepResult(NamedTuple):
    """What one step of the bank reports, per fiducial (row ``i`` is fiducial ``i``).

    Rows of fiducials that have never been initialised are NaN throughout.

    Attributes:
        position_mm: filtered position ``H·x``, shape (N, 3).
        velocity_mm_s: filtered velocity, shape (N, 3).
        std_mm: sqrt of the diagonal of the position covariance, shape (N, 3).
        innovation_mm: ``z − H·x⁻`` where a measurement was applied, else NaN, (N, 3).
        innovation_var_mm2: ``S = H·P⁻·Hᵀ + R`` per axis where applied, else NaN, (N, 3).
        nis: normalised innovation squared ``yᵀ S⁻¹ y`` (3 dof), NaN if not updated, (N,).
        updated: the filter took this frame's measurement, shape (N,).
        initialised: the filter was (re)started on this frame's measurement, shape (N,).
    """

    position_mm: FloatArray
    velocity_mm_s: FloatArray
    std_mm: FloatArray
    innovation_mm: FloatArray
    innovation_var_mm2: FloatArray
    nis: FloatArray
    updated: BoolArray
    initialised: BoolArray


class Proposal(NamedTuple):
    """A step ``FilterBank.propose`` computed and the bank has not taken yet.

    Attributes:
        result: what the step reports (its ``nis`` is what a gate looks at).
        buffer: the bank's next buffer, (N, 18).
        fused: the step's matrix, with its posterior covariance.
        frozen: the step is the bank's frozen one (taking it leaves ``P`` as it is).
    """

    result: StepResult
    buffer: FloatArray
    fused: FusedStep
    frozen: bool


class FilterBank:
    """``N`` independent constant-acceleration filters stepped together.

    Args:
        n: number of fiducials.
        noise: the process-noise model (``Q`` per axis).
        r_mm2: measurement noise variance per axis, shape (3,), mm².
        p0_diag: initial covariance diagonal per axis for ``[p, v, a]``, shape (3,),
            in mm², (mm/s)², (mm/s²)². The paper uses ones.
    """

    def __init__(
        self,
        n: int,
        noise: ProcessNoise,
        r_mm2: FloatArray | tuple[float, float, float],
        p0_diag: FloatArray | tuple[float, float, float] = (1.0, 1.0, 1.0),
    ) -> None:
        if n < 0:
            raise ValueError("n must be non-negative")
        self.n = n
        self._z_shape = (n, 3)
        self.noise = noise
        self.r_mm2 = np.asarray(r_mm2, dtype=np.float64).reshape(3)
        self.p0 = np.diag(np.asarray(p0_diag, dtype=np.float64).reshape(3))
        # One row per fiducial: [state (axis-major, 9) | this frame's z (3) | y (3) |
        # S⁻¹ y (3)], so the steady step is one product whose result is the next buffer.
        # The slots after the state must be finite: NaN × 0 in the product would poison
        # every row.
        self._w = np.zeros((n, WIDTH))
        self._w[:, :9] = np.nan
        self.group = np.full(n, _UNINITIALISED, dtype=np.intp)
        self.pg = np.empty((0, 3, 3, 3))
        self._dt_cached = math.nan
        self._a = np.eye(3)
        self._q = np.zeros((3, 3))
        # The blocks of the last few distinct reference intervals (a dropped frame comes
        # and goes): building them costs more than a lookup.
        self._blocks: dict[float, Blocks] = {}
        self._all_live = n == 0
        # Per covariance group, where its next fused step comes from; and the rows of
        # each group and the rows without a filter (rebuilt whenever groups change).
        self._sources: list[_Source] = []
        self._members: list[IntArray] = []
        self._member_rows: list[list[int]] = []
        self._dead: list[int] = list(range(n))
        # The fast path of a single group with every filter live and its gain frozen.
        self._steady: FusedStep | None = None
        self._all_true = np.broadcast_to(True, (n,))
        self._all_false = np.broadcast_to(False, (n,))

    # -- public -------------------------------------------------------------------

    def reset(self, rows: BoolArray | IntArray | slice) -> None:
        """Forget the filters of ``rows``; they restart at their next measurement."""
        self.x[rows] = np.nan
        self.group[rows] = _UNINITIALISED
        self._compact_groups()
        self._after_regroup()

    def set_motion(
        self, rows: IntArray, velocity_mm_s: FloatArray, accel_mm_s2: FloatArray
    ) -> None:
        """Replace the velocity and acceleration of the live filters ``rows`` (M,).

        ``velocity_mm_s`` and ``accel_mm_s2`` are (M, 3). The covariance is left as it
        is: this seeds a filter that has just (re)started at its measurement (``v = a =
        0``, ``P = P0``) with the motion its array's other fiducials show, which ``P0``
        then treats as its prior mean. Not part of the paper's filter.
        """
        # A fresh buffer: the last result may hold views of this one.
        self._w = self._w.copy()
        x = self.x
        x[rows, :, 1] = velocity_mm_s
        x[rows, :, 2] = accel_mm_s2

    def start(self, rows: IntArray, state: FloatArray) -> None:
        """Start the filters of ``rows`` (M,), which must hold none, at ``state``.

        ``state`` is (M, 3, 3): axis × ``[p, v, a]`` per fiducial. The covariance is
        ``P0``, as for a filter started at a measurement, in a group of its own (so the
        group follows the start path from its next update). Used to start one bank from
        another's estimates (the fast model from the moving one) when the fiducial is
        not seen on the frame it is needed. Not part of the paper's filter.
        """
        if (self.group[rows] != _UNINITIALISED).any():
            raise ValueError("start: some rows already hold a filter")
        self._w = self._w.copy()
        self.x[rows] = state
        self.pg = np.concatenate([self.pg, np.broadcast_to(self.p0, (1, 3, 3, 3))])
        self.group[rows] = self.pg.shape[0] - 1
        self._sources.append(_Source(pending=True))
        self._merge_groups()
        self._after_regroup()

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

    @property
    def x(self) -> FloatArray:
        """The filter states, shape (N, 3, 3): fiducial × axis × ``[p, v, a]`` (a view)."""
        return self._w[:, :9].reshape(self.n, 3, 3)

    @property
    def initialised(self) -> BoolArray:
        """Rows whose filter holds a state, shape (N,)."""
        mask: BoolArray = self.group != _UNINITIALISED
        return mask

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
        if dt_s != self._dt_cached:
            self._set_interval(dt_s)
        if self._steady is None:
            if self._all_live and self.pg.shape[0] == 1:
                # One covariance, not yet converged, after a new interval or a start:
                # the single product with this step's matrix built first (None if a
                # fiducial is not seen).
                result = self._step_one_group(z_mm)
                if result is not None:
                    return result
            elif self.pg.shape[0]:
                # Several groups, or rows without a filter: one product per group, as
                # long as no group splits and nothing starts on this frame.
                result = self._step_by_groups(z_mm)
                if result is not None:
                    return result
        return self._step_general(z_mm)

    def propose(self, z_mm: FloatArray, dt_s: float) -> Proposal | None:
        """This frame's step as a single product, computed but not taken; or None.

        Arguments as for ``step``: ``z_mm`` (N, 3) mm, ``dt_s`` s. The step exists when
        every filter shares one covariance (frozen, replayed from its start path, or
        built), every fiducial is seen (a finite row) and ``dt_s`` is the reference
        interval or jitter of it. No filter changes until ``take``: a caller can look
        at the innovations first (the spike gate) and, if it dislikes them, ``step``
        with other measurements instead. (``z_mm`` is written into the buffer's scratch
        columns, which every step overwrites before reading, and the start path may
        gain the step, which is the same for every bank that reaches it.) None when the
        frame needs another step.
        """
        # The group test first: cheaper than the sum, for a bank of several groups.
        # Any non-finite coordinate (not seen) makes the sum non-finite. (Checked
        # before the product: inf × 0 in it would be NaN.)
        if not self._single_product() or not math.isfinite(z_mm.sum()):
            return None
        return self._proposal(z_mm, dt_s)

    def propose_finite(self, z_mm: FloatArray, dt_s: float) -> Proposal | None:
        """``propose`` for ``z_mm`` that the caller knows is finite throughout (several
        banks on one frame check it once)."""
        return self._proposal(z_mm, dt_s) if self._single_product() else None

    def _single_product(self) -> bool:
        """Whether this frame's step can be one product: the gain is frozen, or every
        filter is in one covariance group that has joined its path (or has none)."""
        return self._steady is not None or (
            self._all_live and len(self._sources) == 1 and not self._sources[0].pending
        )

    def _proposal(self, z_mm: FloatArray, dt_s: float) -> Proposal | None:
        """``propose`` once ``_single_product`` holds and ``z_mm`` is finite."""
        if z_mm.shape != self._z_shape:
            raise ValueError(f"z_mm must have shape ({self.n}, 3), got {z_mm.shape}")
        frozen = self._steady
        if dt_s == self._dt_cached:
            w = self._w
        elif self.is_jitter(dt_s):
            # A(dt) = A(dt_ref) · A(dt − dt_ref): the state alone moves by the small
            # difference first (in a copy), and the product moves it by the reference.
            w = self._advanced(_jitter_block(dt_s - self._dt_cached))
        else:
            return None
        fused = frozen if frozen is not None else self._next_step(0)
        std_rows, s_rows = fused.rows(self.n)
        return self._product(w, z_mm, fused, std_rows, s_rows, frozen is not None)

    def take(self, proposal: Proposal) -> StepResult:
        """Take the step ``propose`` computed on this frame, and return its result."""
        # The product is the next buffer; earlier results keep their own arrays.
        self._w = proposal.buffer
        if not proposal.frozen:
            fused = proposal.fused
            self.pg = fused.p_next[None]
            self._took_step(0, fused)
        return proposal.result

    def is_jitter(self, dt_s: float) -> bool:
        """Whether a step of ``dt_s`` keeps the covariance's reference interval.

        True when ``dt_s`` is within ``DT_JITTER_RTOL`` of the interval the covariance
        was last propagated with (and differs from it): the state then moves by
        ``dt_s`` exactly and ``P`` and the gain by the reference interval.
        """
        reference = self._dt_cached
        return dt_s != reference and abs(dt_s - reference) <= DT_JITTER_RTOL * reference

    @property
    def covariance_interval_s(self) -> float:
        """The frame interval the covariance was last propagated with, s (NaN before)."""
        return self._dt_cached

    def _set_interval(self, dt_s: float) -> None:
        """Prepare a step of ``dt_s`` that differs from the reference interval."""
        if self.is_jitter(dt_s):
            # A(dt) = A(dt_ref) · A(dt − dt_ref): the state alone moves by the small
            # difference now, and the step proper moves it by the reference interval.
            self._advance_state(transition_block(dt_s - self._dt_cached))
            return
        if not dt_s > 0.0:
            raise ValueError("dt_s must be positive")
        self._use_reference(dt_s)
        # Frozen steps and paths are for one interval; a group that has just started
        # still joins the path of the interval it first updates at.
        self._sources = [_Source(pending=source.pending) for source in self._sources]
        self._steady = None

    def _use_reference(self, dt_s: float) -> None:
        """Make ``dt_s`` the interval the covariance moves by, with its blocks."""
        blocks = self._blocks.get(dt_s)
        if blocks is None:
            if len(self._blocks) >= _BLOCK_CACHE_SIZE:
                self._blocks.clear()
            blocks = self._blocks[dt_s] = Blocks.over(dt_s, self.noise)
        self._a, self._q = blocks.a, blocks.q
        self._dt_cached = dt_s

    def _advance_state(self, a: FloatArray) -> None:
        """``x ← A x`` for every filter, ``a`` (3, 3); the covariance is not touched."""
        self._w = self._advanced(a)

    def _advanced(self, a: FloatArray) -> FloatArray:
        """A copy of the buffer with every state moved by ``a`` (3, 3)."""
        # A fresh buffer: the last result handed out views of this one.
        w: FloatArray = self._w.copy()
        x = w[:, :9].reshape(self.n, 3, 3)
        x[...] = x.dot(a.T)
        return w

    # -- one covariance for every filter: the step is a single product ----------------

    def _step_one_group(self, z_mm: FloatArray) -> StepResult | None:
        """The fused step of a single-group bank before its gain froze, or None if a
        fiducial was not seen (then nothing but the group's source has changed)."""
        fused = self._next_step(0)
        if not math.isfinite(z_mm.sum()):
            return None
        std_rows, s_rows = fused.rows(self.n)
        return self.take(self._product(self._w, z_mm, fused, std_rows, s_rows, False))

    def _product(
        self,
        w: FloatArray,
        z_mm: FloatArray,
        fused: FusedStep,
        std_rows: FloatArray,
        s_rows: FloatArray,
        frozen: bool,
    ) -> Proposal:
        """The step of every filter by one fused matrix out of the buffer ``w`` (N, 18),
        every row of ``z_mm`` finite; ``std_rows`` and ``s_rows`` (N, 3) are the result's."""
        w[:, 9:12] = z_mm
        # [x_k | 0 | y_k | S⁻¹ y_k] = [x_{k-1} | z_k | · | ·] · G, where per axis
        #   x_k = (I − K H) A x_{k-1} + K z_k   (= x⁻ + K (z − H x⁻), x⁻ = A x_{k-1})
        #   y_k = z_k − H A x_{k-1}             (the innovation)
        # ``ndarray.dot`` rather than ``@``: for these tiny operands the call overhead
        # dominates, and ``dot`` reaches BLAS with about half of it (measured).
        out = w.dot(fused.g)
        y = out[:, 12:15]
        # Positional: keyword construction of a NamedTuple costs ~0.4 µs, a tenth of
        # this whole step at N = 4.
        result = StepResult(
            out[:, 0:9:3],  # position_mm
            out[:, 1:9:3],  # velocity_mm_s
            std_rows,  # std_mm
            y,  # innovation_mm
            s_rows,  # innovation_var_mm2
            # NIS = yᵀ S⁻¹ y  (S diagonal across axes): one row-wise dot, the product
            # having already scaled the second factor
            _row_dot(y, out[:, 15:]),
            self._all_true,  # updated
            self._all_false,  # initialised
        )
        return Proposal(result, out, fused, frozen)

    def _next_step(self, g: int) -> FusedStep:
        """Group ``g``'s fused step for this frame: frozen, replayed or built."""
        source = self._sources[g]
        if source.frozen is not None:
            return source.frozen
        if source.pending:
            source.pending = False
            source.path, source.step = self._join_path(), 0
        blocks = self._blocks[self._dt_cached]
        if source.path is not None:
            return source.path.step(source.step, self.pg[g])
        return FusedStep.out_of(self.pg[g], self.r_mm2, blocks)

    def _join_path(self) -> StartPath | None:
        """The start path of a group that started on the last frame.

        A whole bank whose reference interval is not a whole number of microseconds
        (a tracker's jittering timestamps: a regular tracker's interval is, e.g.
        5000 µs at 200 fps) joins a path within ``DT_JITTER_RTOL`` of it and takes that
        path's interval as its reference, so that the streams of one jittering tracker
        share one path. Any other group joins the path of its exact interval, and
        stays the exact filter.
        """
        dt_s = self._dt_cached
        jittered = len(self._sources) == 1 and not _whole_microseconds(dt_s)
        path = self._start_path(DT_JITTER_RTOL if jittered else 0.0)
        if path is not None and path.dt_s != dt_s:
            self._rebase(path.dt_s)
        return path

    def _start_path(self, near_rtol: float = 0.0) -> StartPath | None:
        """``fused.start_path`` of this bank's configuration at its reference interval."""
        dt_s = self._dt_cached
        return start_path(
            self.noise,
            self.r_mm2,
            self.p0.diagonal(),
            dt_s,
            self._blocks[dt_s],
            near_rtol=near_rtol,
        )

    def _rebase(self, dt_s: float) -> None:
        """Make ``dt_s`` (within jitter of the reference) this frame's reference."""
        # The state has moved by (frame − old reference) and the step will move it by
        # the new reference: make up the difference, so that it still moves by the frame.
        self._advance_state(transition_block(self._dt_cached - dt_s))
        self._use_reference(dt_s)

    def _took_step(self, g: int, fused: FusedStep) -> None:
        """Group ``g`` updated by ``fused``: move along its path; freeze on convergence."""
        source = self._sources[g]
        if source.frozen is not None:
            return
        source.step += 1
        if fused.converged:
            path = source.path
            p_next = fused.p_next
            source.frozen = (
                path.frozen(p_next)
                if path is not None
                else FusedStep.out_of(p_next, self.r_mm2, self._blocks[self._dt_cached])
            )
            self._refresh_steady()

    def _refresh_steady(self) -> None:
        """Set up the single-group frozen fast path if the bank is in that state."""
        frozen = None
        if self._all_live and len(self._sources) == 1:
            frozen = self._sources[0].frozen
        if frozen is self._steady:
            return
        self._steady = frozen

    def _step_by_groups(self, z_mm: FloatArray) -> StepResult | None:
        """One product per covariance group, or None if the frame needs the general step.

        Applies when every live group is wholly seen (it updates by its fused step) or
        wholly unseen (it coasts), and no row without a filter is seen (nothing starts).
        A fiducial missing for a while, or the two groups after one filter restarted,
        are such frames, frame after frame.
        """
        seen = cast(list[bool], np.isfinite(z_mm).all(axis=1).tolist())
        if any(seen[row] for row in self._dead):
            return None
        updating: list[bool] = []
        for member in self._member_rows:
            in_view = [seen[row] for row in member]
            if all(in_view):
                updating.append(True)
            elif not any(in_view):
                updating.append(False)
            else:
                return None  # the group splits
        w = self._w
        out = w.copy()  # rows without a filter keep their NaN state
        n_groups = len(updating)
        # Per group, then spread to rows by ``group`` (a row without a filter, -1,
        # picks the extra last row: NaN).
        std_g = np.full((n_groups + 1, 3), np.nan)
        s_g = np.full((n_groups + 1, 3), np.nan)
        pg = self.pg
        changed = froze = False  # frozen groups leave their covariance as it is
        blocks = self._blocks[self._dt_cached]
        for g, (rows, updates) in enumerate(zip(self._members, updating, strict=True)):
            if updates:
                fused = self._next_step(g)
                block = w[rows]
                block[:, 9:12] = z_mm[rows]
                out[rows] = block.dot(fused.g)
                std_g[g], s_g[g] = fused.std_mm, fused.s_mm2
                if self._sources[g].frozen is None:
                    pg = pg if changed else pg.copy()
                    pg[g], changed = fused.p_next, True
                    self._took_step(g, fused)
                    froze |= self._sources[g].frozen is not None
            else:
                # Coasting: x⁻ = A x, P⁻ = A P Aᵀ + Q, and the group leaves any path.
                out[rows, :9] = w[rows, :9].dot(blocks.template[:9, :9])
                pg = pg if changed else pg.copy()
                pg[g], changed = predict_covariance(pg[g], blocks.a, blocks.q), True
                std_g[g] = np.sqrt(pg[g][:, 0, 0])
                self._sources[g] = _Source()
        self._w = out
        self.pg = pg
        group = self.group
        upd = np.array([*updating, False])[group]
        y = np.where(upd[:, None], out[:, 12:15], np.nan)
        s_rows = s_g[group]
        result = StepResult(
            out[:, 0:9:3],
            out[:, 1:9:3],
            std_g[group],
            y,
            s_rows,
            _row_dot(y, y / s_rows),
            upd,
            self._all_false,
        )
        if froze:
            # A group that has just converged may now equal another frozen one.
            self._merge_groups()
            self._after_regroup()
        return result

    # -- any other step: missing fiducials, restarts, several covariance groups ----------

    def _step_general(self, z_mm: FloatArray) -> StepResult:
        n, a, q = self.n, self._a, self._q
        # The last steady result handed out views of this buffer; updating it in place
        # would rewrite that result under its holder's feet.
        self._w = self._w.copy()
        x = self.x
        # x⁻_k = A x_{k-1}   (per axis; uninitialised rows stay NaN; ``dot`` treats the
        # stack as one (3N, 3) BLAS product, cheaper than ``@`` over N small matrices)
        x[...] = x.dot(a.T)
        # P⁻_k = A P_{k-1} Aᵀ + Q, then S, K and P per group and axis
        pg_prior = predict_covariance(self.pg, a, q)
        s_g, k_g, pg_post = update_per_axis(pg_prior, self.r_mm2)

        # Any non-finite coordinate means not seen: an inf must never enter a state.
        seen = cast(BoolArray, np.isfinite(z_mm).all(axis=1))
        if self._all_live and seen.all():
            # Every filter takes its measurement (the usual frame before the gain has
            # frozen, or with a jittering dt): no masks, and the groups stay as they are.
            group = self.group
            # y = z − H x⁻
            innovation = z_mm - x[:, :, 0]
            # x = x⁻ + K y
            x += k_g[group] * innovation[:, :, None]
            s_rows = s_g[group]
            self.pg = pg_post
            for source in self._sources:
                source.advance(self)
            if pg_post.shape[0] > 1:
                self._merge_groups()
            self._after_regroup()
            updated, started = seen, np.zeros(n, dtype=np.bool_)
        else:
            innovation, s_rows, updated, started = self._update_masked(
                z_mm, seen, k_g, s_g, pg_post, pg_prior
            )
        # NIS = yᵀ S⁻¹ y  (S diagonal across axes; NaN where not updated)
        nis = _row_dot(innovation, innovation / s_rows)

        # var(p) is P[0, 0] of each axis block
        if self._all_live:
            std = np.sqrt(self.pg[self.group, :, 0, 0])
        else:
            live = self.group != _UNINITIALISED
            std = np.full((n, 3), np.nan)
            std[live] = np.sqrt(self.pg[self.group[live], :, 0, 0])
        return StepResult(
            position_mm=x[:, :, 0].copy(),
            velocity_mm_s=x[:, :, 1].copy(),
            std_mm=std,
            innovation_mm=innovation,
            innovation_var_mm2=s_rows,
            nis=nis,
            updated=updated,
            initialised=started,
        )

    def _update_masked(
        self,
        z_mm: FloatArray,
        seen: BoolArray,
        k_g: FloatArray,
        s_g: FloatArray,
        pg_post: FloatArray,
        pg_prior: FloatArray,
    ) -> tuple[FloatArray, FloatArray, BoolArray, BoolArray]:
        """The update when some rows coast or start: (innovation, S, updated, started).

        ``x`` already holds the prediction; ``k_g``, ``s_g``, ``pg_post`` and ``pg_prior``
        are per group. Rows that coast or start have NaN innovation and S.
        """
        x, group = self.x, self.group
        live = group != _UNINITIALISED
        upd = seen & live
        start = seen & ~live
        not_updated = ~upd[:, None]
        if upd.any():
            # y = z − H x⁻, set to 0 where the filter does not update so that K y below
            # leaves those rows exactly as predicted (uninitialised rows stay NaN). The
            # group of an uninitialised row (-1) picks some group's K: multiplied by 0.
            y = np.where(not_updated, 0.0, z_mm - x[:, :, 0])
            # x = x⁻ + K y
            x += k_g[group] * y[:, :, None]
            innovation = np.where(not_updated, np.nan, y)
            s_rows = np.where(not_updated, np.nan, s_g[group])
        else:
            innovation = np.full((self.n, 3), np.nan)
            s_rows = np.full((self.n, 3), np.nan)
        self._regroup(upd, live & ~seen, start, pg_post, pg_prior)
        if start.any():
            # x_0 = [z, 0, 0] per axis, P_0 = the configured diagonal
            x[start] = 0.0
            x[start, :, 0] = z_mm[start]
        return innovation, s_rows, upd, start

    # -- covariance-group bookkeeping -------------------------------------------------

    def _regroup(
        self,
        upd: BoolArray,
        coast: BoolArray,
        start: BoolArray,
        pg_post: FloatArray,
        pg_prior: FloatArray,
    ) -> None:
        """Give each row the covariance its own history implies.

        Rows of one group that all updated (or all coasted) stay together; a group
        whose rows did different things splits in two; started rows form a new group
        holding ``P0``. Without a split or a start the groups keep their rows, which
        spares the relabelling.
        """
        n_groups = pg_prior.shape[0]
        if not start.any():
            # Which groups had rows update, and which had rows coast.
            upd_g = np.zeros(n_groups, dtype=np.bool_)
            upd_g[self.group[upd]] = True
            coast_g = np.zeros(n_groups, dtype=np.bool_)
            coast_g[self.group[coast]] = True
            if not (upd_g & coast_g).any():
                # No group split (the usual case: the same fiducials missing frame after
                # frame): each group keeps its rows, posterior or prior as its rows did.
                self.pg = np.where(upd_g[:, None, None, None], pg_post, pg_prior)
                for g, updated in enumerate(upd_g.tolist()):
                    if updated:
                        self._sources[g].advance(self)
                    else:
                        self._sources[g] = _Source()
                # Only groups that update converge towards each other: with fewer than
                # two, a merge cannot succeed, and skipping the check loses nothing.
                if np.count_nonzero(upd_g) > 1:
                    self._merge_groups()
                self._after_regroup()
                return
        # Candidates: [0, G) updated copies, [G, 2G) coasted copies, 2G a fresh start.
        p0_axes = np.broadcast_to(self.p0, (1, 3, 3, 3))
        candidates = np.concatenate([pg_post, pg_prior, p0_axes])
        key = np.full(self.n, _UNINITIALISED, dtype=np.intp)
        key[upd] = self.group[upd]
        key[coast] = self.group[coast] + n_groups
        key[start] = 2 * n_groups
        assigned = key >= 0
        used, inverse = np.unique(key[assigned], return_inverse=True)
        self.pg = candidates[used]
        self.group = np.full(self.n, _UNINITIALISED, dtype=np.intp)
        self.group[assigned] = inverse.reshape(-1)
        sources = []
        for u in used.tolist():
            if u < n_groups:  # the rows of old group u that updated: its history goes on
                sources.append(self._sources[u].advanced(self))
            else:  # rows that coasted leave any path; started rows may join one
                sources.append(_Source(pending=u == 2 * n_groups))
        self._sources = sources
        self._merge_groups()
        self._after_regroup()

    def _merge_groups(self) -> None:
        """Fold groups whose covariances have converged onto an earlier equal one."""
        n_groups = self.pg.shape[0]
        if n_groups < 2:
            return
        flat = self.pg.reshape(n_groups, -1)
        scale = np.abs(flat).max(axis=1)
        # Compare every group with every other; G is small (≤ N, usually 1–3).
        diff = np.abs(flat[:, None, :] - flat[None, :, :]).max(axis=2)
        # Frozen groups no longer move: two of them sit at the same steady state to the
        # distance their convergence test leaves, and merge at that looser tolerance.
        frozen = np.array([source.frozen is not None for source in self._sources])
        rtol = np.where(frozen[:, None] & frozen[None, :], FROZEN_MERGE_RTOL, MERGE_RTOL)
        close = diff <= rtol * scale[:, None]
        first_equal = close.argmax(axis=1)  # the first group equal to each one
        if (first_equal == np.arange(n_groups)).all():
            return
        live = self.group != _UNINITIALISED
        self.group[live] = first_equal[self.group[live]]
        self._compact_groups()

    def _compact_groups(self) -> None:
        """Drop groups no row refers to and renumber the rest from 0."""
        live = self.group != _UNINITIALISED
        used, inverse = np.unique(self.group[live], return_inverse=True)
        if used.shape[0] == self.pg.shape[0]:
            return
        self.pg = self.pg[used]
        self.group[live] = inverse.reshape(-1)
        self._sources = [self._sources[u] for u in used.tolist()]

    def _after_regroup(self) -> None:
        """Refresh what is derived from ``group``: liveness, members, the fast path."""
        group: list[int] = self.group.tolist()
        self._all_live = _UNINITIALISED not in group
        members: list[list[int]] = [[] for _ in self._sources]
        self._dead = []
        for row, g in enumerate(group):
            (self._dead if g == _UNINITIALISED else members[g]).append(row)
        self._member_rows = members
        self._members = [np.array(rows, dtype=np.intp) for rows in members]
        self._refresh_steady()


#: The last ``(delta_s, A(delta_s))`` made by ``_jitter_block``: one slot, replaced
#: whole (a single assignment, so threads see either the old pair or the new one).
_last_jitter: list[tuple[float, FloatArray]] = [(math.nan, np.eye(3))]


def _jitter_block(delta_s: float) -> FloatArray:
    """``A(delta_s)`` (3, 3), read-only; the last one is kept, for the other banks of
    the same frame (the two of the motion-adaptive filter move by the same jitter)."""
    last_delta, block = _last_jitter[0]
    if delta_s != last_delta:
        block = transition_block(delta_s)
        block.flags.writeable = False
        _last_jitter[0] = (delta_s, block)  # one assignment: safe between threads
    return block


def _whole_microseconds(dt_s: float) -> bool:
    """Whether ``dt_s`` is a whole number of microseconds (to a nanosecond)."""
    us = dt_s * 1e6
    return abs(us - round(us)) < 1e-3


@dataclass(slots=True)
class _Source:
    """Where a covariance group's next fused step comes from.

    ``frozen``: its covariance has converged and every step is this one. ``path`` and
    ``step``: it follows a shared start path (``fused.start_path``) at that step.
    ``pending``: it started on the last frame and joins the start path of the interval
    it first updates at. None of these: each step is built from its covariance.
    """

    path: StartPath | None = None
    step: int = 0
    frozen: FusedStep | None = None
    pending: bool = False

    def advance(self, bank: FilterBank) -> None:
        """The group took a general (exact) step with every row updated."""
        if self.pending:
            self.pending = False
            # This step ran at the bank's reference: only that interval's own path.
            self.path = bank._start_path()
            self.step = 1
        elif self.path is not None:
            self.step += 1

    def advanced(self, bank: FilterBank) -> _Source:
        """A copy of this source, advanced by one updated step."""
        copy = _Source(self.path, self.step, self.frozen, self.pending)
        copy.advance(bank)
        return copy
