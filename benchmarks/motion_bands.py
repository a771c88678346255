"""Speed bands, gaps and false alarms of fast and drifting streams: the measurements behind
issue 14, shared by ``robustness.py`` and ``motion_alternatives.py``.

* ``track`` runs a scenario through an ``ArrayTracker`` as the daemon does, with the
  pipeline's ``lost`` rule: a fiducial absent for more than ``alerts.lost_after_frames``
  frames has its filter reset (``ArrayTracker.reset``), and it restarts at its next
  measurement.
* ``plain`` is the baseline the issue measured against: one constant-acceleration
  filter per fiducial with the service's moving model (white jerk 1e5 mm²/s⁵, the
  moving ``P0``), ``R = 0.15²`` mm² per axis, coasting through every gap, no gate.
* ``Bands`` collects, per band of the fiducial's true speed, the distance of the
  published position from the measurement (where there is one: at the real takes'
  noise that is almost all lag) and from the truth, and the distance from the truth of
  positions published while the fiducial was not seen.
* ``after_gap_worst``: the largest distance from the measurement in the first frames a
  fiducial is seen again after a missing spell.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from kf_clients.sim.scenarios.base import Scenario
from kf_service.config import AdaptiveConfig, AlertConfig
from kf_service.core import FilterBank, WhiteJerkNoise
from kf_service.core.tracker import ArrayTracker, TrackResult

BANDS_MM_S = ((0.0, 50.0), (50.0, 500.0), (500.0, 1500.0), (1500.0, math.inf))
LOST_AFTER_FRAMES = AlertConfig().lost_after_frames
PLAIN_Q_JERK = 1e5
PLAIN_R_MM2 = 0.15**2
#: Frames of a stream left out at its start (the filters start).
BURN_IN_S = 0.5
#: Frames after a return in which ``after_gap_worst`` looks.
AFTER_GAP_FRAMES = 5


def band_name(band: tuple[float, float]) -> str:
    low, high = band
    if math.isinf(high):
        return f"above {low / 1000:g} m/s"
    if high <= 500.0:
        return f"{low:g}–{high:g} mm/s"
    return f"{low / 1000:g}–{high / 1000:g} m/s"


def track(
    tracker: ArrayTracker, scenario: Scenario, lost_after_frames: int = LOST_AFTER_FRAMES
) -> tuple[np.ndarray, list[TrackResult]]:
    """Every frame of ``scenario`` through ``tracker`` with the pipeline's ``lost`` rule.

    Returns the published positions (T, N, 3) mm and the results.
    """
    n = scenario.raw_mm.shape[1]
    absent = [0] * n
    seen_before = [False] * n
    lost = [False] * n
    dt = 1.0 / scenario.rate_hz
    positions = np.full(scenario.raw_mm.shape, np.nan)
    results = []
    for k in range(scenario.n_frames):
        z = scenario.raw_mm[k]
        seen = np.isfinite(z).all(axis=1).tolist()
        newly = [False] * n
        for i in range(n):
            if seen[i]:
                absent[i], lost[i], seen_before[i] = 0, False, True
            elif seen_before[i]:
                absent[i] += 1
                if not lost[i] and absent[i] > lost_after_frames:
                    lost[i] = newly[i] = True
        if any(newly):
            tracker.reset(np.array(newly))
        result = tracker.step(z, dt if k else 1.0)
        positions[k] = result.position_mm
        results.append(result)
    return positions, results


def plain(scenario: Scenario) -> np.ndarray:
    """The plain constant-acceleration filter's positions (T, N, 3) mm."""
    bank = FilterBank(
        scenario.raw_mm.shape[1],
        WhiteJerkNoise(PLAIN_Q_JERK),
        (PLAIN_R_MM2,) * 3,
        AdaptiveConfig().moving_p0_diag,
    )
    dt = 1.0 / scenario.rate_hz
    return np.array(
        [bank.step(z, dt if k else 1.0).position_mm for k, z in enumerate(scenario.raw_mm)]
    )


def true_speeds(scenario: Scenario) -> np.ndarray:
    """Each fiducial's true speed per frame (T, N), mm/s (central differences)."""
    velocity = np.gradient(scenario.truth_mm, 1.0 / scenario.rate_hz, axis=0)
    speed: np.ndarray = np.linalg.norm(velocity, axis=2)
    return speed


