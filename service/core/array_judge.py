"""The array-level judgement: occlusion tests, rigid pose and reconstruction.

``ArrayJudge.judge`` runs after the filters on every frame of an array with known
geometry. Each frame with every fiducial seen, a windowed rigid-fit deletion test on the
raw measurements names a shifted fiducial; on a still array the step test against each
filter's past prediction (``occlusion.StepTest``) breaks geometric ties and catches
shifts the fit cannot see (along a coplanar array's normal); ``occlusion.OcclusionLatch``
adds hysteresis. The pose is then fitted to the trusted filtered positions and every
untrusted fiducial (covered, missing, restarted) is reconstructed from it, except that a
covered fiducial gets the better estimates of ``covered`` (which do not inherit the
pose's lever-arm error): on a still array its pre-cover position carried by the array's
common displacement, which also clears it; otherwise its own shifted filter minus the
step estimated over the cover. Both are fused with the reconstruction by covariance. See
``docs/robustness.md`` for the statistics, thresholds and measured behaviour.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, NamedTuple, TypeVar

import numpy as np
from numpy.typing import NDArray

from .covered import StepEstimate, StillAnchor, fuse, reconstruction_gain
from .geometry import DeletionTest, RigidFit, RigidFitter, map_geometry
from .kalman import StepResult
from .occlusion import LatchSettings, OcclusionLatch, StepTest, WindowMean
from .status import RECONSTRUCTED, REJECTED

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]
ArrayT = TypeVar("ArrayT", bound=np.ndarray[Any, Any])

#: Frames a fiducial may go unmeasured (spike rejections, a missed frame) and still
#: enter the pose fit with its predicted position.
COAST_TRUST_FRAMES = 2

#: A covered fiducial is anchored to its pre-cover position only while every trusted
#: fiducial's filtered speed is below this, mm/s (the adaptive model's
#: ``still_speed_mm_s``): the anchor neglects rotation.
ANCHOR_SPEED_MM_S = 5.0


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
            are indistinguishable by geometry; the step test picks among them.
    """

    geometry_mm: FloatArray
    fre_max_mm: float = 0.5
    fre_frames: int = 20
    detect_window: int = 20
    clear_window: int = 20
    latch: LatchSettings = field(default_factory=LatchSettings)
    tie_ratio: float = 0.7


class FrameInputs(NamedTuple):
    """What the tracker hands the judge each frame (rows in the tracker's order).

    Attributes:
        z_mm: the measurements after the spike gate, (N, 3) mm, NaN rows unseen.
        dt_s: time since the previous frame, s.
        result: the output filter bank's step.
        status: status codes so far (``status`` constants), (N,).
        live: rows whose output filter holds a state, (N,).
        moving: the adaptive filter is on its moving model.
        still_run: frames the still model has been the output (large without one).
        age: frames since each filter (re)started, (N,).
        unseen: consecutive frames without a measurement used, (N,).
        measured_mm: the measurements before the spike gate, (N, 3) mm; None = as z_mm.
    """

    z_mm: FloatArray
    dt_s: float
    result: StepResult
    status: NDArray[np.int8]
    live: BoolArray
    moving: bool
    still_run: int
    age: IntArray
    unseen: IntArray
    measured_mm: FloatArray | None = None


class Judgement(NamedTuple):
    """The judge's answer: published values (reconstructed rows replaced) and verdicts.

    ``restart`` marks fiducials whose cover just came off: their filters followed the
    shifted point and must be restarted by the tracker.
    """

    position_mm: FloatArray
    velocity_mm_s: FloatArray
    std_mm: FloatArray
    status: NDArray[np.int8]
    occluded: BoolArray
    occlusion_shift_mm: FloatArray
    pose: PoseEstimate | None
    geometry_alarm: bool
    restart: BoolArray


