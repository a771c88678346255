"""One array's numeric tracking step: gating, filtering, occlusion, pose, reconstruction.

``ArrayTracker.step`` takes one frame of measured positions and returns, per fiducial,
what the service publishes: position, velocity, 1-σ, NIS and a status, plus the array's
judgements (which fiducial is covered, its pose, whether the fit is out of limits). It
holds no notion of seq, keys, clocks or alerts; the pipeline (``service/pipeline.py``)
edge-detects those judgements into alerts and calls ``reset`` when it declares a
fiducial lost. The order of one step:

1. predict every filter and gate single-frame spikes (``occlusion.gate_rows``); on
   the usual frame the filter's proposed step answers the gate, since its innovations
   are the predictions' errors, and is taken as it is. A fiducial seen again after a
   gap is not judged by its coasted prediction alone (``reacquire``): if that
   prediction misses, the other fiducials' rigid fit vouches for the measurement (its
   filter restarts there and is trusted at once) or refutes it (rejected, a spike);
   without geometry the return is taken;
2. step the filter (one bank, or the still/moving/fast banks of ``adaptive``); a filter
   that (re)started on this frame takes the rigid motion of the array's other
   fiducials (``reacquire.rigid_rate``) instead of ``v = a = 0``;
3. with geometry, ``array_judge.ArrayJudge``: the occlusion tests name a shifted
   fiducial, the pose is fitted to the trusted filtered positions and the others are
   reconstructed from it;
4. with geometry and ``fusion``, ``fusion_step.ArrayFusion``: the array's pose filtered
   from the trusted fiducials' measurements is published as their positions, each
   fiducial's own estimate beside it.

See ``docs/robustness.md`` for the statistics, thresholds and measured behaviour.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from .adaptive import MotionAdaptiveFilter
from .array_judge import ArrayJudge, FrameInputs
from .cache import FilterCache
from .fusion_step import ArrayFusion
from .kalman import FilterBank, StepResult
from .noise import ProcessNoise
from .occlusion import gate_rows
from .reacquire import FrameGate, Vouch, review, seed_started
from .reconstruct import COAST_TRUST_FRAMES, PoseEstimate
from .rigid_fusion import PoseModels
from .settings import GateSettings, GeometrySettings, ModelSettings, SwitchSettings
from .status import TRACKING, FiducialStatus, status_codes
from .track_result import TrackResult

__all__ = [
    "ArrayTracker",
    "FiducialStatus",
    "GateSettings",
    "GeometrySettings",
    "PoseEstimate",
    "TrackResult",
]

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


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
        fast_noise: the fast model (with ``moving_noise``), None for none.
        gate: the spike gate, or None for none (the paper).
        geometry: the array's geometry and occlusion settings, or None (no pose).
        cache: start paths shared with the other trackers of the same owner (one per
            service instance); None for the tracker's own.
        fusion: publish the array's fused pose (``fusion_step``; needs ``geometry``),
            or None.
    """

    def __init__(
        self,
        n: int,
        noise: ProcessNoise,
        r_mm2: tuple[float, float, float],
        p0_diag: tuple[float, float, float],
        *,
        moving_noise: ProcessNoise | None = None,
        moving_p0_diag: tuple[float, float, float] = ModelSettings.moving_p0_diag,
        switch: SwitchSettings | None = None,
        fast_noise: ProcessNoise | None = None,
        gate: GateSettings | None = None,
        geometry: GeometrySettings | None = None,
        cache: FilterCache | None = None,
        fusion: PoseModels | None = None,
    ) -> None:
        self.n = n
        self.r_mm2 = np.asarray(r_mm2, dtype=np.float64)
        cache = cache if cache is not None else FilterCache()
        switch = switch or SwitchSettings()
        self.adaptive: MotionAdaptiveFilter | None = None
        if moving_noise is not None:
            self.adaptive = MotionAdaptiveFilter(
                n,
                noise,
                moving_noise,
                r_mm2,
                p0_diag,
                switch,
                moving_p0_diag,
                fast_noise,
                cache,
            )
            self.bank = self.adaptive.still
        else:
            self.bank = FilterBank(n, noise, r_mm2, p0_diag, cache)
        self.gate = gate
        # Per-fiducial counters as plain lists: at N = 4, list arithmetic costs less than
        # the numpy calls it replaces, and they are read back one row at a time.
        self._over_run = [0] * n
        self._any_over = False
        # Frames stepped so far, and per fiducial the last frame its filter was not
        # live and the last frame it used a measurement: so that the usual frame
        # (every filter live and updated) needs no per-fiducial bookkeeping.
        # ``frame − born`` is the age of a filter (frames since it restarted): a young
        # filter (v = 0 after a restart) lags a moving array, so it is not gated, and
        # with geometry it is reconstructed rather than trusted until it has run
        # ``clear_window`` frames. ``frame − last_used`` counts frames without a
        # measurement: a coasting filter drifts, so after ``COAST_TRUST_FRAMES`` it
        # leaves the pose fit and is reconstructed.
        self._frame = 0
        self._born = [0] * n
        # The same for the judge's trust, except that a filter restarted where the
        # geometry vouched for its measurement is trusted at once.
        self._trust_born = [0] * n
        self._last_used = [0] * n
        # Per fiducial: not seen at least once since its filter last took a measurement.
        # One that is seen again is returning from a gap (also on the frame after its
        # first measurement was rejected); one rejected while seen throughout is not.
        self._coasted = [False] * n
        self._no_rows = [False] * n  # never written: the usual "rejected"
        # Rows the geometry vouched for on this frame's return: trusted at once.
        self._trust_now: list[int] = []
        self._all_tracking = np.full(n, TRACKING, dtype=np.int8)
        self._all_tracking.flags.writeable = False
        self.geometry = geometry
        # A covered fiducial is anchored while the array is as slow as the adaptive
        # model's "still".
        self.judge = (
            ArrayJudge(n, geometry, self.r_mm2, switch.still_speed_mm_s)
            if geometry is not None
            else None
        )
        self.vouch = (
            Vouch(geometry.geometry_mm, self.r_mm2, (gate or GateSettings()).nis_gate)
            if geometry is not None
            else None
        )
        # The array's pose, filtered from the trusted fiducials' measurements and
        # published as their positions, each fiducial's own estimate beside it.
        self.fusion = (
            ArrayFusion(geometry.geometry_mm, fusion, self.r_mm2)
            if fusion is not None and geometry is not None
            else None
        )

    def _output_bank(self) -> FilterBank:
        return self.adaptive.output_bank if self.adaptive is not None else self.bank

    def reset(self, rows: BoolArray) -> None:
        """Drop the filters of ``rows``; they restart at their next measurement."""
        if self.adaptive is not None:
            self.adaptive.reset(rows)
        else:
            self.bank.reset(rows)
        for row in np.flatnonzero(rows).tolist():
            self._over_run[row] = 0
            self._born[row] = self._trust_born[row] = self._frame
        if self.judge is not None:
            self.judge.drop(rows)

    def step(self, z_mm: FloatArray, dt_s: float) -> TrackResult:
        """Track one frame: ``z_mm`` (N, 3) mm with NaN rows for unseen fiducials."""
        measured_mm = z_mm
        n = self.n
        self._frame = frame = self._frame + 1
        rejected = self._no_rows
        result = self._usual_step(z_mm, dt_s)
        usual = result is not None
        if result is None:
            seen = [
                math.isfinite(x) and math.isfinite(y) and math.isfinite(z)
                for x, y, z in z_mm.tolist()
            ]
            coasted = self._coasted
            returning = [hit and gap for hit, gap in zip(seen, coasted, strict=True)]
            if self.gate is not None:
                gate = self.gate
                prior = self._output_bank().predict(dt_s)
                y = z_mm - prior.position_mm
                nis_pred: list[float] = (y * y / prior.var_mm2).sum(axis=1).tolist()
                # Every prediction within the gate (a NaN fails too): nothing to reject.
                if self._any_over or not _within(nis_pred, gate.nis_gate):
                    rejected = self._gate(nis_pred, gate, frame)
                    # Rejections the geometry (or the fast model) may overrule.
                    reviewable = self.vouch is not None or (
                        self.adaptive is not None and self.adaptive.fast
                    )
                    if gate.reacquire and (any(returning) or (any(rejected) and reviewable)):
                        rejected = self._returns(
                            z_mm, seen, returning, prior.position_mm, nis_pred, rejected
                        )
                    if any(rejected):
                        z_mm = z_mm.copy()
                        z_mm[np.array(rejected)] = np.nan
                elif gate.reacquire and any(returning):
                    self._returns(z_mm, seen, returning, prior.position_mm, nis_pred, rejected)
            if self.adaptive is not None:
                result = self.adaptive.step(z_mm, dt_s)
            else:
                result = self.bank.step(z_mm, dt_s)
            reacquire = self.gate is not None and self.gate.reacquire
            if reacquire and self.adaptive is not None and result.initialised.any():
                result = seed_started(self.adaptive, result)
            used = (result.updated | result.initialised).tolist()
            self._coasted = [
                not hit or (gap and not took)
                for hit, gap, took in zip(seen, coasted, used, strict=True)
            ]
        elif any(self._coasted):
            self._coasted = [False] * n
        if usual or (rejected is self._no_rows and result.updated.all()):
            # Every filter live and updated: TRACKING throughout, nothing coasts.
            status = self._all_tracking
            self._last_used = [frame] * n
        else:
            status = self._status_slow(self._output_bank(), result, rejected, frame)
        if self._trust_now:
            # Re-acquired through the geometry: trusted from this frame on.
            mature = self.geometry.clear_window + 1 if self.geometry is not None else 0
            for row in self._trust_now:
                self._trust_born[row] = frame - mature
            self._trust_now = []
        moving = self.adaptive is not None and self.adaptive.moving
        if self.judge is None:
            return TrackResult(
                position_mm=result.position_mm,
                velocity_mm_s=result.velocity_mm_s,
                std_mm=result.std_mm,
                nis=result.nis,
                status=status,
                moving=moving,
            )
        still_run = self.adaptive.still_run if self.adaptive is not None else 1 << 30
        verdict = self.judge.judge(
            FrameInputs(
                z_mm,
                dt_s,
                result,
                status,
                self._output_bank().initialised,
                moving,
                still_run,
                np.array([frame - born for born in self._trust_born], dtype=np.int64),
                np.array([frame - used for used in self._last_used], dtype=np.int64),
                measured_mm,
            )
        )
        if any(verdict.restart.tolist()):
            self.reset(verdict.restart)
        if self.fusion is not None:
            return self.fusion.result(z_mm, dt_s, result, verdict, moving, self.adaptive, self.bank)
        return TrackResult(
            position_mm=verdict.position_mm,
            velocity_mm_s=verdict.velocity_mm_s,
            std_mm=verdict.std_mm,
            nis=result.nis,
            status=verdict.status,
            occluded=verdict.occluded,
            occlusion_shift_mm=verdict.occlusion_shift_mm,
            pose=verdict.pose,
            geometry_alarm=verdict.geometry_alarm,
            moving=moving,
        )

    def _returns(
        self,
        z_mm: FloatArray,
        seen: list[bool],
        returning: list[bool],
        predicted_mm: FloatArray,
        nis_pred: list[float],
        rejected: list[bool],
    ) -> list[bool]:
        """The gate's verdict reviewed by ``reacquire.review`` (returns restarted,
        vouched ones trusted at once); the rows to reject."""
        assert self.gate is not None
        gate = self.gate
        moving = self.adaptive is not None and self.adaptive.moving
        stale_before = self._frame - 1 - COAST_TRUST_FRAMES
        frame = FrameGate(
            rejected=rejected,
            returning=returning,
            live=self._output_bank().initialised.tolist(),
            missed=[value > gate.nis_gate for value in nis_pred],
            stale=[moving and used < stale_before for used in self._last_used],
            spike_allowed=[run <= gate.max_consecutive for run in self._over_run],
            fast=self.adaptive is not None and self.adaptive.fast,
        )
        verdict = review(
            frame,
            lambda row, against: self._vouched(
                z_mm, seen, row, predicted_mm[row] if against else None
            ),
        )
        self._trust_now.extend(verdict.trusted)
        if any(verdict.restart):
            self.reset(np.array(verdict.restart))
        return verdict.rejected

    def _vouched(
        self,
        z_mm: FloatArray,
        seen: list[bool],
        row: int,
        predicted_mm: FloatArray | None = None,
    ) -> bool | None:
        """``Vouch.judge`` of ``row`` against the other seen fiducials (None: no geometry)."""
        if self.vouch is None:
            return None
        others = np.array([hit and i != row for i, hit in enumerate(seen)])
        return self.vouch.judge(z_mm, row, others, predicted_mm)

    def _usual_step(self, z_mm: FloatArray, dt_s: float) -> StepResult | None:
        """The usual frame's filter step, or None if this frame needs the gate's verdict.

        The usual frame: every fiducial seen, each bank one product, and every
        innovation of the output bank inside the gate with no gate run pending. Its
        innovation is the gate's prediction error (``y = z − H A x`` with the same
        ``S``), so the proposed step answers the gate and is taken as it is.
        """
        gate = self.gate
        if gate is None or self._any_over:
            return None
        if self.adaptive is not None:
            pair = self.adaptive.propose(z_mm, dt_s)
            if pair is None or not _within(pair.output_nis.tolist(), gate.nis_gate):
                return None
            return self.adaptive.take(pair, dt_s)
        proposal = self.bank.propose(z_mm, dt_s)
        if proposal is None or not _within(proposal.result.nis.tolist(), gate.nis_gate):
            return None
        return self.bank.take(proposal)

    def _gate(self, nis_pred: list[float], gate: GateSettings, frame: int) -> list[bool]:
        """The spike gate's verdict per fiducial, and its consecutive-over counters."""
        rejected = gate_rows(nis_pred, gate.nis_gate, self._over_run, gate.max_consecutive)
        # A young filter's prediction cannot be trusted: not gated (its age is that of
        # the previous frame, before this one's bookkeeping).
        young, born = gate.young_frames, self._born
        rejected = [hit and frame - 1 - born[i] >= young for i, hit in enumerate(rejected)]
        level = gate.nis_gate
        self._over_run = [
            run + 1 if level < value < math.inf else 0
            for value, run in zip(nis_pred, self._over_run, strict=True)
        ]
        self._any_over = any(self._over_run)
        return rejected

    def _status_slow(
        self, output: FilterBank, result: StepResult, rejected: list[bool], frame: int
    ) -> NDArray[np.int8]:
        """Status codes when some filter is not simply tracking; updates ages and
        unseen counts."""
        live_rows: list[bool] = output.initialised.tolist()
        updated: list[bool] = result.updated.tolist()
        started: list[bool] = result.initialised.tolist()
        for i in range(self.n):
            if not live_rows[i]:
                self._born[i] = self._trust_born[i] = frame
            if updated[i] or started[i]:  # a filter that starts takes its measurement
                self._last_used[i] = frame
        return status_codes(live_rows, rejected, started, updated)


def _within(nis: list[float], level: float) -> bool:
    """Every NIS at most ``level`` (a NaN is not).

    ``all(value <= level for value in nis)`` without a generator (each of its steps is a
    Python call): the largest is at most ``level`` and the sum is not NaN (which it is
    with any NaN, and with ``inf`` and ``-inf`` together, when the largest is over).
    """
    return max(nis, default=0.0) <= level and not math.isnan(sum(nis))
