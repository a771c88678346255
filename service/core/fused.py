"""A bank step as one matrix product, and the covariance path that banks share.

When every filter of a ``FilterBank`` has the same covariance (one group, every
fiducial seen), a whole step of ``N`` fiducials, ``x_k = A x + K (z − H A x)`` with the
innovation ``y`` and ``S⁻¹ y`` beside it, is a single (N, 18) × (18, 18) product. This
module builds that (18, 18) matrix (``FusedStep``) out of a posterior covariance.

The covariance never depends on the measured values, only on ``Q``, ``R``, ``P0``, the
frame interval and which frames updated. So the path ``P₀ = P0, P₁, P₂, …`` of filters
that all started on one frame and then updated on every frame at one interval is the
same for every bank with that configuration: every array that enters the camera's view
whole, every stream that restarts, and the still model of the motion-adaptive filter
each time it is restarted. ``start_path`` memoises it (``StartPath``): the first bank
to reach step ``j`` builds it, later ones replay it (within ``MAX_KEPT_STEPS``), bit for
bit the same numbers. With the paper's ``Q`` that path is ~4000 steps (20 s at 200 fps)
before the gain freezes.

Row-vector layout of one fiducial in the bank's buffer, 18 columns: the state
``[p, v, a]`` of x, y, z (9), this frame's ``z`` (3), ``y`` (3), ``S⁻¹ y`` (3).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from .equations import AxisGain, predict_covariance, update_per_axis
from .noise import ProcessNoise, transition_block

FloatArray = NDArray[np.float64]

#: Relative agreement at which a covariance has converged (one step moves it by less),
#: and at which two covariance groups are treated as one. Far below anything the
#: measurements can resolve; it only bounds the bookkeeping.
MERGE_RTOL = 1e-13

#: Columns of a bank's buffer: state (9), z (3), y (3), S⁻¹ y (3).
WIDTH = 18

#: Longest start path kept (steps); beyond it, banks build their own steps. The paper's
#: Q converges in ~4000 steps at 200 fps; 12 000 is a minute at 200 fps.
MAX_PATH_STEPS = 12_000
#: Configurations, and intervals per configuration, whose start paths are kept.
_MAX_PATHS = 8
#: Steps kept over all start paths (~3 KB each, so ~50 MB): the paper's Q and the white
#: jerk model of one configuration keep ~4200; beyond it, banks build their steps.
MAX_KEPT_STEPS = 16_000


class _KeptSteps:
    """How many steps the paths in the registry keep, against ``MAX_KEPT_STEPS``.

    Counted without a lock (the core takes none): under threads two banks may both
    take the last place, so it bounds memory rather than counting it exactly. A path
    dropped from the registry is closed and keeps no more steps, and its steps are
    given back.
    """

    def __init__(self) -> None:
        self.count = 0

    def take(self) -> bool:
        """Count one more kept step; False if the budget is spent."""
        if self.count >= MAX_KEPT_STEPS:
            return False
        self.count += 1
        return True


_kept_steps = _KeptSteps()

# Where the per-axis parts sit in the fused matrix, as flat indices: the state block of
# axis ``i`` is rows and columns 3i..3i+2, its measurement row is 9 + i.
_AXIS = np.arange(3)[:, None, None]
_STATE_BLOCKS = (
    (3 * _AXIS + np.arange(3)[None, :, None]) * WIDTH + 3 * _AXIS + np.arange(3)[None, None, :]
).ravel()
_GAIN_ROWS = (
    (9 + np.arange(3)[:, None]) * WIDTH + 3 * np.arange(3)[:, None] + np.arange(3)
).ravel()


def has_converged(p_before: FloatArray, p_after: FloatArray) -> bool:
    """Whether one step moved the per-axis covariance (3, 3, 3) by < ``MERGE_RTOL``."""
    return bool(np.abs(p_after - p_before).max() <= MERGE_RTOL * np.abs(p_after).max())


class Blocks(NamedTuple):
    """What one reference interval fixes: ``A`` and ``Q`` per axis (3, 3), and the
    parts of the fused step matrix that do not depend on the gain (18, 18)."""

    a: FloatArray
    q: FloatArray
    template: FloatArray

    @staticmethod
    def over(dt_s: float, noise: ProcessNoise) -> Blocks:
        """The blocks of a step of ``dt_s`` seconds under ``noise``."""
        a = transition_block(dt_s)
        template = np.zeros((WIDTH, WIDTH))
        for axis in range(3):
            block = slice(3 * axis, 3 * axis + 3)
            # x⁻ = A x, transposed because the state is a row vector here
            template[block, block] = a.T
            # y = z − H A x
            template[block, 12 + axis] = -a[0]
            template[9 + axis, 12 + axis] = 1.0
        return Blocks(a, noise.q_block(dt_s), template)


class FusedStep(NamedTuple):
    """One step of a single-covariance bank, laid out as one matrix.

    Attributes:
        g: ``[x | z | · | ·] · g = [x_k | 0 | y | S⁻¹ y]`` row by row, (18, 18).
        p_next: the posterior covariance after the step, per axis, (3, 3, 3).
        std_mm: position std after the step per axis, (3,), mm.
        s_mm2: the step's innovation variance per axis, (3,), mm².
        converged: the step moved the covariance by less than ``MERGE_RTOL``.
        rows_by_n: the ``rows(n)`` already made, by ``n``: derived from ``std_mm`` and
            ``s_mm2``, filled in as banks ask, shared between threads.
    """

    g: FloatArray
    p_next: FloatArray
    std_mm: FloatArray
    s_mm2: FloatArray
    converged: bool
    rows_by_n: dict[int, tuple[FloatArray, FloatArray]]

    def rows(self, n: int) -> tuple[FloatArray, FloatArray]:
        """``std_mm`` and ``s_mm2`` repeated for ``n`` fiducials, (n, 3) each, read-only.

        Made once per step and size: a step replayed from a start path by many banks,
        or frozen, hands the same rows out with every result.
        """
        found = self.rows_by_n.get(n)
        if found is None:
            ones = np.ones((n, 1))
            std_rows, s_rows = ones * self.std_mm, ones * self.s_mm2
            std_rows.flags.writeable = s_rows.flags.writeable = False
            found = self.rows_by_n.setdefault(n, (std_rows, s_rows))
        return found

    @staticmethod
    def out_of(p: FloatArray, r_mm2: FloatArray, blocks: Blocks) -> FusedStep:
        """The step out of the per-axis posterior ``p`` (3, 3, 3); ``r_mm2`` is (3,)."""
        gain = update_per_axis(predict_covariance(p, blocks.a, blocks.q), r_mm2)
        return FusedStep.of(gain, blocks, has_converged(p, gain.p))

    @staticmethod
    def of(gain: AxisGain, blocks: Blocks, converged: bool) -> FusedStep:
        """``gain`` laid out for ``blocks``' interval."""
        a, k, s = blocks.a, gain.k, gain.s_mm2
        g = blocks.template.copy()
        flat = g.reshape(-1)  # a view: the copy is contiguous
        # x_k = (I − K H) A x + K z: the state block is Aᵀ − (H A)ᵀ Kᵀ per axis
        flat[_STATE_BLOCKS] = (a.T - a[0][None, :, None] * k[:, None, :]).ravel()
        flat[_GAIN_ROWS] = k.ravel()
        # S⁻¹ y beside y
        g[:, 15:] = blocks.template[:, 12:15] / s
        std = np.sqrt(gain.p[:, 0, 0])
        return FusedStep(g, gain.p, std, s, converged, {})


