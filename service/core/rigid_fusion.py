"""The published position of an array with known geometry: its filtered rigid pose.

``RigidFusion`` runs two ``pose_filter.PoseFilter`` models of the array's pose, fed by
the raw measurements of the fiducials it is given (``fusion_step``: every seen one not
judged covered), and places every fiducial where the pose puts it. Each fiducial's own
filter (``kalman.FilterBank``) keeps running and is published beside it; the spike
gate, the occlusion tests and the motion switch keep working on those.

* **Still**: the still bank's model (the paper's ``Q = q·I`` per fiducial) made rigid,
  ``RigidNoise(noise)``: the per-fiducial noise and ``P0``, independent from fiducial to
  fiducial, restricted to the six rigid motions. On the paper's data this is the
  projection of the paper's filters onto the geometry, as it must be (for one linear
  model shared by every coordinate, fitting then filtering is filtering then fitting),
  with the measurements weighted by ``R⁻¹``.
* **Moving**: a hand's motion, ``RigidNoise.common``: the centroid moves as each
  fiducial would (white jerk ``q_j``) and rotation carries ``rotation_share`` of it.
  Four fiducials measure it twice over, so it follows with less lag than any one
  fiducial's filter can afford; and the lag it has is estimated, not averaged away by a
  fit, which cannot remove what every fiducial shares.
* **Which one.** A Markov chain over the two (a still array starts moving with
  probability ``to_moving`` per frame, a moving one stops with ``to_still``), its
  probabilities updated by each model's likelihood of the frame's innovation
  (``PoseStep.log_likelihood``); the output is their mixture. Unlike an interacting
  multiple model, the states are not mixed: the still model's covariance is tiny after
  seconds of stillness, and mixing in even 10⁻⁴ of the moving model's on every frame
  spreads its velocity and acceleration uncertainty into the still one (the first
  engineer's measurement, not re-run: the paper's cells 1.4–3× worse). Instead, while
  the still model's probability is below ``copy_below`` it waits as a copy of the
  moving one: it is not stepped, its
  likelihood is the moving model's innovation under the variance a step of its own
  would have, and when its probability rises (the array stops) it starts where the
  moving one is.
* **Where the per-fiducial switch knows better.** The likelihoods are taken against the
  configured ``R``; when that overstates the tracker's noise, a slow drift the still
  model lags is invisible to them, and only the innovations' whiteness sees it
  (``adaptive``). While the motion-adaptive filter says "moving" and has not yet seen the
  array slow down, the fusion holds the moving model (``hold_moving``). Past the moving
  model (the fast bank is the output) the tracker publishes the own filters.

Units: mm, s; probabilities per frame.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from .noise import ProcessNoise, WhiteJerkNoise
from .pose_filter import PoseFilter, PoseStep, placed
from .pose_geometry import PoseGeometry, RigidNoise
from .settings import FusionSettings, ModelSettings
from .small_rotations import mat_mul, mat_t_mul, mat_t_vec, rotation_of, rotation_vector

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: Frames the pose may be predicted without three fiducials before it is dropped (and
#: started again from the next frame with three): 0.1 s at 200 fps.
LOST_FRAMES = 20

#: A model whose probability is below this is left out of the output: its share of a
#: position is then below 10⁻³ of the two models' difference (tenths of a µm).
NEGLIGIBLE = 1e-3

#: What a waiting model reports on a frame without enough fiducials.
_NO_STEP = PoseStep(0.0, math.nan, False)


@dataclass(frozen=True)
class PoseModels:
    """The two pose models and the chain between them.

    Attributes:
        still: the still model (``RigidNoise(still_noise)``: the paper's, made rigid).
        moving: the moving model (``RigidNoise.common``).
        still_p0_diag: the per-fiducial ``P0`` the still model's is built from, (3,).
        moving_p0_diag: the same for the moving model, (3,).
        chain: the chain's probabilities and the still model's waiting thresholds
            (``settings.FusionSettings``; its noise fields are read into ``moving``).
    """

    still: RigidNoise
    moving: RigidNoise
    still_p0_diag: tuple[float, float, float] = ModelSettings.p0_diag
    moving_p0_diag: tuple[float, float, float] = ModelSettings.moving_p0_diag
    chain: FusionSettings = field(default_factory=FusionSettings)

    @staticmethod
    def of(
        still_noise: ProcessNoise,
        n: int,
        settings: FusionSettings,
        still_p0_diag: tuple[float, float, float] = ModelSettings.p0_diag,
        moving_p0_diag: tuple[float, float, float] = ModelSettings.moving_p0_diag,
    ) -> PoseModels:
        """The models for an array of ``n`` fiducials whose still bank runs
        ``still_noise``: that model made rigid, and ``settings``' moving one."""
        moving = RigidNoise.common(
            WhiteJerkNoise(settings.moving_q_jerk_mm2_s5), n, settings.rotation_share
        )
        return PoseModels(RigidNoise(still_noise), moving, still_p0_diag, moving_p0_diag, settings)


class FilterState(NamedTuple):
    """Per-fiducial filters' estimates a pose model may start from.

    Attributes:
        x: states, fiducial × axis × ``[p, v, a]``, (N, 3, 3) mm, mm/s, mm/s².
        p_axes: their covariances per axis, (N, 3, 3, 3).
        live: which rows hold a filter a model may start from, (N,): a filter that has
            just restarted sits at one measurement with ``P0``, and is left out.
    """

    x: FloatArray
    p_axes: FloatArray
    live: BoolArray


#: The per-fiducial filters model ``j`` (0: still, 1: moving) may start from, after
#: this frame's step; None if there are none.
Sources = Callable[[int], FilterState | None]


class Fused(NamedTuple):
    """One frame of the fused pose, for every fiducial of the array.

    Attributes:
        position_mm: where the pose places each fiducial, (N, 3) mm.
        velocity_mm_s: its velocity, (N, 3) mm/s.
        std_mm: 1-σ of that placement per tracker axis, (N, 3) mm.
        rotation: the pose's rotation (array frame to tracker frame), (3, 3).
        translation_mm: ``p = rotation · g + translation`` for the geometry ``g``, (3,).
        moving: the probability that the array is moving (the moving model's weight).
        rows: fiducials whose measurements updated the pose on this frame, (N,).
    """

    position_mm: FloatArray
    velocity_mm_s: FloatArray
    std_mm: FloatArray
    rotation: FloatArray
    translation_mm: FloatArray
    moving: float
    rows: BoolArray


class RigidFusion:
    """The fused pose of one array (see the module doc).

    Args:
        geometry_mm: the fiducials in the array's frame, rows in the tracker's order,
            (N, 3) mm.
        models: the models and the chain.
        r_mm2: measurement variance per tracker axis, (3,) mm².
    """

    def __init__(
        self,
        geometry_mm: FloatArray,
        models: PoseModels,
        r_mm2: FloatArray | tuple[float, float, float],
    ) -> None:
        self.settings = settings = models.chain
        self.geometry = PoseGeometry(geometry_mm, r_mm2)
        self.still = PoseFilter(self.geometry, models.still, models.still_p0_diag)
        self.moving_model = PoseFilter(self.geometry, models.moving, models.moving_p0_diag)
        self.n = self.geometry.n
        self._models = (self.still, self.moving_model)
        #: Probabilities of (still, moving).
        self.mu = (1.0, 0.0)
        # Whether each model is stepped; one that is not waits as a copy of the other.
        self._awake = [True, True]
        self._unseen = 0
        s = settings
        self._stay_still, self._stay_moving = 1.0 - s.to_moving, 1.0 - s.to_still

    @property
    def started(self) -> bool:
        """Whether a pose is being tracked."""
        return self.still.started

    def stop(self) -> None:
        """Forget the pose: it starts again from the next frame with three fiducials."""
        self.still.stop()
        self.moving_model.stop()

    def step(
        self,
        z_mm: FloatArray,
        rows: BoolArray,
        dt_s: float,
        hold_moving: bool = False,
        sources: Sources | None = None,
    ) -> Fused | None:
        """One frame: the measurements ``z_mm`` (N, 3) mm of the ``rows`` (N,) that
        measure the pose, finite there; ``hold_moving``: the array is known to be
        moving; ``sources``: where the models start from (None: from the measurements).
        None while no pose is tracked."""
        s = self.settings
        if not self.started:
            if not self._start(z_mm, rows, sources):
                return None
            self.mu = (s.floor, 1.0 - s.floor) if hold_moving else (1.0 - s.floor, s.floor)
            self._awake = [not hold_moving, True]
            self._unseen = 0
            return self._output(rows)
        if hold_moving:
            self.mu = (s.floor, 1.0 - s.floor)
        mu_still, mu_moving = self.mu
        # The chain's prediction: c_j = Σ_i p_ij μ_i
        c_still = self._stay_still * mu_still + s.to_still * mu_moving
        c_moving = s.to_moving * mu_still + self._stay_moving * mu_moving
        still, moving = self._step_models(z_mm, rows, dt_s)
        if still.updated:
            self._unseen = 0
            # Bayes: the chain's prediction times each model's likelihood.
            top = max(still.log_likelihood, moving.log_likelihood)
            c_still *= math.exp(still.log_likelihood - top)
            c_moving *= math.exp(moving.log_likelihood - top)
        else:
            self._unseen += 1
            if self._unseen > LOST_FRAMES:
                self.stop()
                return None
        total = c_still + c_moving
        mu_still = max(c_still / total, s.floor)
        mu_moving = max(c_moving / total, s.floor)
        total = mu_still + mu_moving
        self.mu = (mu_still / total, mu_moving / total)
        if hold_moving:
            self.mu = (s.floor, 1.0 - s.floor)
        self._wake_or_wait()
        return self._output(rows)

    # -- the models ----------------------------------------------------------------------

    def _start(self, z_mm: FloatArray, rows: BoolArray, sources: Sources | None) -> bool:
        """Start both models: from their filters' estimates of the ``rows`` they may
        start from (``FilterState.live``) where those are three at least, else at the
        fit of the measurements; False if not started. (A pose started from three of
        four, a thin triangle say, places the fourth as far off as the geometry
        magnifies their errors, ~0.5 mm on the paper's array, until its measurements
        have corrected it: ``fusion_step`` publishes it after ``WARM_UP_FRAMES``.)"""
        if not self.geometry.measures(rows.tolist()):
            return False
        for j, model in enumerate(self._models):
            state = sources(j) if sources is not None else None
            from_filters = rows & state.live if state is not None else rows[:0]
            if state is not None and self.geometry.measures(from_filters.tolist()):
                started = model.start_from(state.x, state.p_axes, from_filters)
            else:
                started = model.start(z_mm, rows)
            if not started:
                self.stop()
                return False
        return True

    def _step_models(
        self, z_mm: FloatArray, rows: BoolArray, dt_s: float
    ) -> tuple[PoseStep, PoseStep]:
        """Predict the awake models and update them with the frame's weighted fit (three
        rows at least: fewer cannot place a rigid body, and the models coast).

        A waiting model is not stepped: it is a copy of the other, whose innovation it
        would share, under the innovation variance a step of its own from the other's
        covariance would have; that is its likelihood.
        """
        models, awake = self._models, self._awake
        for model, on in zip(models, awake, strict=True):
            if on:
                model.predict(dt_s)
        used: list[bool] = rows.tolist()
        if not self.geometry.measures(used):  # fewer than three, or on one line
            coasting = [
                model.coast() if on else _NO_STEP for model, on in zip(models, awake, strict=True)
            ]
            return coasting[0], coasting[1]
        lead_j = 0 if awake[0] else 1
        lead, other = models[lead_j], models[1 - lead_j]
        geometry = self.geometry
        geometry.prepare(used, lead.rotation)
        m = geometry.increment(z_mm.tolist(), used, lead.rotation, lead.centre)
        nu = lead.innovation(m)
        lead_step = lead.update(nu)
        if awake[1 - lead_j]:
            other_step = other.update(other.innovation(self._seen_from(m, lead, other)))
        else:
            s_other, log_det = other.one_step_variance(lead, dt_s)
            nis = sum(n * n / v for n, v in zip(nu, s_other, strict=True))
            other_step = PoseStep(-0.5 * (nis + log_det), nis, True)
        return (lead_step, other_step) if lead_j == 0 else (other_step, lead_step)

    def _seen_from(self, m: list[float], lead: PoseFilter, other: PoseFilter) -> list[float]:
        """The increment ``m`` taken from ``lead``'s prediction, as from ``other``'s: the
        two predictions differ by a lag, so this is exact for the centre and first-order
        for the turn (~10⁻³ rad, so ~10⁻⁶ rad off)."""
        cl, co = lead.centre, other.centre
        turn = mat_t_vec(
            self.geometry.axes_rows, rotation_vector(mat_t_mul(other.rotation, lead.rotation))
        )
        return [
            m[0] + cl[0] - co[0], m[1] + cl[1] - co[1], m[2] + cl[2] - co[2],
            m[3] + turn[0], m[4] + turn[1], m[5] + turn[2],
        ]  # fmt: skip

    def _wake_or_wait(self) -> None:
        """The still model waits, as a copy of the moving one, while its probability is
        below ``copy_below``, and starts from the moving one's estimate when it rises
        above ``wake_above`` (the array stops).

        Only the still model waits. A moving model that waited through stillness, and
        started from the moving filters whenever noise lifted its probability past 1 %
        (tens of times a minute), cost more than it saved and followed the onsets of
        reaches later (the first engineer's measurement, with the first moving model, not
        re-run: hand-held 0.098 against 0.096 mm RMS).
        """
        s = self.settings
        if self._awake[0]:
            if self.mu[0] < s.copy_below:
                self._awake[0] = False
        elif self.mu[0] >= s.wake_above:
            self.still.copy_from(self.moving_model)
            self._awake[0] = True

    # -- the output ----------------------------------------------------------------------

    def _output(self, rows: BoolArray) -> Fused:
        """The models' mixture by their probabilities: one pose, and every fiducial where
        it places it.

        The pose is mixed on the group, not fiducial by fiducial: the centroid and the
        rotation's vector from the still model's to the moving model's, each weighted by
        the moving model's probability (and so are the rates); the published positions
        are exactly the placements of the published pose. A model whose weight is below
        ``NEGLIGIBLE``, or which waits, is left out.
        """
        mu_still, mu_moving = self.mu
        still, moving = self.still, self.moving_model
        if not self._awake[0] or mu_still < NEGLIGIBLE:
            return self._alone(moving, rows)
        if not self._awake[1] or mu_moving < NEGLIGIBLE:
            return self._alone(still, rows)
        turn = rotation_vector(mat_t_mul(still.rotation, moving.rotation))  # body frame
        rotation = mat_mul(still.rotation, rotation_of([mu_moving * value for value in turn]))
        cs, cm = still.centre, moving.centre
        centre = [mu_still * a + mu_moving * b for a, b in zip(cs, cm, strict=True)]
        position = placed(rotation, centre, self.geometry.g_rows)
        # The mixture's spread: Σ μ_j (σ_j² + (p_j − p̄)²) per axis
        var = [
            [
                mu_still * (va + (pa - p) ** 2) + mu_moving * (vb + (pb - p) ** 2)
                for p, pa, pb, va, vb in zip(row, a, b, var_a, var_b, strict=True)
            ]
            for row, a, b, var_a, var_b in zip(
                position, still.positions(), moving.positions(), still.variances(),
                moving.variances(), strict=True,
            )
        ]  # fmt: skip
        velocity = mu_still * np.array(still.velocities()) + mu_moving * np.array(
            moving.velocities()
        )
        r = np.array(rotation)
        translation = np.array(centre) - r @ self.geometry.centre_mm
        return Fused(np.array(position), velocity, np.sqrt(var), r, translation, mu_moving, rows)

    def _alone(self, model: PoseFilter, rows: BoolArray) -> Fused:
        """One model's output."""
        position, velocity, var = np.array(model.placement())
        return Fused(
            position,
            velocity,
            np.sqrt(var),
            np.array(model.rotation),
            np.array(model.translation()),
            self.mu[1],
            rows,
        )


def published(
    fused: Fused, own: tuple[FloatArray, FloatArray, FloatArray], keep_own: BoolArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Position, velocity and 1-σ to publish, each (N, 3): the fused pose's for every
    fiducial but those of ``keep_own`` (N,), which keep ``own`` (the same three, as the
    array judge gave them: a covered fiducial's own estimate, say)."""
    if not keep_own.any():
        return fused.position_mm, fused.velocity_mm_s, fused.std_mm
    keep = keep_own[:, None]
    position, velocity, std = own
    return (
        np.where(keep, position, fused.position_mm),
        np.where(keep, velocity, fused.velocity_mm_s),
        np.where(keep, std, fused.std_mm),
    )
