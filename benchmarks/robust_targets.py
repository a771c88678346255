"""Issue 15's re-based robustness targets, each beside its baseline from the same run.

Used by ``robustness.py`` (which prints these rows after its own): every target of the
issue's table with the figure it is judged on and "met" / "not met":

* a fiducial missing for 2 s on a hand-held array, against a *plain rigid fit of the
  service's own published positions of the other fiducials* in the same run (the
  reconstruction any consumer could do itself), ≤ 1.15 × that on the paper's array; and
  ≤ 0.18 mm RMS on a regular tetrahedron of the same size, turned so that z (the depth
  axis, the noisiest) lies off its symmetry axes;
* a covered fiducial, hand-held, ≤ 1.2 × its bound with the step known (``robustness.
  covered_bound_rms``) on the paper's array, ≤ 0.15 mm on the tilted tetrahedron; still,
  ≤ 0.15 mm on both;
* 0.3 mm steps along x, y, z and in random directions, still and hand-held: the share
  raised within 25 frames (≥ 80 % still, ≥ 50 % hand-held) and within 100 (all runs);
  0.5 and 1.0 mm within 25 frames; clearing within 50 frames in every case (and no
  clearing while the cover is still on); never the wrong fiducial named.

Delays are frames from the cover's first frame (its placement spike) or from its last.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from kf_clients.sim.scenarios import occlusion
from kf_service.assembly import build_tracker
from kf_service.core.geometry import RigidFitter
from kf_service.core.tracker import TrackResult

#: Directions of the 0.3 mm steps, tracker frame (None: random, from the seed).
DIRECTIONS: dict[str, tuple[float, float, float] | None] = {
    "x": (1.0, 0.0, 0.0),
    "y": (0.0, 1.0, 0.0),
    "z": (0.0, 0.0, 1.0),
    "random": None,
}


def _rotation(axis: tuple[float, float, float], angle_rad: float) -> np.ndarray:
    """Rodrigues' rotation about ``axis`` by ``angle_rad``, (3, 3)."""
    k = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    cross = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    rotation: np.ndarray = (
        np.eye(3) + np.sin(angle_rad) * cross + (1 - np.cos(angle_rad)) * cross @ cross
    )
    return rotation


def tilted(geometry_mm: np.ndarray) -> np.ndarray:
    """``geometry_mm`` (4, 3) turned by 0.7 rad about (1, 2, 3): no symmetry axis along z."""
    turned: np.ndarray = geometry_mm @ _rotation((1.0, 2.0, 3.0), 0.7).T
    return turned


@dataclass
class Runs:
    """Per-run outcomes of one family of occlusion runs."""

    raise_delays: list[float] = field(default_factory=list)  # inf: never raised
    clear_delays: list[float] = field(default_factory=list)  # of the raised ones
    early_clears: int = 0  # cleared while the cover was still on
    wrong_names: int = 0

    def within(self, frames: int) -> tuple[int, int]:
        """Runs raised within ``frames`` frames, and runs."""
        return sum(d <= frames for d in self.raise_delays), len(self.raise_delays)


def outcome(results: list[TrackResult], fid: int, first: int, end: int, runs: Runs) -> None:
    """Add one run's raise and clearing delays for fiducial ``fid`` covered ``first…end``."""
    occ = np.array([r.occluded for r in results])
    row = fid - 1
    runs.wrong_names += int(np.delete(occ, row, axis=1).any())
    raised = np.flatnonzero(occ[first:end, row])
    if raised.size == 0:
        runs.raise_delays.append(float("inf"))
        return
    runs.raise_delays.append(float(raised[0]))
    runs.early_clears += int(not occ[first + int(raised[0]) : end, row].all())
    cleared = np.flatnonzero(~occ[end:, row])
    runs.clear_delays.append(float(cleared[0]) if cleared.size else float("inf"))


def occlusion_runs(
    config: object, run: object, shift_mm: float, moving: bool, seeds: range, direction: object
) -> Runs:
    """Every fiducial covered by ``shift_mm`` along ``direction`` over ``seeds``."""
    runs = Runs()
    for fid in (1, 2, 3, 4):
        for seed in seeds:
            sc = occlusion.generate(
                seed, fiducial=fid, shift_mm=shift_mm, moving=moving, direction=direction
            )
            tracker = build_tracker(config({}, sc.geometry_mm), "array", [1, 2, 3, 4])  # type: ignore[operator]
            _, first, end = sc.events[0]
            outcome(run(tracker, sc), fid, first, end, runs)  # type: ignore[operator]
    return runs


def missing_with_plain(
    config: object, run: object, fid: int, seeds: range, geometry_mm: np.ndarray | None = None
) -> tuple[float, float]:
    """RMS error of fiducial ``fid`` missing for 2 s on a hand-held array, mm, and that of
    a plain rigid fit of the service's published positions of the *other* fiducials in the
    same runs (fitted frame by frame, the missing one placed at ``R·g + t``)."""
    sq: list[float] = []
    plain_sq: list[float] = []
    row = fid - 1
    for seed in seeds:
        sc = occlusion.generate(
            seed, fiducial=fid, moving=True, hidden=True, geometry_mm=geometry_mm
        )
        _, first, end = sc.events[0]
        tracker = build_tracker(config({}, sc.geometry_mm), "array", [1, 2, 3, 4])  # type: ignore[operator]
        results = run(tracker, sc)  # type: ignore[operator]
        published = np.array([r.position_mm for r in results])
        fitter = RigidFitter(sc.geometry_mm)
        others = np.arange(4) != row
        for k in range(first, end):
            truth = sc.truth_mm[k, row]
            sq.append(float(((published[k, row] - truth) ** 2).sum()))
            fit = fitter.fit(published[k], others)
            assert fit is not None
            plain_sq.append(float(((fit.place(sc.geometry_mm[row]) - truth) ** 2).sum()))
    return float(np.sqrt(np.mean(sq))), float(np.sqrt(np.mean(plain_sq)))


def verdict(ok: bool) -> str:
    return "met" if ok else "NOT MET"
