"""Every setting of the core and its default, in one place.

The service's configuration (``service/config.py``: ``filter:`` of the YAML and its
``adaptive``, ``gate`` and ``occlusion`` sections) takes its defaults from these
dataclasses, not the other way round: the core is the lower layer (it imports no
configuration library), and tests and benchmarks build its classes without a
configuration, so the core's own defaults must be the real ones. ``deploy/or.yaml``
writes them out (``tests/unit/test_deploy_configs.py`` checks they agree).

Units are in the names or the docstrings: mm, mm/s, s; levels are χ²-like statistics
(dimensionless); windows and counts are frames.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class ModelSettings:
    """The filter models and what their filters start with (``filter:`` and
    ``filter.adaptive:`` of the configuration).

    Attributes:
        q: the paper's ``Q = q·I`` (``PaperNoise``): our reading of the paper is 1e-6
            (``docs/method.md``).
        q_jerk_mm2_s5: the white-jerk model's spectral density (``WhiteJerkNoise``).
        r_mm2: measurement variance per axis, mm²: the paper's 0.15, 0.15, 0.21 mm read as
            standard deviations.
        p0_diag: initial covariance diagonal of ``[p, v, a]`` per axis, mm², (mm/s)²,
            (mm/s²)²: the paper's identity.
        moving_q_jerk_mm2_s5: the motion-adaptive filter's moving model.
        moving_p0_diag: its moving and fast banks' initial covariance diagonal: a filter
            restarted on a moving array may be moving at metres per second, so a narrow
            ``P0`` would make it trust ``v = 0`` and lag.
        fast_q_jerk_mm2_s5: its fast model, past the moving one; None for none.
    """

    q: float = 1e-6
    q_jerk_mm2_s5: float = 1e4
    r_mm2: tuple[float, float, float] = (0.0225, 0.0225, 0.0441)
    p0_diag: tuple[float, float, float] = (1.0, 1.0, 1.0)
    moving_q_jerk_mm2_s5: float = 1e5
    moving_p0_diag: tuple[float, float, float] = (1.0, 1e4, 1e6)
    fast_q_jerk_mm2_s5: float | None = 1e8


@dataclass(frozen=True)
class SwitchSettings:
    """Thresholds of the still/moving switch.

    Attributes:
        enter_nis: the still bank's smoothed trimmed-mean NIS above which the array is
            moving (about 2.3 on average when still; a common lag of ~0.3 mm gives ~6).
        smoothing: EWMA weight of the newest frame in that statistic, (0, 1].
        still_speed_mm_s: the moving bank's median fiducial speed below which the
            array may be still again, mm/s; also the speed of every trusted fiducial
            below which a covered one may be anchored to its pre-cover position.
        still_frames: frames the speed must stay below that before the still bank restarts.
        settle_frames: frames the restarted still bank runs before it is used.
        lag_level: the still bank's innovation whiteness (median lag-one
            autocorrelation ρ over fiducials) above which it lags: moving.
        lag_smoothing: EWMA weight of the newest frame in ρ, (0, 1].
        fast_enter_nis: the moving bank's smoothed trimmed NIS above which the fast
            bank is the output (with a fast bank).
        fast_exit_nis: ... and below which the moving bank is the output again.
        fast_warmup_frames: frames the fast bank runs after a start before it may be
            the output.
        coast_velocity_s: time constant of a coasting fiducial's velocity decay in the
            moving and fast banks, s (``inf``: none).
        coast_accel_s: the same for its acceleration, s.
    """

    enter_nis: float = 6.0
    smoothing: float = 0.3
    still_speed_mm_s: float = 5.0
    still_frames: int = 20
    settle_frames: int = 60
    lag_level: float = 0.4
    lag_smoothing: float = 0.1
    fast_enter_nis: float = 12.0
    fast_exit_nis: float = 4.0
    fast_warmup_frames: int = 1
    coast_velocity_s: float = 0.5
    coast_accel_s: float = 0.05


@dataclass(frozen=True)
class GateSettings:
    """The spike gate: reject a measurement whose predicted NIS exceeds ``nis_gate``.

    Attributes:
        nis_gate: χ² (3 dof) level; 30 is exceeded by chance about once in 10⁶ tests.
        max_consecutive: frames in a row one fiducial may be rejected (a step outlasts it).
        young_frames: a filter that (re)started fewer frames ago is not gated: its
            prediction cannot be trusted yet.
        reacquire: review the gate where the geometry or a gap has a say
            (``reacquire.review``) and start restarted filters with the others' motion;
            False: every fiducial is judged by its own prediction alone.
    """

    nis_gate: float = 30.0
    max_consecutive: int = 2
    young_frames: int = 20
    reacquire: bool = True


@dataclass(frozen=True)
class LatchSettings:
    """Hysteresis of the ``occluded`` decision (levels are χ²-like, dimensionless).

    ``step_confirm_frames`` replaces ``confirm_frames`` for a candidate named by the
    step test alone: a reach that begins with one fiducial's motion (the one farthest
    from the axis the array starts to turn about) looks like that fiducial's step for a
    few frames, up to 6 in 30 minutes of hand-held data, and never longer.
    """

    on_level: float = 30.0
    off_level: float = 12.0
    confirm_frames: int = 3
    clear_frames: int = 5
    step_confirm_frames: int = 8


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


@dataclass(frozen=True)
class FusionSettings:
    """The rigid fusion (``rigid_fusion.py``): the array's pose filtered from its trusted
    fiducials' measurements and published as their positions (with geometry).

    The still pose model is the still bank's (``ModelSettings.q``) made rigid; the
    moving one is white jerk on the array's centroid with ``rotation_share`` of it on
    its rotation. The chain between them: probabilities per frame.

    Attributes:
        enabled: publish the fused pose where the occlusion tests run (with geometry).
        moving_q_jerk_mm2_s5: the moving pose model's spectral density, mm²/s⁵.
        rotation_share: the moving model's rotation noise in units of its centroid's
            (projected per fiducial), dimensionless.
        to_moving: probability per frame that a still array starts moving.
        to_still: probability per frame that a moving array stops.
        copy_below: while its probability is below this the still model waits as a
            copy of the moving one ...
        wake_above: ... until its probability rises above this (a hysteresis: a start
            costs more than a step).
        floor: no model's probability falls below this (so that either can return).
        consistency_level: a fused placement farther from its fiducial's own estimate
            than this (``Σ_axes d²/σ_own²``, χ²-like, 3 dof) on a fiducial that measured
            the pose means the pose lags what the own filters follow (motion past its
            moving model, a return from a gap): the frame publishes the own estimates
            and the pose starts again from the filters.
        warm_up_frames: frames a (re)started pose is updated before it is published
            (started from three filters of four it places the fourth as far off as the
            geometry magnifies their errors until the fourth's measurements correct it).
    """

    enabled: bool = True
    moving_q_jerk_mm2_s5: float = 1.5e5
    rotation_share: float = 0.1
    to_moving: float = 1e-4
    to_still: float = 1e-2
    copy_below: float = 1e-3
    wake_above: float = 1e-2
    floor: float = 1e-9
    consistency_level: float = 12.0
    warm_up_frames: int = 10
