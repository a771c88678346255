"""Which fiducial of an array is covered: the candidate, the latch and its clearing.

A covered fiducial is *seen*, shifted by a constant step. Each frame with every
fiducial seen, the raw measurements' rigid fit feeds a windowed deletion test
(``geometry.DeletionTest``), which names the fiducial that best explains the fit's
residuals; on a still array the step test against each filter's past prediction
(``occlusion.StepTest``) breaks geometric ties and catches shifts the fit cannot see
(along a coplanar array's normal). ``occlusion.OcclusionLatch`` adds hysteresis: at
most one fiducial is latched. The latched fiducial's own residual, windowed, clears it:
against its anchored position on a still array (``covered.StillAnchor``, passed in by
the reconstructor), else against the others' pose, when it is within noise of zero or
much closer to zero than to what the cover showed so far (``clearing.CoverStep``); a
shift the deletion test raised is cleared by the same test, and so is one the step test
raised once the array moves, if the deletion test has seen that cover too. See
``docs/robustness.md``.

Statistics are χ²-like (dimensionless); positions mm.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np
from numpy.typing import NDArray

from .clearing import CoverStep
from .covered import inv3, reconstruction_gain
from .geometry import DeletionTest, RigidFit, RigidFitter
from .occlusion import OcclusionLatch, StepTest, WindowMean
from .settings import GeometrySettings
from .steps import StepResult

if TYPE_CHECKING:
    from .array_judge import FrameInputs

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
ArrayT = TypeVar("ArrayT", bound=np.ndarray[Any, Any])


class OcclusionDetector:
    """The occlusion tests of one array with known geometry.

    Args:
        n: fiducials, in the tracker's row order.
        settings: the geometry and the tests' settings.
        r_mm2: measurement variance per axis, mm², (3,).
        fitter: the array's rigid fitter (shared with the reconstructor).
    """

    def __init__(
        self, n: int, settings: GeometrySettings, r_mm2: FloatArray, fitter: RigidFitter
    ) -> None:
        self.n = n
        self.settings = settings
        self._fitter = fitter
        self._all_rows = np.ones(n, dtype=bool)
        self._deletion = DeletionTest.build(settings.geometry_mm, np.ones(n, dtype=bool))
        self.latch = OcclusionLatch(n, settings.latch)
        self._detect = WindowMean(n, settings.detect_window)
        self._steps = StepTest(n, settings.detect_window, r_mm2)
        #: The latched fiducial's residual over the clearing window (the reconstructor
        #: reads it, and restarts it where an anchor ends).
        self.clear_window = WindowMean(n, settings.clear_window)
        self._raised_by_geometry = False
        self._sigma = np.sqrt(r_mm2)
        self._r_mm2 = np.asarray(r_mm2, dtype=np.float64)
        #: The latched fiducial's residual since the raise (``CoverStep``): what "still
        #: covered" looks like to the clearing test.
        self._cover = CoverStep(settings.clear_window)
        # Each row's reconstruction gain from all the others (array frame, σ = 1).
        self._gain_rows = [
            reconstruction_gain(settings.geometry_mm, np.arange(n) != row, row) for row in range(n)
        ]
        # What most frames answer, shared from frame to frame (read-only, so that no
        # consumer can change the next frame's): nothing occluded, no shift, no restart.
        self._none = read_only(np.zeros(n, dtype=bool))
        self._no_shift = read_only(np.full(n, np.nan))
        #: ``clearing``'s answer while nothing is latched.
        self.nothing = (self._none, self._no_shift, self._none)
        self._unseen_rows = [[math.nan] * 3 for _ in range(n)]

    def drop(self, rows: BoolArray) -> None:
        """Forget ``rows`` (their filters were reset)."""
        self.latch.drop(rows)
        for window in (self._detect, self.clear_window):
            window.clear(rows)
        self._steps.clear(rows)

    def push(
        self, z_mm: FloatArray, z_rows: list[list[float]], result: StepResult, all_seen: bool
    ) -> None:
        """Feed this frame's raw-fit residuals and measurements (``z_mm``, also as
        ``z_rows``) and the filters' output into the test windows."""
        residual: FloatArray | None = None
        if self._deletion is not None and all_seen:
            fit = self._fitter.fit(z_mm, self._all_rows, z_rows)
            if fit is not None:
                # Whitened per tracker axis, then into the array frame (row vectors: r·R).
                residual = (fit.residual_mm / self._sigma) @ fit.rotation
        self._detect.push_rows(self._unseen_rows if residual is None else residual.tolist())
        self._steps.push(z_mm, result.position_mm, result.velocity_mm_s, result.std_mm, z_rows)

    def deletion_levels(self) -> list[float] | None:
        """The deletion statistic of every fiducial over the window (χ², 3 dof), or None."""
        count = self._detect.count_rows
        if self._deletion is None or min(count) < self._detect.window // 2:
            return None
        d = self._deletion.statistic_rows(self._detect.mean_rows())
        # Whitened window means have variance 1/count.
        return [value * frames for value, frames in zip(d, count, strict=True)]

    def look(self, frame: FrameInputs, levels: list[float] | None) -> bool:
        """While no fiducial is latched, feed this frame's candidate to the latch; True
        if it latched one now (the clearing window then starts afresh)."""
        if any(self.latch.latched.tolist()):
            return False
        candidate, level, by_geometry = self._candidate(frame, levels)
        if not self.latch.update_raise(candidate, level, by_geometry):
            return False
        self.clear_window.clear(self._all_rows)
        self._cover.start()
        self._raised_by_geometry = by_geometry
        return True

    def clearing(
        self,
        frame: FrameInputs,
        fit: RigidFit | None,
        seen: list[bool],
        levels: list[float] | None,
        latched_rows: list[int],
        anchored: dict[int, FloatArray],
    ) -> tuple[BoolArray, FloatArray, BoolArray]:
        """The latched fiducial's clearing test on this frame, with the pose's ``fit``.

        ``seen`` per row, ``levels`` this frame's deletion statistics, ``latched_rows``
        the latched rows (before this frame's clearing), ``anchored`` the anchored
        estimates (3,) mm by row. Returns ``occluded`` (N,), the estimated shift (N,) mm
        (NaN where not occluded) and the rows whose cover just came off (N,): their
        filters spent the cover following the shifted point and must restart.
        """
        occluded, shift, restart = self.nothing
        if not latched_rows:
            return occluded, shift, restart
        if fit is not None:
            g = self.settings.geometry_mm
            shift = np.full(self.n, np.nan)
            restart = np.zeros(self.n, dtype=bool)
            row = latched_rows[0]
            # A shift the deletion test raised is cleared by the same test (it needs no
            # extrapolation from the others, which is poor for a fiducial far from a thin
            # triangle of them); one only the step test saw is cleared by its residual
            # against the others' pose.
            use_geometry = self._raised_by_geometry and levels is not None
            own_level = levels[row] if use_geometry and levels is not None else None
            seen_by_geometry = (
                self._cover.geometric(levels[row], self.settings.latch)
                if levels is not None
                else None
            )
            if use_geometry and seen_by_geometry is not None:
                # A dip of a weakly seen cover's level (the array turning its step out of
                # the fit's view) is not the cover coming off: quiet only far below its
                # median as well.
                own_level = seen_by_geometry
            elif self._raised_by_geometry and levels is None and anchored.get(row) is None:
                # Its own test has no statistic this frame (too few frames with every
                # fiducial seen): not a quiet frame; the pose's residual, with its lever
                # arm, must not clear what geometry raised.
                own_level = math.inf
            elif not use_geometry and anchored.get(row) is None:
                # Raised by the step test, then the anchor ended (the array moves): if the
                # deletion test has seen this cover too, it clears it as it would its own.
                own_level = seen_by_geometry
            shift[row] = self._update_clear(
                frame, fit, row, seen[row], own_level, anchored.get(row)
            )
            if not np.isfinite(shift[row]) and frame.measured_mm is not None:
                # Raised on a frame whose measurement the spike gate held back (a step
                # trips it for a frame or two): size the shift from the measurement
                # itself rather than raise the alert without a value.
                placed_row = fit.place(g[row])
                shift[row] = float(np.linalg.norm(frame.measured_mm[row] - placed_row))
            if not self.latch.latched[row]:
                # Uncovered: its filters spent the cover following the shifted point and
                # would take seconds to forget it; restart them from the next measurement.
                restart[row] = True
        # Only now can the clearing test have changed the latch.
        occluded = self.latch.latched.copy()
        return occluded, np.where(occluded, shift, np.nan), restart

    def _update_clear(
        self,
        frame: FrameInputs,
        fit: RigidFit,
        row: int,
        seen: bool,
        geometry_level: float | None,
        anchored_mm: FloatArray | None,
    ) -> float:
        """Feed the latched fiducial's clearing test; returns its estimated shift, mm.

        The shift is the window mean of its residual against its anchored position
        (``anchored_mm``, on a still array) or else against the others' pose. A frame is
        quiet (towards clearing) when that mean is within noise of zero, or when it is
        much closer to zero than to the residual the cover showed so far
        (``CoverStep``): a reference that is itself off by a fraction of the step (an
        anchor's bias, the pose's lever-arm error) then does not hold the latch. The
        noise of the mean is ``R/count`` plus, against the pose, the reconstruction's
        own covariance ``σ²·K`` (the trusted filters' variance σ², the lever-arm gain
        K): that error changes slowly, so it does not average out over the window.
        Without an anchor a shift the deletion test raised is cleared by
        ``geometry_level`` alone.
        """
        z_mm = frame.z_mm
        leave_out = np.full((self.n, 3), np.nan)
        if anchored_mm is not None:
            geometry_level = None  # the anchor's residual does not magnify the others' errors
            if seen:
                leave_out[row] = z_mm[row] - anchored_mm
        elif seen:
            g = self.settings.geometry_mm
            leave_out[row] = z_mm[row] - fit.place(g[row])
        window = self.clear_window
        window.push_rows(leave_out.tolist())
        cover = self._cover
        if cover.anchored is not (anchored_mm is not None):
            # Another reference (the anchor ended): the residual so far means another thing.
            cover.reset(anchored=anchored_mm is not None)
        cover.push(leave_out[row])
        mean = np.array(window.mean_rows()[row])
        count = window.count_rows[row]
        if count == 0:
            return float("nan")
        level = count * float(np.sum((mean / self._sigma) ** 2))
        if geometry_level is not None:
            level = geometry_level
        elif count >= window.window // 2:
            level = min(level, self._ratio_level(frame, fit, row, mean, count, anchored_mm))
        if count >= window.window // 2:
            self.latch.update_clear(row, level)
        return float(np.linalg.norm(mean))

    def _ratio_level(
        self,
        frame: FrameInputs,
        fit: RigidFit,
        row: int,
        mean: FloatArray,
        count: float,
        anchored_mm: FloatArray | None,
    ) -> float:
        """A clearing level from "cover off" against "still covered", χ²-like.

        ``mean`` (3,) mm is the clearing window's residual over ``count`` frames. With
        ``b`` the cover's residual before the window (``CoverStep``) and ``W`` the
        inverse of the mean's covariance, ``Δ = (m − b)ᵀW(m − b) − mᵀWm`` is how much
        better "zero" explains the window than ``b``. Returned as ``off_level / 2`` when
        ``Δ`` exceeds ``on_level`` (the data prefer zero by χ² 30: quiet) and
        ``mᵀWm`` is itself below ``on_level``; else infinity (not quiet).
        """
        step = self._cover.value()
        if step is None:
            return math.inf
        cov = np.diag(self._r_mm2 / count)
        if anchored_mm is None:
            std = frame.result.std_mm
            others = [i for i in range(self.n) if i != row]
            var = float(np.nanmean(std[others] ** 2))
            rotation = fit.rotation
            cov = cov + var * (rotation @ self._gain_rows[row] @ rotation.T)
        weight = inv3(cov)
        off = mean - step
        to_zero = float(mean @ weight @ mean)
        to_step = float(off @ weight @ off)
        latch = self.settings.latch
        if to_step - to_zero > latch.on_level and to_zero < latch.on_level:
            return 0.5 * latch.off_level
        return math.inf

    def _jumps(self, dt_s: float) -> list[float]:
        """The step test's statistic per fiducial, 0 where it has none (or it is infinite)."""
        # A list: the callers pick maxima among four values, cheaper in plain Python.
        return [
            value if math.isfinite(value) else 0.0 for value in self._steps.statistic_rows(dt_s)
        ]

    def _candidate(
        self, frame: FrameInputs, geo_levels: list[float] | None
    ) -> tuple[int | None, float, bool]:
        """The fiducial that best explains the windowed residuals, its statistic, and
        whether geometry (rather than the step test alone) named it.

        Geometry first (the deletion test; near-ties go to the fiducial the step test
        names clearly, on a still array). On a still array the step test may also name a
        fiducial on its own, which is how shifts the fit cannot see (along a coplanar
        array's normal) are caught; it is ignored while moving, where model lag and
        motion onsets also move innovations, and unless every other fiducial is quiet.
        """
        moving, dt_s = frame.moving, frame.dt_s
        latch = self.settings.latch
        jump: list[float] | None = None  # the step test, computed only when it is needed
        best: int | None = None
        best_level = 0.0
        by_geometry = False
        # The step test trusts the filter's past state: not while moving, nor in the
        # first frames after the still model took over again (a restarted bank).
        calm = not moving and frame.still_run >= 2 * self._steps.window
        # Plain floats from here: ``max`` and ``index`` give numpy's first-maximum argmax,
        # and the levels are finite (window means over at least half a window).
        if geo_levels is not None:
            levels = geo_levels
            best = _first_max(levels)
            floor = self.settings.tie_ratio * levels[best]
            ties = [row for row, level in enumerate(levels) if level >= floor]
            if len(ties) > 1 and not moving:
                # Geometry cannot tell these apart; the step test may, if it is clear.
                jump = self._jumps(dt_s)
                loud = ties[_first_max([jump[row] for row in ties])]
                if jump[loud] > latch.off_level:
                    best = loud
                elif calm:
                    # On a calm array the step test is trustworthy, and it is silent:
                    # geometry names nobody rather than guess among the tied (its own
                    # pick is noise; the calm branch below may still name one).
                    best = None
            if best is not None:
                best_level = levels[best]
                by_geometry = True
        if calm:
            jump = self._jumps(dt_s) if jump is None else jump
            loudest = _first_max(jump)
            others = max([0.0, *jump[:loudest], *jump[loudest + 1 :]])
            quiet = others < latch.off_level
            if quiet and jump[loudest] > best_level:
                # Named by the step test; geometry backs it if its own statistic for the
                # same fiducial is over the raise level too (then the shorter confirmation
                # and the geometric clearing test apply).
                backed = geo_levels is not None and geo_levels[loudest] > latch.on_level
                best, best_level, by_geometry = loudest, jump[loudest], backed
        return best, best_level, by_geometry


def read_only(array: ArrayT) -> ArrayT:
    """``array``, made read-only."""
    array.flags.writeable = False
    return array


def _first_max(values: list[float]) -> int:
    """Index of the first largest of finite ``values`` (``np.argmax`` on plain floats)."""
    return values.index(max(values))