class StartPath:
    """The shared covariance path of banks whose filters all started on one frame.

    ``step(j, p)`` is the step out of ``P_j`` (``P_0`` = the configured ``P0``): built
    from ``p`` (the caller's own ``P_j``, equal to the path's) by the first bank to get
    there, kept, and handed to the others as it is (laying a gain out as a matrix costs
    as much as the rest of a bank's step, so the matrix is what is kept, ~3 KB a step,
    within ``MAX_KEPT_STEPS`` for all paths). ``frozen`` is the step every bank keeps
    once the path has converged. Safe to share between threads without a lock: steps
    are only ever added, with ``dict.setdefault`` (atomic), so two banks racing to
    build step ``j`` both get the one stored first, and the two are equal. A path
    dropped from the registry is closed: banks that hold it replay what it has and
    build the rest themselves.
    """

    def __init__(self, r_mm2: FloatArray, blocks: Blocks, dt_s: float) -> None:
        self.dt_s = dt_s
        self._r_mm2 = r_mm2
        self._blocks = blocks
        self._steps: dict[int, FusedStep] = {}
        self._frozen: dict[int, FusedStep] = {}
        self.closed = False

    def step(self, j: int, p: FloatArray) -> FusedStep:
        """The step out of ``P_j``; ``p`` is ``P_j`` per axis (3, 3, 3)."""
        found = self._steps.get(j)
        if found is not None:
            return found
        fused = FusedStep.out_of(p, self._r_mm2, self._blocks)
        if j < MAX_PATH_STEPS and not self.closed and _kept_steps.take():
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


_paths: dict[tuple[object, ...], dict[float, StartPath]] = {}


def start_path(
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
    ``dt_s`` is returned if there is none at ``dt_s`` itself; the caller then takes the
    path's ``dt_s`` as its reference interval. None for a noise model that cannot be a
    dictionary key: the bank then builds every step itself.
    """
    key = (noise, tuple(r_mm2.tolist()), tuple(p0_diag.tolist()))
    try:
        paths = _paths.get(key)
    except TypeError:
        return None
    # Threads may add paths meanwhile: each look over a dictionary is over a copy
    # (``list`` of a dictionary is made in one step), never over the live one.
    if paths is None:
        if len(_paths) >= _MAX_PATHS:
            forget_paths()  # banks that hold a path keep it; new ones start afresh
        paths = _paths.setdefault(key, {})
    path = paths.get(dt_s)
    if path is None and near_rtol > 0.0:
        near = [p for dt, p in list(paths.items()) if abs(dt - dt_s) <= near_rtol * dt_s]
        path = near[0] if near else None
    if path is None:
        if len(paths) >= _MAX_PATHS:
            _close(list(paths.values()))
            paths.clear()
        path = paths.setdefault(dt_s, StartPath(r_mm2, blocks, dt_s))
    return path


def _close(dropped: list[StartPath]) -> None:
    """Close paths dropped from the registry and give their steps back to the budget."""
    for path in dropped:
        path.closed = True
        _kept_steps.count -= len(path)


def forget_paths() -> None:
    """Drop every memoised start path (benchmarks time a first stream with it)."""
    configurations = list(_paths.values())
    _paths.clear()
    for paths in configurations:
        _close(list(paths.values()))
