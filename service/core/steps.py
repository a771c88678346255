"""The three ways a ``FilterBank`` steps its filters, as functions of its buffer, and
what its steps and its prediction report.

* ``product``: one covariance for every filter and every fiducial seen: the whole step
  is one (N, 18) × (18, 18) product with the group's fused step (``fused.py``).
* ``group_products``: several groups, each wholly seen (one product per group) or
  wholly unseen (it coasts); nothing starts.
* ``general_step``: anything else (missing fiducials, restarts, groups that split), by
  the equations of ``equations.py`` per group and a masked state update.

The bank decides which applies (``FilterBank.step``) and owns what they change: its
buffer (one row per fiducial: the state ``[p, v, a]`` of x, y, z, then this frame's
``z``, ``y`` and ``S⁻¹ y``, 18 columns) and its ``CovarianceGroups``. Each function
returns the next buffer (a fresh array: earlier results hold views of the old one).

Shapes: ``N`` fiducials; ``z_mm`` (N, 3) mm, a row with any non-finite coordinate not
seen.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple, cast

import numpy as np
from numpy.typing import NDArray

from .equations import nis_of, predict_covariance, update_per_axis
from .fused import Blocks, FusedStep
from .groups import UNINITIALISED, CovarianceGroups, PathLookup, Source

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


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


class Prior(NamedTuple):
    """A bank's prediction for the coming frame, per fiducial (``FilterBank.predict``).

    Attributes:
        position_mm: ``H·A·x``, (N, 3); NaN for uninitialised filters.
        var_mm2: innovation variance ``S = H·P⁻·Hᵀ + R`` per axis, (N, 3).
    """

    position_mm: FloatArray
    var_mm2: FloatArray


def product(
    w: FloatArray,
    z_mm: FloatArray,
    fused: FusedStep,
    frozen: bool,
    all_true: BoolArray,
    all_false: BoolArray,
) -> Proposal:
    """The step of every filter by one fused matrix out of the buffer ``w`` (N, 18),
    every row of ``z_mm`` finite; ``all_true`` and ``all_false`` (N,) are shared
    read-only answers."""
    std_rows, s_rows = fused.rows(w.shape[0])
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
        nis_of(y, out[:, 15:]),  # the product has already scaled the second factor
        all_true,  # updated
        all_false,  # initialised
    )
    return Proposal(result, out, fused, frozen)


def group_products(
    w: FloatArray,
    z_mm: FloatArray,
    groups: CovarianceGroups,
    blocks: Blocks,
    next_step: Callable[[int], FusedStep],
    took: Callable[[int, FusedStep], None],
    all_false: BoolArray,
) -> tuple[FloatArray, StepResult] | None:
    """One product per covariance group, or None if the frame needs the general step.

    Applies when every live group is wholly seen (it updates by its fused step,
    ``next_step(g)``, and ``took(g, fused)`` after) or wholly unseen (it coasts by
    ``blocks``, the reference interval's), and no row without a filter is seen
    (nothing starts). A fiducial missing for a while, or the two groups after one
    filter restarted, are such frames, frame after frame.
    """
    seen = cast(list[bool], np.isfinite(z_mm).all(axis=1).tolist())
    if any(seen[row] for row in groups.dead):
        return None
    updating: list[bool] = []
    for member in groups.member_rows:
        in_view = [seen[row] for row in member]
        if all(in_view):
            updating.append(True)
        elif not any(in_view):
            updating.append(False)
        else:
            return None  # the group splits
    out = w.copy()  # rows without a filter keep their NaN state
    n_groups = len(updating)
    # Per group, then spread to rows by ``group`` (a row without a filter, -1, picks the
    # extra last row: NaN).
    std_g = np.full((n_groups + 1, 3), np.nan)
    s_g = np.full((n_groups + 1, 3), np.nan)
    pg = groups.pg
    changed = froze = False  # frozen groups leave their covariance as it is
    for g, (rows, updates) in enumerate(zip(groups.members, updating, strict=True)):
        if updates:
            fused = next_step(g)
            block = w[rows]
            block[:, 9:12] = z_mm[rows]
            out[rows] = block.dot(fused.g)
            std_g[g], s_g[g] = fused.std_mm, fused.s_mm2
            if groups.sources[g].frozen is None:
                pg = pg if changed else pg.copy()
                pg[g], changed = fused.p_next, True
                took(g, fused)
                froze |= groups.sources[g].frozen is not None
        else:
            # Coasting: x⁻ = A x, P⁻ = A P Aᵀ + Q, and the group leaves any path.
            out[rows, :9] = w[rows, :9].dot(blocks.template[:9, :9])
            pg = pg if changed else pg.copy()
            pg[g], changed = predict_covariance(pg[g], blocks.a, blocks.q), True
            std_g[g] = np.sqrt(pg[g][:, 0, 0])
            groups.sources[g] = Source()
    groups.pg = pg
    group = groups.group
    upd = np.array([*updating, False])[group]
    y = np.where(upd[:, None], out[:, 12:15], np.nan)
    s_rows = s_g[group]
    result = StepResult(
        out[:, 0:9:3],
        out[:, 1:9:3],
        std_g[group],
        y,
        s_rows,
        nis_of(y, y / s_rows),
        upd,
        all_false,
    )
    if froze:
        # A group that has just converged may now equal another frozen one.
        groups.merge()
        groups.refresh()
    return out, result


def general_step(
    w: FloatArray,
    z_mm: FloatArray,
    groups: CovarianceGroups,
    a: FloatArray,
    q: FloatArray,
    r_mm2: FloatArray,
    path_now: PathLookup,
) -> tuple[FloatArray, StepResult]:
    """Any step: missing fiducials, restarts, several covariance groups.

    ``a`` and ``q`` (3, 3) are the reference interval's, ``r_mm2`` (3,) the measurement
    variance, ``path_now`` the start path a group that has just started joins.
    """
    # The last product handed out views of this buffer; updating it in place would
    # rewrite that result under its holder's feet.
    w = w.copy()
    n = w.shape[0]
    x = w[:, :9].reshape(n, 3, 3)
    # x⁻_k = A x_{k-1}   (per axis; uninitialised rows stay NaN; ``dot`` treats the
    # stack as one (3N, 3) BLAS product, cheaper than ``@`` over N small matrices)
    x[...] = x.dot(a.T)
    # P⁻_k = A P_{k-1} Aᵀ + Q, then S, K and P per group and axis
    pg_prior = predict_covariance(groups.pg, a, q)
    s_g, k_g, pg_post = update_per_axis(pg_prior, r_mm2)

    # Any non-finite coordinate means not seen: an inf must never enter a state.
    seen = cast(BoolArray, np.isfinite(z_mm).all(axis=1))
    if groups.all_live and seen.all():
        # Every filter takes its measurement (the usual frame before the gain has
        # frozen, or with a jittering dt): no masks, and the groups stay as they are.
        group = groups.group
        # y = z − H x⁻
        innovation = z_mm - x[:, :, 0]
        # x = x⁻ + K y
        x += k_g[group] * innovation[:, :, None]
        s_rows = s_g[group]
        groups.all_updated(pg_post, path_now)
        updated, started = seen, np.zeros(n, dtype=np.bool_)
    else:
        innovation, s_rows, updated, started = _update_masked(
            x, z_mm, seen, groups, k_g, s_g, pg_post, pg_prior, path_now
        )
    # NIS = yᵀ S⁻¹ y  (S diagonal across axes; NaN where not updated)
    nis = nis_of(innovation, innovation / s_rows)

    # var(p) is P[0, 0] of each axis block
    if groups.all_live:
        std = np.sqrt(groups.pg[groups.group, :, 0, 0])
    else:
        live = groups.group != UNINITIALISED
        std = np.full((n, 3), np.nan)
        std[live] = np.sqrt(groups.pg[groups.group[live], :, 0, 0])
    return w, StepResult(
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
    x: FloatArray,
    z_mm: FloatArray,
    seen: BoolArray,
    groups: CovarianceGroups,
    k_g: FloatArray,
    s_g: FloatArray,
    pg_post: FloatArray,
    pg_prior: FloatArray,
    path_now: PathLookup,
) -> tuple[FloatArray, FloatArray, BoolArray, BoolArray]:
    """The update when some rows coast or start: (innovation, S, updated, started).

    ``x`` (N, 3, 3) already holds the prediction; ``k_g``, ``s_g``, ``pg_post`` and
    ``pg_prior`` are per group. Rows that coast or start have NaN innovation and S.
    """
    group = groups.group
    live = group != UNINITIALISED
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
        innovation = np.full((x.shape[0], 3), np.nan)
        s_rows = np.full((x.shape[0], 3), np.nan)
    groups.regroup(upd, live & ~seen, start, pg_post, pg_prior, path_now)
    if start.any():
        # x_0 = [z, 0, 0] per axis, P_0 = the configured diagonal
        x[start] = 0.0
        x[start, :, 0] = z_mm[start]
    return innovation, s_rows, upd, start
