"""Covariance groups: the filters of a bank that share one covariance.

``P`` never depends on the measured values, only on ``dt``, ``Q``, ``R`` and on which
frames updated the filter. Filters started on the same frame and seen on the same
frames therefore carry the *same* covariance and gain: a bank keeps one covariance per
group of them (``pg``, (G, 3, 3, 3): group × axis × state × state) and which group
each filter is in (``group``, (N,), ``UNINITIALISED`` for a row without a filter). A
group splits when some of its rows are missed or restarted; groups merge back once
their covariances agree to ``MERGE_RTOL`` (``FROZEN_MERGE_RTOL`` for two frozen ones),
which keeps the count small in a long session (usually 1–3).

Each group also knows where its next fused step comes from (``Source``): frozen (its
covariance has converged), replayed from a start path (``cache.StartPath``), or built
from its covariance.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .cache import StartPath
from .fused import MERGE_RTOL, Blocks, FusedStep

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.intp]

#: ``group`` of a row without a filter.
UNINITIALISED = -1
#: Relative agreement at which two *frozen* covariance groups are one. A group freezes
#: once a step moves its covariance by less than ``MERGE_RTOL``, which leaves it within
#: ``MERGE_RTOL / (1 − λ)`` of the steady state (λ the recursion's contraction per
#: step: 1 − λ ≈ 0.008 for the paper's Q at 200 fps, so ~10⁻¹¹); two frozen groups
#: at the same steady state agree to that, not to ``MERGE_RTOL``.
FROZEN_MERGE_RTOL = 1e-10

#: The start path at the bank's reference interval, looked up (or made) when a group
#: that has just started takes its first step.
PathLookup = Callable[[], StartPath | None]


@dataclass(slots=True)
class Source:
    """Where a covariance group's next fused step comes from.

    ``frozen``: its covariance has converged and every step is this one. ``path`` and
    ``step``: it follows a shared start path at that step. ``pending``: it started on
    the last frame and joins the start path of the interval it first updates at. None
    of these: each step is built from its covariance.
    """

    path: StartPath | None = None
    step: int = 0
    frozen: FusedStep | None = None
    pending: bool = False

    def advance(self, path_now: PathLookup) -> None:
        """The group took a general (exact) step with every row updated."""
        if self.pending:
            self.pending = False
            # This step ran at the bank's reference: only that interval's own path.
            self.path = path_now()
            self.step = 1
        elif self.path is not None:
            self.step += 1

    def advanced(self, path_now: PathLookup) -> Source:
        """A copy of this source, advanced by one updated step."""
        copy = Source(self.path, self.step, self.frozen, self.pending)
        copy.advance(path_now)
        return copy


class CovarianceGroups:
    """Which rows share a covariance, the covariances, and each group's source.

    Attributes:
        group: each row's group, (N,); ``UNINITIALISED`` where there is no filter.
        pg: the covariance of each group per axis, (G, 3, 3, 3).
        sources: where each group's next fused step comes from, G of them.
        all_live: every row holds a filter.
        members: each group's rows, G arrays of row indices (and ``member_rows``, the
            same as lists); ``dead``: the rows without a filter.
        steady: the frozen step when the bank is one frozen group with every row live
            (its fastest step), else None.

    Args:
        n: rows (fiducials).
        p0: the covariance a filter starts with, per axis (3, 3).
    """

    def __init__(self, n: int, p0: FloatArray) -> None:
        self.n = n
        self.p0 = p0
        self.group = np.full(n, UNINITIALISED, dtype=np.intp)
        self.pg = np.empty((0, 3, 3, 3))
        self.sources: list[Source] = []
        self.all_live = n == 0
        self.members: list[IntArray] = []
        self.member_rows: list[list[int]] = []
        self.dead: list[int] = list(range(n))
        self.steady: FusedStep | None = None

    @property
    def live(self) -> BoolArray:
        """Rows that hold a filter, (N,)."""
        mask: BoolArray = self.group != UNINITIALISED
        return mask

    def reset(self, rows: BoolArray | IntArray | slice) -> None:
        """``rows`` hold no filter any more."""
        self.group[rows] = UNINITIALISED
        self.compact()
        self.refresh()

    def start(self, rows: IntArray) -> None:
        """``rows`` (which hold none) start a filter with ``P0``, in a group of their own
        that joins the start path at its next update."""
        self.pg = np.concatenate([self.pg, np.broadcast_to(self.p0, (1, 3, 3, 3))])
        self.group[rows] = self.pg.shape[0] - 1
        self.sources.append(Source(pending=True))
        self.merge()
        self.refresh()

    def new_interval(self) -> None:
        """The reference interval changed: frozen steps and paths are for one interval;
        a group that has just started still joins the path of the interval it first
        updates at."""
        self.sources = [Source(pending=source.pending) for source in self.sources]
        self.steady = None

    def all_updated(self, pg_post: FloatArray, path_now: PathLookup) -> None:
        """Every row updated by a general step: each group takes its posterior."""
        self.pg = pg_post
        for source in self.sources:
            source.advance(path_now)
        if pg_post.shape[0] > 1:
            self.merge()
        self.refresh()

    def took(self, g: int, fused: FusedStep, r_mm2: FloatArray, blocks: Blocks) -> None:
        """Group ``g`` updated by ``fused``: it moves along its path and freezes on
        convergence (``r_mm2`` (3,) and ``blocks`` build its frozen step off a path)."""
        source = self.sources[g]
        if source.frozen is not None:
            return
        source.step += 1
        if fused.converged:
            path = source.path
            p_next = fused.p_next
            source.frozen = (
                path.frozen(p_next) if path is not None else FusedStep.out_of(p_next, r_mm2, blocks)
            )
            self.refresh_steady()

    def regroup(
        self,
        upd: BoolArray,
        coast: BoolArray,
        start: BoolArray,
        pg_post: FloatArray,
        pg_prior: FloatArray,
        path_now: PathLookup,
    ) -> None:
        """Give each row the covariance its own history implies, after a general step.

        ``upd``, ``coast``, ``start`` (N,): the rows that updated, coasted and started;
        ``pg_post`` and ``pg_prior`` the step's posterior and prior per group. Rows of
        one group that all updated (or all coasted) stay together; a group whose rows
        did different things splits in two; started rows form a new group holding
        ``P0``. Without a split or a start the groups keep their rows, which spares the
        relabelling.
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
                        self.sources[g].advance(path_now)
                    else:
                        self.sources[g] = Source()
                # Only groups that update converge towards each other: with fewer than
                # two, a merge cannot succeed, and skipping the check loses nothing.
                if np.count_nonzero(upd_g) > 1:
                    self.merge()
                self.refresh()
                return
        # Candidates: [0, G) updated copies, [G, 2G) coasted copies, 2G a fresh start.
        p0_axes = np.broadcast_to(self.p0, (1, 3, 3, 3))
        candidates = np.concatenate([pg_post, pg_prior, p0_axes])
        key = np.full(self.n, UNINITIALISED, dtype=np.intp)
        key[upd] = self.group[upd]
        key[coast] = self.group[coast] + n_groups
        key[start] = 2 * n_groups
        assigned = key >= 0
        used, inverse = np.unique(key[assigned], return_inverse=True)
        self.pg = candidates[used]
        self.group = np.full(self.n, UNINITIALISED, dtype=np.intp)
        self.group[assigned] = inverse.reshape(-1)
        sources = []
        for u in used.tolist():
            if u < n_groups:  # the rows of old group u that updated: its history goes on
                sources.append(self.sources[u].advanced(path_now))
            else:  # rows that coasted leave any path; started rows may join one
                sources.append(Source(pending=u == 2 * n_groups))
        self.sources = sources
        self.merge()
        self.refresh()

    def merge(self) -> None:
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
        frozen = np.array([source.frozen is not None for source in self.sources])
        rtol = np.where(frozen[:, None] & frozen[None, :], FROZEN_MERGE_RTOL, MERGE_RTOL)
        close = diff <= rtol * scale[:, None]
        first_equal = close.argmax(axis=1)  # the first group equal to each one
        if (first_equal == np.arange(n_groups)).all():
            return
        live = self.group != UNINITIALISED
        self.group[live] = first_equal[self.group[live]]
        self.compact()

    def compact(self) -> None:
        """Drop groups no row refers to and renumber the rest from 0."""
        live = self.group != UNINITIALISED
        used, inverse = np.unique(self.group[live], return_inverse=True)
        if used.shape[0] == self.pg.shape[0]:
            return
        self.pg = self.pg[used]
        self.group[live] = inverse.reshape(-1)
        self.sources = [self.sources[u] for u in used.tolist()]

    def refresh(self) -> None:
        """Refresh what is derived from ``group``: liveness, members, the steady step."""
        group: list[int] = self.group.tolist()
        self.all_live = UNINITIALISED not in group
        members: list[list[int]] = [[] for _ in self.sources]
        self.dead = []
        for row, g in enumerate(group):
            (self.dead if g == UNINITIALISED else members[g]).append(row)
        self.member_rows = members
        self.members = [np.array(rows, dtype=np.intp) for rows in members]
        self.refresh_steady()

    def refresh_steady(self) -> None:
        """Set ``steady`` if the bank is one frozen group with every row live."""
        frozen = None
        if self.all_live and len(self.sources) == 1:
            frozen = self.sources[0].frozen
        if frozen is not self.steady:
            self.steady = frozen
