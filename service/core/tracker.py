"""One array's numeric tracking step: gating, filtering, occlusion, pose, reconstruction.

``ArrayTracker.step`` takes one frame of measured positions and returns, per fiducial,
what the service publishes: position, velocity, 1-σ, NIS and a status, plus the array's
judgements (which fiducial is covered, its pose, whether the fit is out of limits). It
holds no notion of seq, keys, clocks or alerts; the pipeline (``service/pipeline.py``)
edge-detects those judgements into alerts and calls ``reset`` when it declares a
fiducial lost. The order of one step:

1. predict every filter and gate single-frame spikes (``occlusion.nis_gate``);
2. step the filter (one bank, or the still/moving pair of ``adaptive``);
3. with geometry: a windowed rigid-fit deletion test on the raw measurements names a
   shifted fiducial; on a still array the step test against each filter's past
   prediction (``occlusion.StepTest``) breaks geometric ties and catches shifts the fit
   cannot see (along a coplanar array's normal); hysteresis in ``occlusion.OcclusionLatch``;
4. fit the pose to the trusted filtered positions, reconstruct the others from it.

See ``docs/robustness.md`` for the statistics, thresholds and measured behaviour.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np
from numpy.typing import NDArray

from .adaptive import MotionAdaptiveFilter, SwitchSettings, predict
from .geometry import DeletionTest, RigidFit, RigidFitter, map_geometry
from .kalman import FilterBank, StepResult
from .noise import ProcessNoise
from .occlusion import (
    LatchSettings,
    OcclusionLatch,
    StepTest,
    WindowMean,
    nis_gate,
)

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: Frames a fiducial may go unmeasured (spike rejections, a missed frame) and still
#: enter the pose fit with its predicted position.
COAST_TRUST_FRAMES = 2


class FiducialStatus(IntEnum):
    """Per-fiducial status codes; the wire names are the lower-case member names."""

    INIT = 0
    TRACKING = 1
    COASTING = 2
    REJECTED = 3
    RECONSTRUCTED = 4
    LOST = 5


# Plain ints for the per-frame status array (an IntEnum member lookup costs more).
_INIT, _TRACKING, _COASTING = int(FiducialStatus.INIT), int(FiducialStatus.TRACKING), 2
_REJECTED, _RECONSTRUCTED, _LOST = 3, 4, 5
assert (_COASTING, _REJECTED, _RECONSTRUCTED, _LOST) == (
    FiducialStatus.COASTING,
    FiducialStatus.REJECTED,
    FiducialStatus.RECONSTRUCTED,
    FiducialStatus.LOST,
)


@dataclass(frozen=True)
class TrackResult:
    """One frame's output for an array of ``N`` fiducials.

    Attributes:
        position_mm: published position, (N, 3); NaN where no estimate exists.
        velocity_mm_s: velocity, (N, 3).
        std_mm: 1-σ of the position per axis, (N, 3).
        nis: normalised innovation squared where a measurement was used, else NaN, (N,).
        status: ``FiducialStatus`` codes, (N,).
        occluded: the fiducial is judged covered (shifted), with hysteresis, (N,).
        occlusion_shift_mm: estimated size of that shift, mm, NaN where not occluded, (N,).
        pose: the array's rigid pose, or None without geometry or < 3 trusted fiducials.
        geometry_alarm: the fit residual has stayed above the array's ``fre_max_mm``.
        moving: the motion-adaptive filter is on its moving model this frame.
    """

    position_mm: FloatArray
    velocity_mm_s: FloatArray
    std_mm: FloatArray
    nis: FloatArray
    status: NDArray[np.int8]
    occluded: BoolArray | None = None
    occlusion_shift_mm: FloatArray | None = None
    pose: PoseEstimate | None = None
    geometry_alarm: bool = False
    moving: bool = False


@dataclass(frozen=True)
class PoseEstimate:
    """``p_tracker = rotation · p_array + translation_mm`` fitted to trusted fiducials.

    Attributes:
        rotation: proper rotation matrix, (3, 3).
        translation_mm: (3,), mm.
        fre_mm: RMS residual of the fiducials used, mm.
        used: which fiducials entered the fit, (N,).
    """

    rotation: FloatArray
    translation_mm: FloatArray
    fre_mm: float
    used: BoolArray = field(repr=False)


@dataclass(frozen=True)
class GateSettings:
    """The spike gate: reject a measurement whose predicted NIS exceeds ``nis_gate``.

    Attributes:
        nis_gate: χ² (3 dof) level; 30 is exceeded by chance about once in 10⁶ tests.
        max_consecutive: frames in a row one fiducial may be rejected (a step outlasts it).
        young_frames: a filter that (re)started fewer frames ago is not gated: its
            prediction cannot be trusted yet.
    """

    nis_gate: float = 30.0
    max_consecutive: int = 2
    young_frames: int = 20


@dataclass(frozen=True)
class GeometrySettings:
    """The array's rigid geometry and the occlusion tests that use it.

    Attributes:
        geometry_mm: fiducials in the array frame, rows in the tracker's order, (N, 3) mm.
        fre_max_mm: ``geometry`` alarm above this FRE of the trusted fit, mm.
        fre_frames: consecutive frames above (or below) ``fre_max_mm`` to raise (clear).
        detect_window: frames in the deletion test's window.
        clear_window: frames in the window of a latched fiducial's own residual.
        latch: raise/clear levels and frame counts.
        tie_ratio: candidates whose deletion statistic is within this ratio of the best
            are indistinguishable by geometry; the innovation test picks among them.
    """

    geometry_mm: FloatArray
    fre_max_mm: float = 0.5
    fre_frames: int = 20
    detect_window: int = 20
    clear_window: int = 20
    latch: LatchSettings = field(default_factory=LatchSettings)
    tie_ratio: float = 0.7


class ArrayTracker:
    """Filters, gate, occlusion tests and pose of one array.

    Args:
        n: number of fiducials.
        noise: process-noise model (the still model when ``moving_noise`` is given).
        r_mm2: measurement variance per axis (3,), mm².
        p0_diag: initial covariance diagonal for ``[p, v, a]`` (3,).
        moving_noise: the moving model; with it the tracker is motion-adaptive.
        moving_p0_diag: the moving model's initial covariance diagonal.
        switch: thresholds of the still/moving switch (with ``moving_noise``).
        gate: the spike gate, or None for none (the paper).
        geometry: the array's geometry and occlusion settings, or None (no pose).
    """

    def __init__(
        self,
        n: int,
        noise: ProcessNoise,
        r_mm2: tuple[float, float, float],
        p0_diag: tuple[float, float, float],
        *,
        moving_noise: ProcessNoise | None = None,
        moving_p0_diag: tuple[float, float, float] = (1.0, 1e4, 1e6),
        switch: SwitchSettings | None = None,
        gate: GateSettings | None = None,
        geometry: GeometrySettings | None = None,
    ) -> None:
        self.n = n
        self.r_mm2 = np.asarray(r_mm2, dtype=np.float64)
        self.adaptive: MotionAdaptiveFilter | None = None
        if moving_noise is not None:
            self.adaptive = MotionAdaptiveFilter(
                n, noise, moving_noise, r_mm2, p0_diag, switch or SwitchSettings(), moving_p0_diag
            )
            self.bank = self.adaptive.still
        else:
            self.bank = FilterBank(n, noise, r_mm2, p0_diag)
        self.gate = gate
        self._over_run = np.zeros(n, dtype=np.int64)
        # Frames since each filter (re)started. A young filter (v = 0 after a restart)
        # lags a moving array: it is not gated, and with geometry it is reconstructed
        # rather than trusted until it has run ``clear_window`` frames.
        self._age = np.zeros(n, dtype=np.int64)
        # Consecutive frames without a measurement used: a coasting filter drifts, so
        # after ``COAST_TRUST_FRAMES`` it leaves the pose fit and is reconstructed.
        self._unseen = np.zeros(n, dtype=np.int64)
        self.geometry = geometry
        if geometry is not None:
            if geometry.geometry_mm.shape != (n, 3):
                raise ValueError(f"geometry_mm must have shape ({n}, 3)")
            self._fitter = RigidFitter(geometry.geometry_mm)
            self._all_rows = np.ones(n, dtype=bool)
            self._deletion = DeletionTest.build(geometry.geometry_mm, np.ones(n, dtype=bool))
            self._latch = OcclusionLatch(n, geometry.latch)
            self._detect = WindowMean(n, geometry.detect_window)
            self._steps = StepTest(n, geometry.detect_window, self.r_mm2)
            self._clear = WindowMean(n, geometry.clear_window)
            self._fre_run = 0
            self._alarm = False
            self._raised_by_geometry = False
            self._sigma = np.sqrt(self.r_mm2)

    def _output_bank(self) -> FilterBank:
        return self.adaptive.output_bank if self.adaptive is not None else self.bank

    def reset(self, rows: BoolArray) -> None:
        """Drop the filters of ``rows``; they restart at their next measurement."""
        if self.adaptive is not None:
            self.adaptive.reset(rows)
        else:
            self.bank.reset(rows)
        self._over_run[rows] = 0
        self._age[rows] = 0
        if self.geometry is not None:
            self._latch.drop(rows)
            for window in (self._detect, self._clear):
                window.clear(rows)
            self._steps.clear(rows)

    def step(self, z_mm: FloatArray, dt_s: float) -> TrackResult:
        """Track one frame: ``z_mm`` (N, 3) mm with NaN rows for unseen fiducials."""
        rejected = np.zeros(self.n, dtype=bool)
        if self.gate is not None:
            prior = predict(self._output_bank(), dt_s)
            y = z_mm - prior.position_mm
            nis_pred = (y * y / prior.var_mm2).sum(axis=1)
            rejected = nis_gate(
                nis_pred, self.gate.nis_gate, self._over_run, self.gate.max_consecutive
            )
            rejected &= self._age >= self.gate.young_frames
            over = np.isfinite(nis_pred) & (nis_pred > self.gate.nis_gate)
            self._over_run = np.where(over, self._over_run + 1, 0)
            if rejected.any():
                z_mm = z_mm.copy()
                z_mm[rejected] = np.nan
        if self.adaptive is not None:
            result = self.adaptive.step(z_mm, dt_s)
            live = self.adaptive.output_bank.initialised
        else:
            result = self.bank.step(z_mm, dt_s)
            live = self.bank.initialised
        status = np.where(result.updated, _TRACKING, _COASTING).astype(np.int8)
        status[result.initialised] = _INIT
        status[rejected & live] = _REJECTED
        status[~live] = _LOST
        moving = self.adaptive is not None and self.adaptive.moving
        self._age += 1
        self._age[~live] = 0
        self._unseen += 1
        self._unseen[result.updated] = 0
        if self.geometry is None:
            return TrackResult(
                position_mm=result.position_mm,
                velocity_mm_s=result.velocity_mm_s,
                std_mm=result.std_mm,
                nis=result.nis,
                status=status,
                moving=moving,
            )
        return self._with_geometry(self.geometry, z_mm, dt_s, result, status, live, moving)

    # -- geometry: occlusion, pose, reconstruction ----------------------------------------

    def _with_geometry(
        self,
        settings: GeometrySettings,
        z_mm: FloatArray,
        dt_s: float,
        result: StepResult,
        status: NDArray[np.int8],
        live: BoolArray,
        moving: bool,
    ) -> TrackResult:
        g = settings.geometry_mm
        seen = np.isfinite(z_mm).all(axis=1) & live
        self._push_detection(z_mm, result, seen)
        geo_levels = self._deletion_levels()
        if not self._latch.latched.any():
            candidate, level, by_geometry = self._candidate(moving, geo_levels, dt_s)
            self._latch.update_raise(candidate, level)
            if self._latch.latched.any():
                self._clear.clear(np.ones(self.n, dtype=bool))
                self._raised_by_geometry = by_geometry
        latched = self._latch.latched.copy()
        trusted = live & ~latched & (self._age > settings.clear_window)
        trusted &= self._unseen <= COAST_TRUST_FRAMES
        fit = self._fitter.fit(result.position_mm, trusted)
        untrusted = ~trusted | ~seen
        shift = np.full(self.n, np.nan)
        if fit is not None and latched.any():
            row = int(np.flatnonzero(latched)[0])
            # A shift the deletion test raised is cleared by the same test (it needs no
            # extrapolation from the others, which is poor for a fiducial far from a thin
            # triangle of them); one only the innovations saw is cleared by its residual
            # against the others' pose.
            use_geometry = self._raised_by_geometry and geo_levels is not None
            own_level = float(geo_levels[row]) if use_geometry and geo_levels is not None else None
            shift[row] = self._update_clear(g, z_mm, fit, row, seen[row], own_level)
            if not self._latch.latched[row]:
                # Uncovered: its filters spent the cover following the shifted point and
                # would take seconds to forget it; restart them from the next measurement.
                cleared = np.zeros(self.n, dtype=bool)
                cleared[row] = True
                self.reset(cleared)

        position, velocity, std = result.position_mm, result.velocity_mm_s, result.std_mm
        pose = None
        if fit is not None:
            pose = PoseEstimate(fit.rotation, fit.translation_mm, fit.fre_mm, trusted)
            # A trusted fiducial gated for a spike keeps its prediction (status rejected).
            spiked = (status == _REJECTED) & trusted
            rebuild = untrusted & ~spiked
            if rebuild.any():
                position, velocity, std = position.copy(), velocity.copy(), std.copy()
                placed = map_geometry(fit, g)
                position[rebuild] = placed[rebuild]
                # The array is rigid: its trusted fiducials' mean velocity and their
                # largest 1-σ stand in for a fiducial that has no filter of its own.
                velocity[rebuild] = result.velocity_mm_s[trusted].mean(axis=0)
                std[rebuild] = np.hypot(result.std_mm[trusted].max(axis=0), fit.fre_mm)
                status = status.copy()
                status[rebuild] = _RECONSTRUCTED
        return TrackResult(
            position_mm=position,
            velocity_mm_s=velocity,
            std_mm=std,
            nis=result.nis,
            status=status,
            occluded=self._latch.latched.copy(),
            occlusion_shift_mm=np.where(self._latch.latched, shift, np.nan),
            pose=pose,
            geometry_alarm=self._geometry_alarm(settings, fit),
            moving=moving,
        )

    def _update_clear(
        self,
        g: FloatArray,
        z_mm: FloatArray,
        fit: RigidFit,
        row: int,
        seen: bool,
        geometry_level: float | None,
    ) -> float:
        """Feed the latched fiducial's clearing test; returns its estimated shift, mm.

        The shift is the window mean of its residual against the others' pose; the
        clearing statistic is ``geometry_level`` when given, else that residual's.
        """
        leave_out = np.full((self.n, 3), np.nan)
        if seen:
            leave_out[row] = z_mm[row] - (fit.rotation @ g[row] + fit.translation_mm)
        self._clear.push(leave_out)
        mean = self._clear.mean()[row]
        count = float(self._clear.count[row])
        if count == 0:
            return float("nan")
        level = count * float(np.sum((mean / self._sigma) ** 2))
        if geometry_level is not None:
            level = geometry_level
        if count >= self._clear.window // 2:
            self._latch.update_clear(row, level)
        return float(np.linalg.norm(mean))

    def _push_detection(self, z_mm: FloatArray, result: StepResult, seen: BoolArray) -> None:
        """Feed this frame's raw-fit residuals and measurements into the test windows."""
        residual = np.full((self.n, 3), np.nan)
        if self._deletion is not None and seen.all():
            fit = self._fitter.fit(z_mm, self._all_rows)
            if fit is not None:
                # Whitened per tracker axis, then into the array frame (row vectors: r·R).
                residual = (fit.residual_mm / self._sigma) @ fit.rotation
        self._detect.push(residual)
        self._steps.push(z_mm, result.position_mm, result.velocity_mm_s, result.std_mm)

    def _jumps(self, dt_s: float) -> FloatArray:
        """The step test's statistic per fiducial, 0 where it has none."""
        stat = self._steps.statistic(dt_s)
        jumps: FloatArray = np.where(np.isfinite(stat), stat, 0.0)
        return jumps

    def _deletion_levels(self) -> FloatArray | None:
        """The deletion statistic of every fiducial over the window (χ², 3 dof), or None."""
        count = self._detect.count
        if self._deletion is None or count.min() < self._detect.window // 2:
            return None
        d, _ = self._deletion.statistics(self._detect.mean())
        levels: FloatArray = d * count  # whitened window means have variance 1/count
        return levels

    def _candidate(
        self, moving: bool, geo_levels: FloatArray | None, dt_s: float
    ) -> tuple[int | None, float, bool]:
        """The fiducial that best explains the windowed residuals, its statistic, and
        whether geometry (rather than the innovations alone) named it.

        Geometry first (the deletion test; near-ties go to the fiducial whose own
        innovations jumped). On a still array the innovation test may also name a
        fiducial on its own, which is how shifts the fit cannot see (along a coplanar
        array's normal) are caught; it is ignored while moving, where model lag and
        motion onsets also move innovations, and unless every other fiducial is quiet.
        """
        assert self.geometry is not None
        jump: FloatArray | None = None  # the step test, computed only when it is needed
        best: int | None = None
        best_level = 0.0
        by_geometry = False
        if geo_levels is not None:
            best = int(np.argmax(geo_levels))
            ties = np.flatnonzero(geo_levels >= self.geometry.tie_ratio * geo_levels[best])
            if ties.size > 1 and not moving:
                # Geometry cannot tell these apart; the step test may, if it is clear.
                jump = self._jumps(dt_s)
                loud = ties[np.argmax(jump[ties])]
                if jump[loud] > self.geometry.latch.off_level:
                    best = int(loud)
            best_level = float(geo_levels[best])
            by_geometry = True
        # The step test trusts the filter's past state: not while moving, nor in the
        # first frames after the still model took over again (a restarted bank).
        calm = not moving and (
            self.adaptive is None or self.adaptive.still_run >= 2 * self._steps.window
        )
        if calm:
            jump = self._jumps(dt_s) if jump is None else jump
            loudest = int(np.argmax(jump))
            others = np.delete(jump, loudest)
            quiet = others.max(initial=0.0) < self.geometry.latch.off_level
            if quiet and jump[loudest] > best_level:
                best, best_level, by_geometry = loudest, float(jump[loudest]), False
        return best, best_level, by_geometry

    def _geometry_alarm(self, settings: GeometrySettings, fit: RigidFit | None) -> bool:
        """FRE above ``fre_max_mm`` for ``fre_frames`` frames raises; as many below clear."""
        if fit is not None:
            over = fit.fre_mm > settings.fre_max_mm
            self._fre_run = self._fre_run + 1 if over != self._alarm else 0
            if self._fre_run >= settings.fre_frames:
                self._alarm = over
                self._fre_run = 0
        return self._alarm
