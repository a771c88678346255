"""A bank step as one matrix product.

When every filter of a ``FilterBank`` has the same covariance (one group, every
fiducial seen), a whole step of ``N`` fiducials, ``x_k = A x + K (z − H A x)`` with the
innovation ``y`` and ``S⁻¹ y`` beside it, is a single (N, 18) × (18, 18) product. This
module builds that (18, 18) matrix (``FusedStep``) out of a posterior covariance, by
the equations of ``equations.py``; ``cache.StartPath`` keeps the steps that banks of
one configuration share.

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