@dataclass
class Band:
    """Squared-distance sums, counts and maxima of one speed band (mm², mm)."""

    meas_sq: float = 0.0
    meas_n: int = 0
    meas_max: float = 0.0
    truth_sq: float = 0.0
    truth_max: float = 0.0
    unseen_sq: float = 0.0
    unseen_n: int = 0
    unseen_max: float = 0.0

    @property
    def meas_rms(self) -> float:
        return math.sqrt(self.meas_sq / self.meas_n) if self.meas_n else math.nan

    @property
    def truth_rms(self) -> float:
        return math.sqrt(self.truth_sq / self.meas_n) if self.meas_n else math.nan

    @property
    def unseen_rms(self) -> float:
        return math.sqrt(self.unseen_sq / self.unseen_n) if self.unseen_n else math.nan


@dataclass
class Bands:
    """Distances per speed band, accumulated over streams."""

    bands: list[Band] = field(default_factory=lambda: [Band() for _ in BANDS_MM_S])

    def add(self, scenario: Scenario, positions: np.ndarray) -> None:
        """One stream's published ``positions`` (T, N, 3) mm, after its burn-in."""
        start = round(BURN_IN_S * scenario.rate_hz)
        speed = true_speeds(scenario)[start:]
        from_meas = np.linalg.norm(positions - scenario.raw_mm, axis=2)[start:]
        from_truth = np.linalg.norm(positions - scenario.truth_mm, axis=2)[start:]
        seen = np.isfinite(scenario.raw_mm).all(axis=2)[start:]
        published = np.isfinite(positions).all(axis=2)[start:]
        for (low, high), band in zip(BANDS_MM_S, self.bands, strict=True):
            inside = (speed >= low) & (speed < high)
            here = inside & seen
            if here.any():
                band.meas_sq += float((from_meas[here] ** 2).sum())
                band.meas_n += int(here.sum())
                band.meas_max = max(band.meas_max, float(from_meas[here].max()))
                band.truth_sq += float((from_truth[here] ** 2).sum())
                band.truth_max = max(band.truth_max, float(from_truth[here].max()))
            hidden = inside & ~seen & published
            if hidden.any():
                band.unseen_sq += float((from_truth[hidden] ** 2).sum())
                band.unseen_n += int(hidden.sum())
                band.unseen_max = max(band.unseen_max, float(from_truth[hidden].max()))

    def overall(self) -> Band:
        """All bands together."""
        out = Band()
        for band in self.bands:
            out.meas_sq += band.meas_sq
            out.meas_n += band.meas_n
            out.meas_max = max(out.meas_max, band.meas_max)
            out.truth_sq += band.truth_sq
            out.truth_max = max(out.truth_max, band.truth_max)
            out.unseen_sq += band.unseen_sq
            out.unseen_n += band.unseen_n
            out.unseen_max = max(out.unseen_max, band.unseen_max)
        return out


def after_gap_worst(scenario: Scenario, positions: np.ndarray) -> float:
    """Largest distance from the measurement (mm) in the first ``AFTER_GAP_FRAMES``
    frames of each return from a missing spell (``events`` ``missing:ID``)."""
    from_meas = np.linalg.norm(positions - scenario.raw_mm, axis=2)
    worst = 0.0
    for label, _first, end in scenario.events:
        if not label.startswith("missing:"):
            continue
        row = int(np.flatnonzero(scenario.fiducial_ids == int(label.split(":")[1]))[0])
        after = from_meas[end : end + AFTER_GAP_FRAMES, row]
        after = after[np.isfinite(after)]
        if after.size:
            worst = max(worst, float(after.max()))
    return worst


def after_gap_truth(scenario: Scenario, positions: np.ndarray) -> tuple[float, int, float]:
    """Distance from the truth in the first ``AFTER_GAP_FRAMES`` frames of each return:
    (sum of squares mm², count, max mm), for streams whose returns carry spikes (there
    the distance from the measurement says nothing)."""
    from_truth = np.linalg.norm(positions - scenario.truth_mm, axis=2)
    total, count, worst = 0.0, 0, 0.0
    for label, _first, end in scenario.events:
        if not label.startswith("missing:"):
            continue
        row = int(np.flatnonzero(scenario.fiducial_ids == int(label.split(":")[1]))[0])
        after = from_truth[end : end + AFTER_GAP_FRAMES, row]
        after = after[np.isfinite(after)]
        total += float((after**2).sum())
        count += int(after.size)
        worst = max(worst, float(after.max())) if after.size else worst
    return total, count, worst


def alarm_raises(results: list[TrackResult]) -> tuple[int, int]:
    """Raises of ``occluded`` (any fiducial) and of ``geometry`` over a stream."""
    occluded = np.array([r.occluded for r in results if r.occluded is not None]).astype(int)
    geometry = np.array([r.geometry_alarm for r in results]).astype(int)
    occ = int((np.diff(occluded, axis=0, prepend=0) == 1).sum()) if occluded.size else 0
    return occ, int((np.diff(geometry, prepend=0) == 1).sum())
