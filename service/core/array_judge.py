"""The array-level judgement: which fiducial is covered, the pose, the reconstruction.

``ArrayJudge.judge`` runs after the filters on every frame of an array with known
geometry. It coordinates two parts that share the array's rigid fitter:

* the ``OcclusionDetector`` (``detector.py``): a candidate for a covered fiducial from
  the windowed deletion and step tests, the latch, and the latched fiducial's clearing;
* the ``Reconstructor`` (``reconstruct.py``): which fiducials are trusted, the pose
  fitted to them, the covered fiducial's own estimates, and every untrusted one rebuilt
  from the pose; the ``geometry`` alarm on the pose's FRE.

The order within a frame matters: the candidate is looked for before trust is decided
(a newly latched fiducial leaves the fit at once), the covered estimates before the
clearing test (an anchored estimate is what it clears against). See
``docs/robustness.md`` for the statistics, thresholds and measured behaviour.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from .detector import OcclusionDetector
from .geometry import RigidFitter
from .reconstruct import PoseEstimate, Reconstructor
from .settings import GeometrySettings
from .steps import StepResult

__all__ = ["ArrayJudge", "FrameInputs", "Judgement"]

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]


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
    shifted point and must be restarted by the tracker. ``trusted`` marks the fiducials
    the pose is fitted to (read-only): the filters the rigid fusion may start from.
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
    trusted: BoolArray


class ArrayJudge:
    """Occlusion tests, pose and reconstruction of one array with known geometry.

    Args:
        n: fiducials, in the tracker's row order.
        settings: the geometry and the tests' settings.
        r_mm2: measurement variance per axis, mm², (3,).
        anchor_speed_mm_s: the speed below which a covered fiducial may be anchored to
            its pre-cover position (``Reconstructor``), mm/s.
    """

    def __init__(
        self, n: int, settings: GeometrySettings, r_mm2: FloatArray, anchor_speed_mm_s: float
    ) -> None:
        if settings.geometry_mm.shape != (n, 3):
            raise ValueError(f"geometry_mm must have shape ({n}, 3)")
        fitter = RigidFitter(settings.geometry_mm)
        self.detector = OcclusionDetector(n, settings, r_mm2, fitter)
        self.reconstructor = Reconstructor(n, settings, r_mm2, fitter, anchor_speed_mm_s)

    def drop(self, rows: BoolArray) -> None:
        """Forget ``rows`` (their filters were reset)."""
        self.detector.drop(rows)

    def judge(self, frame: FrameInputs) -> Judgement:
        """Run the occlusion tests, fit the pose and reconstruct, for one frame."""
        detector, rebuilder = self.detector, self.reconstructor
        # The masks as plain bools: N = 4 rows cost less than the numpy calls would.
        z_rows: list[list[float]] = frame.z_mm.tolist()
        live: list[bool] = frame.live.tolist()
        seen = [
            alive and math.isfinite(x) and math.isfinite(y) and math.isfinite(z)
            for (x, y, z), alive in zip(z_rows, live, strict=True)
        ]
        detector.push(frame.z_mm, z_rows, frame.result, all(seen))
        levels = detector.deletion_levels()
        newly_latched = detector.look(frame, levels)
        latched: list[bool] = detector.latch.latched.tolist()
        latched_rows = [row for row, hit in enumerate(latched) if hit]
        trusted_rows, trusted = rebuilder.trust(frame, live, latched)
        fit = rebuilder.fitter.fit(frame.result.position_mm, trusted)
        anchored, covered = rebuilder.covered(
            frame, fit, trusted, latched_rows, newly_latched, detector.clear_window
        )
        # Nothing latched (the usual frame): nothing occluded, no shift, no restart.
        occluded, shift, restart = (
            detector.clearing(frame, fit, seen, levels, latched_rows, anchored)
            if latched_rows
            else detector.nothing
        )
        position, velocity, std, status, pose = rebuilder.rebuild(
            frame, fit, trusted_rows, trusted, seen, covered
        )
        return Judgement(
            position, velocity, std, status, occluded, shift, pose,
            rebuilder.geometry_alarm(fit), restart, trusted,
        )  # fmt: skip
