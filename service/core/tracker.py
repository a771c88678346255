"""One array's numeric tracking step: gating, filtering, occlusion, pose, reconstruction.

``ArrayTracker.step`` takes one frame of measured positions and returns, per fiducial,
what the service publishes: position, velocity, 1-σ, NIS and a status, plus the array's
judgements (which fiducial is covered, its pose, whether the fit is out of limits). It
holds no notion of seq, keys, clocks or alerts; the pipeline (``service/pipeline.py``)
edge-detects those judgements into alerts and calls ``reset`` when it declares a
fiducial lost. The order of one step:

1. predict every filter and gate single-frame spikes (``occlusion.gate_rows``);
2. step the filter (one bank, or the still/moving pair of ``adaptive``);
3. with geometry, ``array_judge.ArrayJudge``: the occlusion tests name a shifted
   fiducial, the pose is fitted to the trusted filtered positions and the others are
   reconstructed from it.

See ``docs/robustness.md`` for the statistics, thresholds and measured behaviour.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .adaptive import MotionAdaptiveFilter, Predictor, SwitchSettings
from .array_judge import ArrayJudge, FrameInputs, GeometrySettings, PoseEstimate
from .kalman import FilterBank
from .noise import ProcessNoise
from .occlusion import gate_rows
from .status import COASTING, INIT, LOST, REJECTED, TRACKING, FiducialStatus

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
        self._prior = Predictor()
        # Per-fiducial counters as plain lists: at N = 4, list arithmetic costs less than
        # the numpy calls it replaces, and they are read back one row at a time.
        self._over_run = [0] * n
        # Frames since each filter (re)started. A young filter (v = 0 after a restart)
        # lags a moving array: it is not gated, and with geometry it is reconstructed
        # rather than trusted until it has run ``clear_window`` frames.
        self._age = [0] * n
        # Consecutive frames without a measurement used: a coasting filter drifts, so
        # after ``COAST_TRUST_FRAMES`` it leaves the pose fit and is reconstructed.
        self._unseen = [0] * n
        self.geometry = geometry
        self.judge = ArrayJudge(n, geometry, self.r_mm2) if geometry is not None else None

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
            self._age[row] = 0
        if self.judge is not None:
            self.judge.drop(rows)

    def step(self, z_mm: FloatArray, dt_s: float) -> TrackResult:
        """Track one frame: ``z_mm`` (N, 3) mm with NaN rows for unseen fiducials."""
        measured_mm = z_mm
        n = self.n
        rejected = [False] * n
        if self.gate is not None:
            gate = self.gate
            prior = self._prior(self._output_bank(), dt_s)
            y = z_mm - prior.position_mm
            nis_pred: list[float] = (y * y / prior.var_mm2).sum(axis=1).tolist()
            rejected = gate_rows(nis_pred, gate.nis_gate, self._over_run, gate.max_consecutive)
            young, age = gate.young_frames, self._age
            rejected = [hit and age[i] >= young for i, hit in enumerate(rejected)]
            level = gate.nis_gate
            self._over_run = [
                run + 1 if level < value < math.inf else 0
                for value, run in zip(nis_pred, self._over_run, strict=True)
            ]
            if any(rejected):
                z_mm = z_mm.copy()
                z_mm[np.array(rejected)] = np.nan
        if self.adaptive is not None:
            result = self.adaptive.step(z_mm, dt_s)
            live = self.adaptive.output_bank.initialised
        else:
            result = self.bank.step(z_mm, dt_s)
            live = self.bank.initialised
        live_rows: list[bool] = live.tolist()
        updated: list[bool] = result.updated.tolist()
        started: list[bool] = result.initialised.tolist()
        # The precedence of the codes: lost, then rejected, then init, then updated.
        status = np.array(
            [
                LOST
                if not live_rows[i]
                else REJECTED
                if rejected[i]
                else INIT
                if started[i]
                else TRACKING
                if updated[i]
                else COASTING
                for i in range(n)
            ],
            dtype=np.int8,
        )
        moving = self.adaptive is not None and self.adaptive.moving
        self._age = [a + 1 if alive else 0 for a, alive in zip(self._age, live_rows, strict=True)]
        self._unseen = [0 if used else u + 1 for u, used in zip(self._unseen, updated, strict=True)]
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
                live,
                moving,
                still_run,
                np.array(self._age, dtype=np.int64),
                np.array(self._unseen, dtype=np.int64),
                measured_mm,
            )
        )
        if verdict.restart.any():
            self.reset(verdict.restart)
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

    # -- geometry: occlusion, pose, reconstruction ----------------------------------------