class ArrayJudge:
    """Occlusion tests, pose and reconstruction of one array with known geometry.

    Args:
        n: fiducials, in the tracker's row order.
        settings: the geometry and the tests' settings.
        r_mm2: measurement variance per axis, mm², (3,).
    """

    def __init__(self, n: int, settings: GeometrySettings, r_mm2: FloatArray) -> None:
        if settings.geometry_mm.shape != (n, 3):
            raise ValueError(f"geometry_mm must have shape ({n}, 3)")
        self.n = n
        self.settings = settings
        self._fitter = RigidFitter(settings.geometry_mm)
        self._all_rows = np.ones(n, dtype=bool)
        self._deletion = DeletionTest.build(settings.geometry_mm, np.ones(n, dtype=bool))
        self._latch = OcclusionLatch(n, settings.latch)
        self._detect = WindowMean(n, settings.detect_window)
        self._steps = StepTest(n, settings.detect_window, r_mm2)
        self._clear = WindowMean(n, settings.clear_window)
        self._fre_run = 0
        self._alarm = False
        self._raised_by_geometry = False
        self._sigma = np.sqrt(r_mm2)
        self._anchor = StillAnchor(n, r_mm2)
        self._blend: dict[tuple[bytes, int], FloatArray] = {}
        self._gains: dict[tuple[bytes, int], tuple[FloatArray, FloatArray]] = {}
        self._steps_b: dict[int, StepEstimate] = {}
        # Consecutive frames each anchored row's residual has been neither its step nor 0.
        self._drifting: dict[int, int] = {}
        self._eye3 = np.eye(3)
        self._inv_r: list[float] = (1.0 / np.asarray(r_mm2, dtype=np.float64)).tolist()
        self._r_info = np.diag(1.0 / np.asarray(r_mm2, dtype=np.float64))
        # What most frames answer, shared from frame to frame (read-only, so that no
        # consumer can change the next frame's): nothing occluded, no shift, no restart.
        self._none = _read_only(np.zeros(n, dtype=bool))
        self._no_shift = _read_only(np.full(n, np.nan))
        self._masks: dict[tuple[bool, ...], BoolArray] = {}
        self._unseen_rows = [[math.nan] * 3 for _ in range(n)]

    def drop(self, rows: BoolArray) -> None:
        """Forget ``rows`` (their filters were reset)."""
        self._latch.drop(rows)
        for window in (self._detect, self._clear):
            window.clear(rows)
        self._steps.clear(rows)

    def judge(self, frame: FrameInputs) -> Judgement:
        """Run the occlusion tests, fit the pose and reconstruct, for one frame."""
        settings = self.settings
        g = settings.geometry_mm
        z_mm, result, status = frame.z_mm, frame.result, frame.status
        # The masks as plain bools: N = 4 rows cost less than the numpy calls would.
        z_rows: list[list[float]] = z_mm.tolist()
        live_rows: list[bool] = frame.live.tolist()
        seen = [
            live and math.isfinite(x) and math.isfinite(y) and math.isfinite(z)
            for (x, y, z), live in zip(z_rows, live_rows, strict=True)
        ]
        self._push_detection(z_mm, z_rows, result, all(seen))
        geo_levels = self._deletion_levels()
        newly_latched = False
        latched: list[bool] = self._latch.latched.tolist()
        if not any(latched):
            candidate, level, by_geometry = self._candidate(frame, geo_levels)
            if self._latch.update_raise(candidate, level, by_geometry):
                self._clear.clear(np.ones(self.n, dtype=bool))
                self._raised_by_geometry = by_geometry
                newly_latched = True
                latched = self._latch.latched.tolist()
        any_latched = any(latched)
        trusted_rows = tuple(
            live and not hit and age > settings.clear_window and unseen <= COAST_TRUST_FRAMES
            for live, hit, age, unseen in zip(
                live_rows, latched, frame.age.tolist(), frame.unseen.tolist(), strict=True
            )
        )  # fmt: skip
        trusted = self._mask(trusted_rows)
        fit = self._fitter.fit(result.position_mm, trusted)
        latched_rows = [row for row, hit in enumerate(latched) if hit]
        anchored, covered = self._covered(frame, fit, trusted, latched_rows, newly_latched)
        occluded, occlusion_shift, restart = self._none, self._no_shift, self._none
        if fit is not None and any_latched:
            shift = np.full(self.n, np.nan)
            restart = np.zeros(self.n, dtype=bool)
            row = latched_rows[0]
            # A shift the deletion test raised is cleared by the same test (it needs no
            # extrapolation from the others, which is poor for a fiducial far from a thin
            # triangle of them); one only the step test saw is cleared by its residual
            # against the others' pose.
            use_geometry = self._raised_by_geometry and geo_levels is not None
            own_level = geo_levels[row] if use_geometry and geo_levels is not None else None
            shift[row] = self._update_clear(
                g, z_mm, fit, row, seen[row], own_level, anchored.get(row)
            )
            if not np.isfinite(shift[row]) and frame.measured_mm is not None:
                # Raised on a frame whose measurement the spike gate held back (a step
                # trips it for a frame or two): size the shift from the measurement
                # itself rather than raise the alert without a value.
                placed_row = fit.rotation @ g[row] + fit.translation_mm
                shift[row] = float(np.linalg.norm(frame.measured_mm[row] - placed_row))
            if not self._latch.latched[row]:
                # Uncovered: its filters spent the cover following the shifted point and
                # would take seconds to forget it; restart them from the next measurement.
                restart[row] = True
            occlusion_shift = shift
        if any_latched:  # only then can the clearing test have changed the latch
            occluded = self._latch.latched.copy()
            occlusion_shift = np.where(occluded, occlusion_shift, np.nan)

        position, velocity, std = result.position_mm, result.velocity_mm_s, result.std_mm
        pose = None
        if fit is not None:
            pose = PoseEstimate(fit.rotation, fit.translation_mm, fit.fre_mm, trusted)
            # Rebuilt: the untrusted or unseen, except a trusted fiducial gated for a
            # spike, which keeps its prediction (status rejected).
            rebuild_rows = [
                not (used and looked) and not (code == REJECTED and used)
                for used, looked, code in zip(trusted_rows, seen, status.tolist(), strict=True)
            ]
            if any(rebuild_rows):
                rebuild = np.array(rebuild_rows)
                position, velocity, std = position.copy(), velocity.copy(), std.copy()
                placed = map_geometry(fit, g)
                for row, estimate in covered.items():
                    placed[row] = estimate
                position[rebuild] = placed[rebuild]
                # The array is rigid: its trusted fiducials' mean velocity and their
                # largest 1-σ stand in for a fiducial that has no filter of its own.
                velocity[rebuild] = result.velocity_mm_s[trusted].mean(axis=0)
                std[rebuild] = np.hypot(result.std_mm[trusted].max(axis=0), fit.fre_mm)
                status = status.copy()
                status[rebuild] = RECONSTRUCTED
        return Judgement(
            position_mm=position,
            velocity_mm_s=velocity,
            std_mm=std,
            status=status,
            occluded=occluded,
            occlusion_shift_mm=occlusion_shift,
            pose=pose,
            geometry_alarm=self._geometry_alarm(settings, fit),
            restart=restart,
        )

    def _mask(self, rows: tuple[bool, ...]) -> BoolArray:
        """``rows`` as a read-only boolean array, one per pattern (a few, frame after
        frame): it is published as the pose's ``used``, so it must not change."""
        mask = self._masks.get(rows)
        if mask is None:
            mask = self._masks[rows] = _read_only(np.array(rows, dtype=bool))
        return mask

    def _covered(
        self,
        frame: FrameInputs,
        fit: RigidFit | None,
        trusted: BoolArray,
        latched_rows: list[int],
        newly_latched: bool,
    ) -> tuple[dict[int, FloatArray], dict[int, FloatArray]]:
        """Estimates of covered (or just uncovered) fiducials better than the pose's.

        Returns the rows anchored on a still array (their estimates also feed the
        clearing test) and every row with an estimate to publish instead of the
        reconstruction, both as ``{row: position (3,) mm}``.
        """
        anchor, steps, result = self._anchor, self._steps_b, frame.result
        anchor.push(frame.z_mm, result.position_mm, result.std_mm, result.velocity_mm_s, frame.dt_s)
        anchored: dict[int, FloatArray] = {}
        covered: dict[int, FloatArray] = {}
        if not (newly_latched or steps or anchor.anchors):
            return anchored, covered  # the common case: nothing covered
        still = not frame.moving
        if still and (newly_latched or anchor.anchors):
            still = self._slow(result, trusted)
        if anchor.anchors and not still:
            # Rotation is no longer negligible: the anchors end, and their clearing test
            # gives way to the pose's (from a fresh window).
            for row in anchor.anchors:
                self._clear.clear(np.arange(self.n) == row)
            anchor.stop_all()
        for row in [row for row in steps if row not in latched_rows]:
            del steps[row]
            self._drifting.pop(row, None)
        if newly_latched:
            row = latched_rows[0]
            steps[row] = StepEstimate()
            # Only at the raise, and only over frames where the still model was the output
            # (the array has not turned), at least as many as the step test needs.
            span = min(frame.still_run, anchor.history)
            if still and span >= 2 * self._steps.window and anchor.start(row, trusted, span):
                seed = anchor.anchors[row]
                steps[row].add(seed.step_mm, np.diag(1.0 / seed.step_var_mm2))
        for row in [row for row in anchor.anchors if trusted[row]]:
            anchor.stop(row)  # its restarted filter is trusted again
        if fit is None:
            return anchored, covered
        g, position = self.settings.geometry_mm, result.position_mm
        rotation = fit.rotation
        for row in set(anchor.anchors) | set(steps):
            rebuilt = rotation @ g[row] + fit.translation_mm
            step = steps.get(row)
            consistent, steady = self._consistent(row, step) if step is not None else (True, True)
            if row in anchor.anchors and not consistent:
                # The residual against the anchor strays from its step and from zero (the
                # array turns faster than the drift follows): back to the reconstruction
                # and its clearing test for the rest of this cover.
                anchor.stop(row)
                del steps[row]
                self._clear.clear(np.arange(self.n) == row)
                continue
            # The drift regression learns only while the residual still matches the step:
            # a cover coming off must not bend the drift it is tested against.
            z_learn = frame.z_mm[row] if steady else None
            estimate = anchor.estimate(row, position, trusted, z_learn)
            if estimate is not None:
                blend = rotation @ self._blend_gain(trusted, row) @ rotation.T
                anchored[row] = covered[row] = estimate + blend @ (rebuilt - estimate)
                z_row = frame.z_mm[row]
                if step is not None and np.isfinite(z_row).all():
                    step.add(z_row - anchored[row], self._r_info)
                continue
            own = position[row]
            if step is None or not np.isfinite(own).all():
                continue
            # The pose's reconstruction and the fiducial's own (shifted) filter, both in
            # units of the trusted filters' variance σ² (their mean per axis): the
            # reconstruction's covariance is σ²·K (the lever-arm gain), the own filter's
            # about σ²·I, so one frame's observation of the step weighs (K + I)⁻¹ / σ².
            std = result.std_mm[trusted]
            var = float((std * std).sum()) / std.size
            gain, info = self._gain(trusted, row)
            k_rec = var * (rotation @ gain @ rotation.T)
            k_own = var * self._eye3
            step.add(own - rebuilt, rotation @ info @ rotation.T / var)
            known = step.value()
            if known is not None:
                b, b_cov = known
                covered[row] = fuse(own - b, k_own + b_cov, rebuilt, k_rec)
        return anchored, covered

    def _consistent(self, row: int, step: StepEstimate) -> tuple[bool, bool]:
        """Whether ``row``'s residual against its anchor still looks like a constant step,
        and whether it matches that step closely (below ``off_level``).

        The clearing window's mean of that residual must be close to the step estimated
        since the onset, or to zero (the cover is off). A cover coming off passes
        through neither for up to a window; a drift stays away from both, so it takes
        more than ``clear_window`` such frames in a row to call the anchor broken.
        """
        count = self._clear.count_rows[row]
        known = step.value()
        if known is None or count < self._clear.window // 2:
            return True, True  # too few frames yet (gated spikes leave gaps in the window)
        # Plain floats: three axes.
        mean = self._clear.mean_rows()[row]
        step_mm: list[float] = known[0].tolist()
        level = self.settings.latch.on_level
        off_step = count * sum(
            (m - b) ** 2 * w for m, b, w in zip(mean, step_mm, self._inv_r, strict=True)
        )
        off_zero = count * sum(m * m * w for m, w in zip(mean, self._inv_r, strict=True))
        run = self._drifting.get(row, 0) + 1 if off_step > level and off_zero > level else 0
        self._drifting[row] = run
        return run <= self.settings.clear_window, off_step < self.settings.latch.off_level

    @staticmethod
    def _slow(result: StepResult, trusted: BoolArray) -> bool:
        """Whether every trusted fiducial's filtered speed is below ``ANCHOR_SPEED_MM_S``.

        The motion-adaptive filter says "moving" first; this also guards the other
        models, which never do.
        """
        # Plain floats: four rows cost less than the numpy calls they would take.
        limit = ANCHOR_SPEED_MM_S**2
        return all(
            vx * vx + vy * vy + vz * vz < limit
            for (vx, vy, vz), used in zip(
                result.velocity_mm_s.tolist(), trusted.tolist(), strict=True
            )
            if used
        )

    def _gain(self, trusted: BoolArray, row: int) -> tuple[FloatArray, FloatArray]:
        """``reconstruction_gain`` K of ``row`` from the ``trusted`` rows and ``(K + I)⁻¹``,
        both in the array frame, (3, 3), cached per subset."""
        key = (trusted.tobytes(), row)
        cached = self._gains.get(key)
        if cached is None:
            gain = reconstruction_gain(self.settings.geometry_mm, trusted, row)
            cached = (gain, np.asarray(np.linalg.inv(gain + np.eye(3)), dtype=np.float64))
            self._gains[key] = cached
        return cached

    def _blend_gain(self, trusted: BoolArray, row: int) -> FloatArray:
        """Weight of the pose's reconstruction against ``row``'s anchor, array frame (3, 3).

        Both estimates' errors come from filters of the same kind, of variance ``σ²`` per
        axis: the reconstruction's covariance is ``σ²·K`` (``reconstruction_gain``), the
        anchor's about ``σ²·c·I`` with ``c = 1 + 2/m`` (its own error at the reference,
        plus the change of the mean of the ``m`` carrying fiducials' errors). Their
        inverse-variance fusion is ``anchor + c·(K + c·I)⁻¹·(rebuilt − anchor)``: the
        anchor along the directions the pose magnifies, the pose where it is precise.
        """
        key = (trusted.tobytes(), row)
        cached = self._blend.get(key)
        if cached is not None:
            return cached
        c = 1.0 + 2.0 / int(trusted.sum())
        gain = np.asarray(
            c * np.linalg.inv(self._gain(trusted, row)[0] + c * np.eye(3)), np.float64
        )
        self._blend[key] = gain
        return gain

    def _update_clear(
        self,
        g: FloatArray,
        z_mm: FloatArray,
        fit: RigidFit,
        row: int,
        seen: bool,
        geometry_level: float | None,
        anchored_mm: FloatArray | None,
    ) -> float:
        """Feed the latched fiducial's clearing test; returns its estimated shift, mm.

        The shift is the window mean of its residual against its anchored position
        (``anchored_mm``, on a still array) or else against the others' pose. The
        clearing statistic is that residual's, except that without an anchor a shift the
        deletion test raised is cleared by ``geometry_level``.
        """
        leave_out = np.full((self.n, 3), np.nan)
        if anchored_mm is not None:
            geometry_level = None  # the anchor's residual does not magnify the others' errors
            if seen:
                leave_out[row] = z_mm[row] - anchored_mm
        elif seen:
            leave_out[row] = z_mm[row] - (fit.rotation @ g[row] + fit.translation_mm)
        self._clear.push(leave_out)
        mean = np.array(self._clear.mean_rows()[row])
        count = self._clear.count_rows[row]
        if count == 0:
            return float("nan")
        level = count * float(np.sum((mean / self._sigma) ** 2))
        if geometry_level is not None:
            level = geometry_level
        if count >= self._clear.window // 2:
            self._latch.update_clear(row, level)
        return float(np.linalg.norm(mean))

    def _push_detection(
        self, z_mm: FloatArray, z_rows: list[list[float]], result: StepResult, all_seen: bool
    ) -> None:
        """Feed this frame's raw-fit residuals and measurements (``z_mm``, also as
        ``z_rows``) into the test windows."""
        residual: FloatArray | None = None
        if self._deletion is not None and all_seen:
            fit = self._fitter.fit(z_mm, self._all_rows, z_rows)
            if fit is not None:
                # Whitened per tracker axis, then into the array frame (row vectors: r·R).
                residual = (fit.residual_mm / self._sigma) @ fit.rotation
        if residual is None:
            self._detect.push_rows(self._unseen_rows)
        else:
            self._detect.push(residual)
        self._steps.push(z_mm, result.position_mm, result.velocity_mm_s, result.std_mm, z_rows)

    def _jumps(self, dt_s: float) -> list[float]:
        """The step test's statistic per fiducial, 0 where it has none (or it is infinite)."""
        # A list: the callers pick maxima among four values, cheaper in plain Python.
        return [
            value if math.isfinite(value) else 0.0 for value in self._steps.statistic_rows(dt_s)
        ]

    def _deletion_levels(self) -> list[float] | None:
        """The deletion statistic of every fiducial over the window (χ², 3 dof), or None."""
        count = self._detect.count_rows
        if self._deletion is None or min(count) < self._detect.window // 2:
            return None
        d = self._deletion.statistic_rows(self._detect.mean_rows())
        # Whitened window means have variance 1/count.
        return [value * frames for value, frames in zip(d, count, strict=True)]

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
                if jump[loud] > self.settings.latch.off_level:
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
            quiet = others < self.settings.latch.off_level
            if quiet and jump[loudest] > best_level:
                # Named by the step test; geometry backs it if its own statistic for the
                # same fiducial is over the raise level too (then the shorter confirmation
                # and the geometric clearing test apply).
                backed = (
                    geo_levels is not None and geo_levels[loudest] > self.settings.latch.on_level
                )
                best, best_level, by_geometry = loudest, jump[loudest], backed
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


def _read_only(array: ArrayT) -> ArrayT:
    """``array``, made read-only."""
    array.flags.writeable = False
    return array


def _first_max(values: list[float]) -> int:
    """Index of the first largest of finite ``values`` (``np.argmax`` on plain floats)."""
    return values.index(max(values))
