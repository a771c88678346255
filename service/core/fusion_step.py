"""The tracker's rigid fusion: one frame's fused pose published beside the own filters.

``ArrayFusion`` sits after the array judge (``tracker.ArrayTracker.step``): it feeds
``rigid_fusion.RigidFusion`` the frame's gated measurements of every seen fiducial the
judge does not hold covered (one back from a gap measures the pose well, though its own
filter is young and the judge does not trust it yet), and returns the frame's
``TrackResult`` with ``position_mm`` (and velocity, 1-σ) the fused pose's placements
and the judge's own estimates in ``own_position_mm`` and ``own_std_mm``. Except:

* for ``FusionSettings.warm_up_frames`` after the pose (re)started, every fiducial
  keeps its own estimate;
* a covered (occluded) fiducial keeps its own estimate: the judge's, anchored or
  rebuilt, which the occlusion tests and their alerts are about;
* while the motion-adaptive filter's fast bank is the output (past the pose's moving
  model: a flick, a fall), every fiducial keeps its own estimate (the fast filters),
  and the pose starts again from the filters afterwards;
* on a frame where a fused placement is farther from the own estimate of a fiducial
  that measured it than ``FusionSettings.consistency_level`` (in the own estimate's σ), and
  the fused placements are farther from the measurements than the own estimates, the
  pose lags what the own filters follow (motion past its moving model, a return from
  dropouts it coasted through): the frame publishes the own estimates and the pose
  starts again from the filters on the next. (At a reach's onset it is the still
  filters that lag, and the fused pose stays.)

Units: mm, mm/s, s.
"""

from __future__ import annotations

from typing import cast

import numpy as np
from numpy.typing import NDArray

from .adaptive import MotionAdaptiveFilter
from .array_judge import Judgement
from .groups import UNINITIALISED
from .kalman import FilterBank, StepResult
from .rigid_fusion import FilterState, PoseModels, RigidFusion, published
from .track_result import TrackResult

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


class ArrayFusion:
    """The fused pose of one tracker's array (see the module doc).

    Args:
        geometry_mm: the fiducials in the array's frame, rows in the tracker's order,
            (N, 3) mm.
        models: the pose models and their chain.
        r_mm2: measurement variance per tracker axis, (3,) mm².
    """

    def __init__(self, geometry_mm: FloatArray, models: PoseModels, r_mm2: FloatArray) -> None:
        self.fusion = RigidFusion(geometry_mm, models, r_mm2)
        self._level = models.chain.consistency_level
        self._warm_up = models.chain.warm_up_frames
        # Frames since the pose (re)started.
        self._age = 0

    def result(
        self,
        z_mm: FloatArray,
        dt_s: float,
        step: StepResult,
        verdict: Judgement,
        moving: bool,
        adaptive: MotionAdaptiveFilter | None,
        bank: FilterBank,
    ) -> TrackResult:
        """The frame's result: ``z_mm`` (N, 3) mm are the measurements after the spike
        gate (NaN where unseen or rejected), ``step`` the filters' step, ``verdict`` the
        judge's; ``adaptive`` the motion-adaptive filter or None (then ``bank`` is the
        only bank)."""
        seen = cast(BoolArray, np.isfinite(z_mm).all(axis=1))
        # The pose is measured by every seen fiducial not judged covered: a fiducial
        # back from a gap measures it well though its own filter is still young.
        rows = seen & ~verdict.occluded
        # The pose models start where the still and moving filters are.
        banks = (adaptive.still, adaptive.moving_bank) if adaptive else (bank, bank)
        was_started = self.fusion.started
        fused = self.fusion.step(
            z_mm,
            rows,
            dt_s,
            adaptive is not None and adaptive.waiting_still,
            lambda j: filter_state(banks[j], verdict.trusted),
        )
        position, velocity, std = verdict.position_mm, verdict.velocity_mm_s, verdict.std_mm
        self._age = self._age + 1 if was_started else 0
        fast = adaptive is not None and adaptive.fast
        use = fused is not None and self._age >= self._warm_up and not fast
        lags = use and self._lags(fused.position_mm, verdict, z_mm, rows)  # type: ignore[union-attr]
        if fused is not None and (fast or lags):
            self.fusion.stop()  # it starts again from the filters
            use = False
        if fused is not None and use:
            position, velocity, std = published(fused, (position, velocity, std), verdict.occluded)
        return TrackResult(
            position_mm=position,
            velocity_mm_s=velocity,
            std_mm=std,
            nis=step.nis,
            status=verdict.status,
            occluded=verdict.occluded,
            occlusion_shift_mm=verdict.occlusion_shift_mm,
            pose=verdict.pose,
            geometry_alarm=verdict.geometry_alarm,
            moving=moving,
            own_position_mm=verdict.position_mm,
            own_std_mm=verdict.std_mm,
            fused=use,
            moving_probability=fused.moving if fused is not None else float("nan"),
        )

    def _lags(
        self, fused_mm: FloatArray, verdict: Judgement, z_mm: FloatArray, rows: BoolArray
    ) -> bool:
        """Whether the fused pose lags what the own filters follow on this frame: some
        fused placement of a fiducial of ``rows`` (N,: seen, not covered) is beyond the
        consistency level of its own estimate (``verdict``'s, in that estimate's
        variance), and the fused placements are farther from the measurements ``z_mm``
        (N, 3) than the own estimates are (at a reach's onset the still filters lag,
        not the pose)."""
        own = verdict.position_mm[rows]
        fused = fused_mm[rows]
        d = fused - own
        if not bool(((d * d / verdict.std_mm[rows] ** 2).sum(axis=1) > self._level).any()):
            return False
        z = z_mm[rows]
        return float(((z - fused) ** 2).sum()) > float(((z - own) ** 2).sum())


def filter_state(bank: FilterBank, trusted: BoolArray) -> FilterState:
    """``bank``'s estimates and per-row covariances, for a pose model to start from: of
    the ``trusted`` rows (N,: the judge's, whose filters have run long enough)."""
    group = bank.groups.group
    live = (group != UNINITIALISED) & trusted
    pg = bank.groups.pg
    p_axes = pg[np.where(live, group, 0)] if pg.shape[0] else np.zeros((bank.n, 3, 3, 3))
    return FilterState(bank.x.copy(), p_axes, live)
