"""What an array's geometry gives back: trust, the pose, covered estimates, the rebuild.

Each frame the pose is fitted to the *trusted* filtered positions (live, not latched as
covered, run for a clearing window since their restart, measured within
``COAST_TRUST_FRAMES``), and every untrusted or unseen fiducial is published at its
reconstruction ``R·g + t``, except that a covered fiducial gets the better estimates of
``covered.py``, which do not inherit the pose's lever-arm error: on a still array its
pre-cover position carried by the array's common displacement (``StillAnchor``),
otherwise its own shifted filter minus the step estimated over the cover
(``StepEstimate``), each fused with the reconstruction by covariance. The pose's FRE
raises the ``geometry`` alarm. See ``docs/robustness.md``.

Units: mm, mm², mm/s; frames are counts.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from .covered import StepEstimate, StillAnchor, fuse, reconstruction_gain
from .detector import read_only
from .geometry import RigidFit, RigidFitter, map_geometry
from .occlusion import WindowMean
from .onset import step_in_motion
from .settings import GeometrySettings
from .status import RECONSTRUCTED, REJECTED
from .steps import StepResult

if TYPE_CHECKING:
    from .array_judge import FrameInputs

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: Frames after the raise at which a covered fiducial without an anchor has its step
#: estimated from its own track (``onset.step_in_motion``): the raise comes 10–25 frames
#: after the onset, so its span then holds ~25–40 frames of the step and, in the
#: anchor's 80-frame history, at least ``onset.MIN_BEFORE`` before it.
SEED_DELAY_FRAMES = 15

#: Frames a fiducial may go unmeasured (spike rejections, a missed frame) and still
#: enter the pose fit with its predicted position.
COAST_TRUST_FRAMES = 2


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


class Reconstructor:
    """Trust, pose, covered estimates and reconstruction of one array.

    Args:
        n: fiducials, in the tracker's row order.
        settings: the geometry and the tests' settings.
        r_mm2: measurement variance per axis, mm², (3,).
        fitter: the array's rigid fitter (shared with the detector).
        anchor_speed_mm_s: a covered fiducial is anchored to its pre-cover position only
            while every trusted fiducial's filtered speed is below this (the anchor
            neglects rotation): the adaptive model's ``still_speed_mm_s``.
    """

    def __init__(
        self,
        n: int,
        settings: GeometrySettings,
        r_mm2: FloatArray,
        fitter: RigidFitter,
        anchor_speed_mm_s: float,
    ) -> None:
        self.n = n
        self.settings = settings
        self.fitter = fitter
        self._anchor_speed_sq = anchor_speed_mm_s**2
        self._fre_run = 0
        self._alarm = False
        # The drift regression's residuals wait out the clearing window, whose frames must
        # not fit their own test.
        self._anchor = StillAnchor(n, r_mm2, lag_frames=settings.clear_window)
        self._blend: dict[tuple[bytes, int], FloatArray] = {}
        self._gains: dict[tuple[bytes, int], tuple[FloatArray, FloatArray]] = {}
        self._steps: dict[int, StepEstimate] = {}
        # Consecutive frames each anchored row's residual has been neither its step nor 0.
        self._drifting: dict[int, int] = {}
        # Frames since each covered row was latched.
        self._since_latch: dict[int, int] = {}
        self._eye3 = np.eye(3)
        self._inv_r: list[float] = (1.0 / np.asarray(r_mm2, dtype=np.float64)).tolist()
        self._r_mm2 = np.asarray(r_mm2, dtype=np.float64)
        self._r_info = np.diag(1.0 / np.asarray(r_mm2, dtype=np.float64))
        self._masks: dict[tuple[bool, ...], BoolArray] = {}

    def trust(
        self, frame: FrameInputs, live: list[bool], latched: list[bool]
    ) -> tuple[tuple[bool, ...], BoolArray]:
        """The rows the pose is fitted to, as bools and as a read-only mask (N,): live,
        not latched, run for a clearing window since their restart, and measured within
        ``COAST_TRUST_FRAMES``."""
        mature = self.settings.clear_window
        rows = tuple(
            [
                alive and not hit and age > mature and unseen <= COAST_TRUST_FRAMES
                for alive, hit, age, unseen in zip(
                    live, latched, frame.age.tolist(), frame.unseen.tolist(), strict=True
                )
            ]
        )  # a list first: each step of a generator would be a Python call
        # One mask per pattern (a few, frame after frame): it is published as the pose's
        # ``used``, so it must not change.
        mask = self._masks.get(rows)
        if mask is None:
            mask = self._masks[rows] = read_only(np.array(rows, dtype=bool))
        return rows, mask

    def rebuild(
        self,
        frame: FrameInputs,
        fit: RigidFit | None,
        trusted_rows: tuple[bool, ...],
        trusted: BoolArray,
        seen: list[bool],
        covered: dict[int, FloatArray],
    ) -> tuple[FloatArray, FloatArray, FloatArray, NDArray[np.int8], PoseEstimate | None]:
        """Published position, velocity, 1-σ (N, 3) and status (N,), and the pose.

        Rebuilt from the pose: the untrusted or unseen, except a trusted fiducial gated
        for a spike, which keeps its prediction (status rejected); a covered one at its
        estimate in ``covered`` (3,) mm by row.
        """
        result, status = frame.result, frame.status
        position, velocity, std = result.position_mm, result.velocity_mm_s, result.std_mm
        if fit is None:
            return position, velocity, std, status, None
        pose = PoseEstimate(fit.rotation, fit.translation_mm, fit.fre_mm, trusted)
        rebuild_rows = [
            not (used and looked) and not (code == REJECTED and used)
            for used, looked, code in zip(trusted_rows, seen, status.tolist(), strict=True)
        ]
        if any(rebuild_rows):
            rebuild = np.array(rebuild_rows)
            position, velocity, std = position.copy(), velocity.copy(), std.copy()
            placed = map_geometry(fit, self.settings.geometry_mm)
            for row, estimate in covered.items():
                placed[row] = estimate
            position[rebuild] = placed[rebuild]
            # The array is rigid: its trusted fiducials' mean velocity and their largest
            # 1-σ stand in for a fiducial that has no filter of its own.
            velocity[rebuild] = result.velocity_mm_s[trusted].mean(axis=0)
            std[rebuild] = np.hypot(result.std_mm[trusted].max(axis=0), fit.fre_mm)
            status = status.copy()
            status[rebuild] = RECONSTRUCTED
        return position, velocity, std, status, pose

    def geometry_alarm(self, fit: RigidFit | None) -> bool:
        """FRE above ``fre_max_mm`` for ``fre_frames`` frames raises; as many below clear."""
        if fit is not None:
            settings = self.settings
            over = fit.fre_mm > settings.fre_max_mm
            self._fre_run = self._fre_run + 1 if over != self._alarm else 0
            if self._fre_run >= settings.fre_frames:
                self._alarm = over
                self._fre_run = 0
        return self._alarm

    def covered(
        self,
        frame: FrameInputs,
        fit: RigidFit | None,
        trusted: BoolArray,
        latched_rows: list[int],
        newly_latched: bool,
        clearing: WindowMean,
    ) -> tuple[dict[int, FloatArray], dict[int, FloatArray]]:
        """Estimates of covered (or just uncovered) fiducials better than the pose's.

        ``clearing`` is the detector's clearing window: its residual tells whether an
        anchor still holds, and it restarts where an anchor ends. Returns the rows
        anchored on a still array (their estimates also feed the clearing test) and
        every row with an estimate to publish instead of the reconstruction, both as
        ``{row: position (3,) mm}``.
        """
        anchor, steps, result = self._anchor, self._steps, frame.result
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
                clearing.clear(np.arange(self.n) == row)
            anchor.stop_all()
        for row in [row for row in steps if row not in latched_rows]:
            del steps[row]
            self._drifting.pop(row, None)
            self._since_latch.pop(row, None)
        if newly_latched:
            row = latched_rows[0]
            steps[row] = StepEstimate()
            # Only at the raise, and only over frames where the still model was the output
            # (the array has not turned), at least as many as the step test needs.
            span = min(frame.still_run, anchor.history)
            if (
                still
                and span >= 2 * self.settings.detect_window
                and anchor.start(row, trusted, span)
            ):
                seed = anchor.anchors[row]
                steps[row].add(seed.step_mm, np.diag(1.0 / seed.step_var_mm2))
            self._since_latch[row] = 0
        for row in list(steps):
            frames = self._since_latch.get(row, 0) + 1
            self._since_latch[row] = frames
            if frames == SEED_DELAY_FRAMES and row not in anchor.anchors:
                # No anchor (moving): the step as the fiducial's own track shows it, a
                # jump on a smooth curve, before the pose's residuals add to it.
                jump = step_in_motion(*anchor.recent(row), self._r_mm2)
                if jump is not None:
                    steps[row].add(jump[0], np.diag(1.0 / jump[1]))
        for row in [row for row in anchor.anchors if trusted[row]]:
            anchor.stop(row)  # its restarted filter is trusted again
        if fit is None:
            return anchored, covered
        g, position = self.settings.geometry_mm, result.position_mm
        rotation = fit.rotation
        for row in set(anchor.anchors) | set(steps):
            rebuilt = fit.place(g[row])
            step = steps.get(row)
            consistent, steady = (
                self._consistent(row, step, clearing) if step is not None else (True, True)
            )
            if row in anchor.anchors and not consistent:
                # The residual against the anchor strays from its step and from zero (the
                # array turns faster than the drift follows): back to the reconstruction
                # and its clearing test for the rest of this cover.
                anchor.stop(row)
                del steps[row]
                clearing.clear(np.arange(self.n) == row)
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

    def _consistent(self, row: int, step: StepEstimate, clearing: WindowMean) -> tuple[bool, bool]:
        """Whether ``row``'s residual against its anchor still looks like a constant step,
        and whether it matches that step closely (below ``off_level``).

        The clearing window's mean of that residual must be close to the step estimated
        since the onset, or to zero (the cover is off). A cover coming off passes
        through neither for up to a window; a drift stays away from both, so it takes
        more than ``clear_window`` such frames in a row to call the anchor broken.
        """
        count = clearing.count_rows[row]
        known = step.value()
        if known is None or count < clearing.window // 2:
            return True, True  # too few frames yet (gated spikes leave gaps in the window)
        # Plain floats: three axes.
        mean = clearing.mean_rows()[row]
        step_mm: list[float] = known[0].tolist()
        latch = self.settings.latch
        off_step = count * sum(
            (m - b) ** 2 * w for m, b, w in zip(mean, step_mm, self._inv_r, strict=True)
        )
        off_zero = count * sum(m * m * w for m, w in zip(mean, self._inv_r, strict=True))
        run = (
            self._drifting.get(row, 0) + 1
            if off_step > latch.on_level and off_zero > latch.on_level
            else 0
        )
        self._drifting[row] = run
        return run <= self.settings.clear_window, off_step < latch.off_level

    def _slow(self, result: StepResult, trusted: BoolArray) -> bool:
        """Whether every trusted fiducial's filtered speed is below the anchor's speed.

        The motion-adaptive filter says "moving" first; this also guards the other
        models, which never do.
        """
        # Plain floats: four rows cost less than the numpy calls they would take.
        limit = self._anchor_speed_sq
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
