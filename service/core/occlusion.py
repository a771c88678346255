"""Detectors for a covered fiducial: spike gate, windowed step tests, hysteresis.

Pure pieces, each tested on its own:

* ``gate_rows``: a single-frame spike (a cover being put on or taken off) is a huge
  innovation on one fiducial while the others agree with their predictions. It is
  rejected (the filter predicts only) unless too many fiducials jump together, which
  is the array moving, not a spike, or the same fiducial has already been rejected
  ``max_consecutive`` times in a row, which is a step, left to the step tests (it is
  then accepted until its NIS falls below the gate again).
* ``WindowMean``: the mean of the last ``W`` frames of a per-fiducial 3-vector, with
  missing frames skipped. A step of size ``b`` under white noise ``σ`` has, after ``W``
  frames, a window mean whose squared Mahalanobis length is ``W·b²/σ²`` (non-central
  χ², 3 dof): the optimal fixed-window test for a step of unknown direction.
* ``StepTest``: the window mean of the measurements against the filter's own past
  prediction.
* ``OcclusionLatch``: hysteresis per fiducial. Raise after ``confirm_frames``
  consecutive frames above ``on_level`` (only one fiducial at a time: the statistics of
  a 4-fiducial array cannot tell two covered fiducials apart); clear after
  ``clear_frames`` consecutive frames below ``off_level``.

At N = 4 a frame is twelve numbers, and each numpy call on them costs more than the
arithmetic: the gate, the windows and the step test run on plain floats, in numpy's
order of operations (``tests/unit/numpy_references.py`` holds numpy versions that the
tests compare them with). The step test and the rigid-fit deletion statistic
(``geometry.DeletionTest``) feed the latch; ``detector.OcclusionDetector`` combines
them. All statistics are dimensionless (normalised by the noise variance).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from .settings import LatchSettings

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]


def gate_rows(
    nis: list[float], gate: float, over_run: list[int], max_consecutive: int
) -> list[bool]:
    """Which fiducials' measurements to reject this frame, N of them.

    Args:
        nis: predicted NIS ``yᵀS⁻¹y`` of this frame's measurement per fiducial, NaN where
            there is none, N of them.
        gate: reject above this (χ², 3 dof; 30 is exceeded by chance once in ~10⁶).
        over_run: consecutive frames, before this one, that each fiducial's NIS was
            above the gate, N of them.
        max_consecutive: after this many frames above the gate in a row a fiducial is
            no longer rejected until its NIS comes back below once: a step, not a spike.

    Only a minority may be rejected: if more than ``(n_seen − 1) // 2`` fiducials exceed
    the gate together, the array itself moved unexpectedly and every measurement is kept.
    With fewer than three seen nothing is rejected: a spike is one fiducial jumping while
    at least two others agree with their predictions, and with one or two seen the
    array's own acceleration (a turn about the other) looks the same.
    """
    over = [
        gate < value < math.inf and run < max_consecutive
        for value, run in zip(nis, over_run, strict=True)
    ]
    n_seen = sum(1 for value in nis if math.isfinite(value))
    if sum(over) > (n_seen - 1) // 2:
        return [False] * len(over)
    return over


class WindowMean:
    """Sliding mean over the last ``window`` frames of an (N, 3) signal; NaN rows skipped.

    The running sums are updated in numpy's order (``sum + (new − old)``).

    Args:
        n: rows (fiducials).
        window: frames in the window, ≥ 1.
    """

    def __init__(self, n: int, window: int) -> None:
        self.window = window
        # Per slot: each row's values (zeros where unseen) and whether it was seen (1/0).
        self._values = [[_ZERO3] * n for _ in range(window)]
        self._seen = [[0.0] * n for _ in range(window)]
        self._sum = [[0.0, 0.0, 0.0] for _ in range(n)]
        #: Frames currently in each row's window, N of them (do not modify).
        self.count_rows = [0.0] * n
        self._k = 0

    def push_rows(self, rows: list[list[float]]) -> None:
        """Add one frame, N rows of three floats; a row with NaN counts as not seen."""
        slot = self._k % self.window
        old_values, old_seen = self._values[slot], self._seen[slot]
        values: list[Vector3] = []
        seen: list[float] = []
        count = self.count_rows
        # Running sums: add the new frame, drop the one that falls out of the window.
        for i, (row, total, old) in enumerate(zip(rows, self._sum, old_values, strict=True)):
            x, y, z = row
            if math.isfinite(x) and math.isfinite(y) and math.isfinite(z):
                clean, hit = (x, y, z), 1.0
            else:
                clean, hit = _ZERO3, 0.0
            total[0] += clean[0] - old[0]
            total[1] += clean[1] - old[1]
            total[2] += clean[2] - old[2]
            count[i] += hit - old_seen[i]
            values.append(clean)
            seen.append(hit)
        self._values[slot] = values
        self._seen[slot] = seen
        self._k += 1

    def clear(self, rows: BoolArray) -> None:
        """Forget the history of ``rows``."""
        for i in np.flatnonzero(rows).tolist():
            for values, seen in zip(self._values, self._seen, strict=True):
                values[i] = _ZERO3
                seen[i] = 0.0
            self._sum[i] = [0.0, 0.0, 0.0]
            self.count_rows[i] = 0.0

    def mean_rows(self) -> list[Vector3]:
        """The window mean per row, N rows of three floats; NaN (or ±inf, as numpy
        divides a rounding residue by 0) for rows with no frame in the window."""
        return [
            (x / count, y / count, z / count)
            if count
            else (_divide_by_zero(x), _divide_by_zero(y), _divide_by_zero(z))
            for (x, y, z), count in zip(self._sum, self.count_rows, strict=True)
        ]


#: Three floats: one row (fiducial) of a window, mm or whitened.
Vector3 = tuple[float, float, float]

_ZERO3: Vector3 = (0.0, 0.0, 0.0)


def _divide_by_zero(total: float) -> float:
    """``total / 0`` as numpy divides floats: NaN or ±inf, not an error."""
    if total == 0.0 or math.isnan(total):
        return math.nan
    return math.copysign(math.inf, total)


#: The soft threshold on the common displacement, in units of its own noise: a common
#: median within 2.5 σ of zero is treated as noise (2.5 σ is exceeded by chance on 1.2 %
#: of the frames per axis, and then only the excess is removed).
COMMON_SHRINK = 2.5

#: A fiducial whose window mean departs from its own prediction by more than this (χ²,
#: 3 dof; exceeded by chance with probability 1.1·10⁻³) has moved; if one does besides
#: the loudest, the array is moving and the step test abstains.
MOVED_LEVEL = 16.0

#: Variance of the median of ``m`` independent unit normals (Monte Carlo, 4·10⁵ draws);
#: larger sets use the asymptotic ``π / (2m)``. The test needs at least three rows.
_MEDIAN_VARIANCE = {3: 0.449, 4: 0.298}


def _median_variance_factor(m: int) -> float:
    """Variance of the median of ``m`` unit normals (the mean of the middle two for even m)."""
    return _MEDIAN_VARIANCE.get(m, math.pi / (2.0 * m))


class StepTest:
    """Windowed step test of each fiducial against the filter's own past prediction.

    The filter's one-step innovations are a weak step detector: within a few frames the
    filter follows the step and the innovations shrink. This test instead compares the
    mean of the last ``W`` measurements with what the filter predicted for them from
    its state *before* the window (position and velocity ``W`` frames ago), so the
    filter's adaptation inside the window does not hide the step. With ``dᵢ`` that
    difference for fiducial ``i`` (mm, per axis) and ``vᵢ = R/nᵢ + σ_ref,i²`` its
    variance (``nᵢ`` frames in the window, ``σ_ref`` the filter's 1-σ at the reference),
    the statistic is ``Σ_axes (dᵢ − c)² / vᵢ``: χ², 3 dof, with no step.

    ``c`` is the array's common displacement, so that a slow drift of the whole array
    is not read as a step of one fiducial: the per-axis median of ``d`` over fiducials,
    *shrunk towards zero* by ``COMMON_SHRINK`` times its own noise (a soft threshold).
    Subtracting the raw median would add the median's noise (``0.30·v`` for four
    fiducials) to the covered fiducial's, which a 0.3 mm step along the noisiest axis
    cannot afford; the soft threshold keeps a common displacement that is within noise
    and removes the rest of a larger one.

    The test assumes a still array: one fiducial moved against its own past, the others
    did not. When a second fiducial's raw ``dᵢ`` (nothing removed) exceeds
    ``MOVED_LEVEL``, the array itself is moving — at a reach onset a tilt can leave one
    far fiducial alone once the common part is removed — and the test abstains (NaN).

    Args:
        n: fiducials.
        window: ``W``, frames.
        r_mm2: measurement variance per axis, mm², (3,).
    """

    def __init__(self, n: int, window: int, r_mm2: FloatArray) -> None:
        self.window = window
        self._r: list[float] = np.asarray(r_mm2, dtype=np.float64).tolist()
        self._z = WindowMean(n, window)
        # The filter's output per frame, the last W + 1: (position, velocity, std), each
        # N rows of three floats (NaN rows: none, or forgotten).
        unknown = [(math.nan, math.nan, math.nan)] * n
        self._past: list[list[list[Vector3]]] = [
            [list(unknown), list(unknown), list(unknown)] for _ in range(window + 1)
        ]
        self._k = 0

    def push(
        self,
        z_mm: FloatArray,
        position_mm: FloatArray,
        velocity_mm_s: FloatArray,
        std_mm: FloatArray,
        z_rows: list[list[float]] | None = None,
    ) -> None:
        """This frame's measurement (N, 3; NaN rows unseen) and the filter's output;
        ``z_rows`` is ``z_mm.tolist()`` if the caller has it already."""
        self._z.push_rows(z_mm.tolist() if z_rows is None else z_rows)
        self._k += 1
        self._past[self._k % (self.window + 1)] = [
            position_mm.tolist(),
            velocity_mm_s.tolist(),
            std_mm.tolist(),
        ]

    def clear(self, rows: BoolArray) -> None:
        """Forget ``rows`` (their filter restarted)."""
        self._z.clear(rows)
        unknown = (math.nan, math.nan, math.nan)
        for i in np.flatnonzero(rows).tolist():
            for frame in self._past:
                for part in frame:
                    part[i] = unknown

    def statistic_rows(self, dt_s: float) -> list[float]:
        """The step statistic per fiducial, N of them.

        NaN for a fiducial whose window holds fewer than ``W/2`` frames, and for all of
        them when fewer than three have a statistic or the array itself moved.
        """
        w = self.window
        # The oldest frame kept: the state before the window.
        ref_position, ref_velocity, ref_std = self._past[(self._k + 1) % (w + 1)]
        # Frames the spike gate held back are skipped: a step trips it for a frame or two,
        # and again whenever its NIS comes back across the gate, so a covered fiducial
        # must not lose its own statistic for that. Half a window still measures it.
        half = w // 2
        # The window's measurements were taken 1 … W frames after the reference, so the
        # prediction of their mean is p_ref + v_ref · dt · (W + 1) / 2.
        lead = dt_s * (w + 1) / 2.0
        rx, ry, rz = self._r
        d: list[Vector3] = []
        var: list[Vector3] = []
        ok: list[bool] = []
        for mean, count, p, v, s in zip(
            self._z.mean_rows(),
            self._z.count_rows,
            ref_position,
            ref_velocity,
            ref_std,
            strict=True,
        ):
            if count >= half:
                row = (
                    mean[0] - (p[0] + v[0] * lead),
                    mean[1] - (p[1] + v[1] * lead),
                    mean[2] - (p[2] + v[2] * lead),
                )
            else:
                row = (math.nan, math.nan, math.nan)
            d.append(row)
            ok.append(math.isfinite(row[0]) and math.isfinite(row[1]) and math.isfinite(row[2]))
            # The window mean's variance (R over the frames it holds) and the reference's.
            held = max(count, 1.0)
            var.append((rx / held + s[0] * s[0], ry / held + s[1] * s[1], rz / held + s[2] * s[2]))
        m = ok.count(True)
        if m < 3:
            return [math.nan] * len(d)
        # The premise of the test is a still array: one fiducial moved against its own
        # past, the others did not. A second fiducial that moved against its own past
        # (before any common part is removed) means the array itself is moving, as at
        # the onset of a reach, where a tilt can leave one fiducial alone after the
        # common part is removed; the test then abstains.
        raw = [
            x * x / vx + y * y / vy + z * z / vz if good else 0.0
            for (x, y, z), (vx, vy, vz), good in zip(d, var, ok, strict=True)
        ]
        if _second_largest(raw) > MOVED_LEVEL:
            return [math.nan] * len(d)
        common = []
        factor = _median_variance_factor(m)
        usable = [(row, v) for row, v, good in zip(d, var, ok, strict=True) if good]
        for axis in range(3):
            ranked = sorted([row[axis] for row, _ in usable])
            median = ranked[m // 2] if m % 2 else 0.5 * (ranked[m // 2 - 1] + ranked[m // 2])
            # The median's own noise, from the usable rows' mean variance (summed in
            # order: ``sum`` may compensate its rounding, numpy's does not).
            total = 0.0
            for _, v in usable:
                total += v[axis]
            noise = math.sqrt(factor * (total / m))
            # The median shrunk towards zero by COMMON_SHRINK times that noise.
            common.append(math.copysign(max(abs(median) - COMMON_SHRINK * noise, 0.0), median))
        cx, cy, cz = common
        return [
            (x - cx) * (x - cx) / vx + (y - cy) * (y - cy) / vy + (z - cz) * (z - cz) / vz
            for (x, y, z), (vx, vy, vz) in zip(d, var, strict=True)
        ]


def _second_largest(values: list[float]) -> float:
    """``np.sort(values)[-2]``: NaN counts as the largest, as numpy sorts it last."""
    if True in map(math.isnan, values):  # a builtin over the list: no Python calls
        return sorted(values, key=lambda value: (math.isnan(value), value))[-2]
    return sorted(values)[-2]


class OcclusionLatch:
    """Per-fiducial raise/clear hysteresis; at most one fiducial latched at a time."""

    def __init__(self, n: int, settings: LatchSettings) -> None:
        self.settings = settings
        self.latched = np.zeros(n, dtype=bool)
        self._above = np.zeros(n, dtype=np.int64)
        self._below = np.zeros(n, dtype=np.int64)
        # Whether some ``_above`` may be non-zero (False: all are).
        self._counting = False

    def update_raise(self, candidate: int | None, level: float, by_geometry: bool = True) -> bool:
        """Feed this frame's strongest candidate (row or None), its statistic, and
        whether geometry (rather than the step test alone) named it; True if it latched
        a fiducial now."""
        s = self.settings
        if candidate is None or not level > s.on_level:
            # The common case, kept cheap: the counts are mostly zero already.
            if self._counting:
                self._above[:] = 0
                self._counting = False
            return False
        hit = np.zeros_like(self.latched)
        hit[candidate] = True
        self._above = np.where(hit, self._above + 1, 0)
        self._counting = True
        if not self.latched.any():
            confirm = s.confirm_frames if by_geometry else s.step_confirm_frames
            ready = np.flatnonzero(self._above >= confirm)
            if ready.size:
                self.latched[ready[0]] = True
                self._below[:] = 0
                return True
        return False

    def update_clear(self, row: int, level: float) -> None:
        """Feed the latched row's own statistic; it clears after enough quiet frames."""
        s = self.settings
        self._below[row] = self._below[row] + 1 if level < s.off_level else 0
        if self._below[row] >= s.clear_frames:
            self.latched[row] = False
            self._above[:] = 0
            self._below[row] = 0

    def drop(self, rows: BoolArray) -> None:
        """Forget ``rows`` (their filter was reset)."""
        self.latched[rows] = False
        self._above[rows] = 0
        self._below[rows] = 0
