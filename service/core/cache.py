"""What the filter banks of one owner share: start paths and the last jitter block.

The covariance never depends on the measured values, only on ``Q``, ``R``, ``P0``, the
frame interval and which frames updated. So the path ``P₀ = P0, P₁, P₂, …`` of filters
that all started on one frame and then updated on every frame at one interval is the
same for every bank with that configuration: every array that enters the camera's view
whole, every stream that restarts, and the still model of the motion-adaptive filter
each time it is restarted. A ``StartPath`` memoises it: the first bank to reach step
``j`` builds its fused step, later ones replay it, bit for bit the same numbers. With
the paper's ``Q`` that path is ~4000 steps (20 s at 200 fps) before the gain freezes.

A ``FilterCache`` is an object handed in, never a module global: whoever builds
trackers owns one (one per service instance, ``assembly.build_tracker``), and a
tracker built without one makes its own. Two instances in one process, or two tests in
one run, never see each other's paths.

One thread at a time: the service steps every stream on its one worker thread, and the
core takes no lock. (A path's steps are added with ``dict.setdefault``, so two banks
building step ``j`` get the one stored first; but ``StartPaths.path`` reorders and
evicts paths, which two threads must not do at once.)
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from .fused import Blocks, FusedStep
from .noise import ProcessNoise, transition_block

FloatArray = NDArray[np.float64]

#: Longest start path kept (steps); beyond it, banks build their own steps. The paper's
#: Q converges in ~4000 steps at 200 fps; 12 000 is a minute at 200 fps.
MAX_PATH_STEPS = 12_000
#: Configurations, and intervals per configuration, whose start paths are kept.
MAX_PATHS = 8
#: Steps kept over all start paths of one cache (~3 KB each, so ~50 MB): the paper's Q
#: and the white jerk model of one configuration keep ~4200; beyond it, banks build
#: their steps.
MAX_KEPT_STEPS = 16_000


class StartPath:
    """The shared covariance path of banks whose filters all started on one frame.

    ``step(j, p)`` is the step out of ``P_j`` (``P_0`` = the configured ``P0``): built
    from ``p`` (the caller's own ``P_j``, equal to the path's) by the first bank to get
    there, kept, and handed to the others as it is (laying a gain out as a matrix costs
    as much as the rest of a bank's step, so the matrix is what is kept, ~3 KB a step,
    within the cache's budget for all paths). ``frozen`` is the step every bank keeps
    once the path has converged. A path dropped from its cache is closed: banks that
    hold it replay what it has and build the rest themselves.
    """

    def __init__(self, r_mm2: FloatArray, blocks: Blocks, dt_s: float, owner: StartPaths) -> None:
        self.dt_s = dt_s
        self._r_mm2 = r_mm2
        self._blocks = blocks
        self._owner = owner
        self._steps: dict[int, FusedStep] = {}
        self._frozen: dict[int, FusedStep] = {}
        self.closed = False

    def step(self, j: int, p: FloatArray) -> FusedStep:
        """The step out of ``P_j``; ``p`` is ``P_j`` per axis (3, 3, 3)."""
        found = self._steps.get(j)
        if found is not None:
            return found
        fused = FusedStep.out_of(p, self._r_mm2, self._blocks)
        if j < MAX_PATH_STEPS and not self.closed and self._owner.take_step():
            fused = self._steps.setdefault(j, fused)
        return fused

    def __len__(self) -> int:
        """Steps stored."""
        return len(self._steps)

    def frozen(self, p: FloatArray) -> FusedStep:
        """The step of every frame after convergence, out of the converged ``p``."""
        found = self._frozen.get(0)
        if found is not None:
            return found
        return self._frozen.setdefault(0, FusedStep.out_of(p, self._r_mm2, self._blocks))


class StartPaths:
    """The start paths of every configuration ``(noise, R, P0)`` and reference interval.

    Args:
        max_kept_steps: steps kept over all paths. Counted without a lock: under
            threads two banks may both take the last place, so it bounds memory rather
            than counting it exactly. A path dropped is closed and keeps no more steps,
            and its steps are given back.
    """

    def __init__(self, max_kept_steps: int = MAX_KEPT_STEPS) -> None:
        self.max_kept_steps = max_kept_steps
        #: Steps the paths keep now.
        self.kept = 0
        self._paths: dict[tuple[object, ...], dict[float, StartPath]] = {}

    def take_step(self) -> bool:
        """Count one more kept step; False if the budget is spent."""
        if self.kept >= self.max_kept_steps:
            return False
        self.kept += 1
        return True

    def path(
        self,
        noise: ProcessNoise,
        r_mm2: FloatArray,
        p0_diag: FloatArray,
        dt_s: float,
        blocks: Blocks,
        *,
        near_rtol: float = 0.0,
    ) -> StartPath | None:
        """The start path of ``(noise, R, P0)`` at the reference interval ``dt_s``
        (``blocks`` are those of ``dt_s``), created if there is none.

        With ``near_rtol``, a path whose interval is within that relative distance of
        ``dt_s`` is returned if there is none at ``dt_s`` itself; the caller then takes
        the path's ``dt_s`` as its reference interval. None for a noise model that
        cannot be a dictionary key: the bank then builds every step itself.
        """
        key = (noise, tuple(r_mm2.tolist()), tuple(p0_diag.tolist()))
        try:
            paths = self._paths.get(key)
        except TypeError:
            return None
        if paths is None:
            if len(self._paths) >= MAX_PATHS:
                self.forget()  # banks that hold a path keep it; new ones start afresh
            paths = self._paths.setdefault(key, {})
        found = dt_s
        if found not in paths and near_rtol > 0.0:
            found = next((dt for dt in list(paths) if abs(dt - dt_s) <= near_rtol * dt_s), dt_s)
        path = paths.pop(found, None)
        if path is None:
            # Least recently used first: shed frames and gaps bring odd intervals (0.01,
            # 0.015, 0.1 s …) that must not push out the tracker's own one.
            while len(paths) >= MAX_PATHS:
                self._close([paths.pop(next(iter(paths)))])
            path = StartPath(r_mm2, blocks, dt_s, self)
        paths[found] = path  # the most recently used, last
        return path

    def forget(self) -> None:
        """Drop every start path (benchmarks time a first stream with it)."""
        configurations = list(self._paths.values())
        self._paths.clear()
        for paths in configurations:
            self._close(list(paths.values()))

    def _close(self, dropped: list[StartPath]) -> None:
        """Close dropped paths and give their steps back to the budget."""
        for path in dropped:
            path.closed = True
            self.kept -= len(path)


class FilterCache:
    """What the banks of the trackers built by one owner share.

    Attributes:
        paths: the start paths.

    Args:
        max_kept_steps: the start paths' budget of kept steps.
    """

    def __init__(self, max_kept_steps: int = MAX_KEPT_STEPS) -> None:
        self.paths = StartPaths(max_kept_steps)
        # The last (delta_s, A(delta_s)): one slot, replaced whole (a single assignment,
        # so threads see either the old pair or the new one).
        self._jitter: tuple[float, FloatArray] = (math.nan, np.eye(3))

    def jitter_block(self, delta_s: float) -> FloatArray:
        """``A(delta_s)`` (3, 3), read-only; the last one is kept, for the other banks of
        the same frame (those of the motion-adaptive filter move by the same jitter)."""
        last_delta, block = self._jitter
        if delta_s != last_delta:
            block = transition_block(delta_s)
            block.flags.writeable = False
            self._jitter = (delta_s, block)
        return block
