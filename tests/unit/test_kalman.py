"""The filter bank is the paper's filter: against a plain 9×9 filter, filterpy, and by hand.

The long randomized runs exercise every path of ``FilterBank``: the general step
(missing fiducials, restarts, changing dt, covariance groups splitting), group merging,
and the frozen-gain steady step with its fallback. Each run asserts that those paths
were taken, so a change that silently bypasses one cannot pass on the others.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter
from numpy.typing import NDArray

from kf_service.core import FilterBank, PaperNoise, ProcessNoise, WhiteJerkNoise, kalman
from kf_service.core.kalman import DT_JITTER_RTOL, Proposal
from kf_service.core.noise import transition_block
from kf_service.core.textbook import H, TextbookFilter, process_noise_9, transition_9

FloatArray = NDArray[np.float64]

R_MM2 = (0.15**2, 0.15**2, 0.21**2)
P0_DIAG = (1.0, 2.0, 5.0)  # not the identity, so a P0 mix-up cannot hide
TOLERANCE = 1e-9


# -- random sessions ---------------------------------------------------------------------


@dataclass
class Session:
    """A random recording: measurements with gaps, frame intervals and restarts."""

    z_mm: FloatArray  # (T, N, 3), NaN rows = not seen
    dt_s: FloatArray  # (T,)
    resets: dict[int, list[int]] = field(default_factory=dict)  # frame -> rows reset before it


def random_session(
    seed: int, n: int, n_frames: int, dt_s: float, chaos: int, event_gap: int
) -> Session:
    """Smooth random motion plus the paper's noise, with trouble in three places.

    Frames ``[0, chaos)``: each fiducial missing 15 % of the time, staggered first
    sightings, whole-frame gaps, restarts of random rows and a random dt per frame.
    Then a calm stretch (constant dt, all seen) long enough for the covariance groups to
    merge and the gain to freeze, broken at three late frames ``event_gap`` apart (one
    fiducial missing, two others missing, a single longer frame interval), each of
    which throws the bank out of its steady step.
    """
    rng = np.random.default_rng(seed)
    dts = np.full(n_frames, dt_s)
    dts[:chaos] = dt_s * rng.choice([0.5, 1.0, 1.5, 2.0], size=chaos)
    late = [n_frames - 3 * event_gap, n_frames - 2 * event_gap, n_frames - event_gap]
    dts[late[2]] = 1.7 * dt_s
    t = np.cumsum(dts)[:, None, None]
    start = rng.uniform(-200.0, 200.0, size=(n, 3)) + np.array([0.0, 0.0, 1200.0])
    velocity = rng.normal(0.0, 20.0, size=(n, 3))
    amplitude = rng.uniform(0.0, 5.0, size=(n, 3))
    truth = start + velocity * t + amplitude * np.sin(2.0 * np.pi * 0.5 * t)
    z = truth + rng.normal(size=truth.shape) * np.sqrt(R_MM2)

    missing = np.zeros((n_frames, n), dtype=bool)
    missing[:chaos] = rng.random((chaos, n)) < 0.15
    for row in range(n):
        missing[: rng.integers(0, 20), row] = True  # first sightings on different frames
    missing[rng.integers(20, chaos, size=3)] = True  # whole-frame gaps
    missing[late[0], 0] = True
    missing[late[1], 1:3] = True
    z[missing] = np.nan
    resets = {int(k): sorted(rng.choice(n, size=2, replace=False).tolist()) for k in (60, 150)}
    return Session(z_mm=z, dt_s=dts, resets=resets)


def covariance_9(bank: FilterBank, i: int) -> FloatArray:
    """Row ``i``'s covariance as the paper's 9×9 matrix (block-diagonal per axis)."""
    p = np.zeros((9, 9))
    groups = bank.groups
    for axis, block in enumerate(groups.pg[groups.group[i]]):
        p[3 * axis : 3 * axis + 3, 3 * axis : 3 * axis + 3] = block
    return p


class PathCounter:
    """Counts the bank's frozen-gain steps, per-group steps and group merges by
    wrapping its steps (``monkeypatch`` wraps the per-group step of ``kalman``)."""

    def __init__(self, bank: FilterBank, monkeypatch: pytest.MonkeyPatch) -> None:
        self.steady_steps = 0
        self.group_steps = 0
        self.left_steady = 0
        self.merges = 0
        self.max_groups = 0
        groups = bank.groups
        step, take, merge = bank.step, bank.take, groups.merge
        by_groups = kalman.group_products

        def counted_step(z: FloatArray, dt_s: float) -> object:
            was_steady = groups.steady is not None
            result = step(z, dt_s)
            self.left_steady += was_steady and groups.steady is None
            return result

        def counted_take(proposal: Proposal) -> object:
            self.steady_steps += proposal.frozen
            return take(proposal)

        def counted_by_groups(*args: Any) -> Any:
            stepped = by_groups(*args)
            self.group_steps += stepped is not None
            return stepped

        def counted_merge() -> None:
            before = groups.pg.shape[0]
            self.max_groups = max(self.max_groups, before)
            merge()
            self.merges += groups.pg.shape[0] < before

        bank.step = counted_step  # type: ignore[method-assign,assignment]
        bank.take = counted_take  # type: ignore[method-assign,assignment]
        groups.merge = counted_merge  # type: ignore[method-assign]
        monkeypatch.setattr(kalman, "group_products", counted_by_groups)


def relative_error(a: FloatArray, b: FloatArray, floor: float = 1.0) -> float:
    """max |a − b| over the scale of ``b`` (at least ``floor``)."""
    return float(np.abs(a - b).max() / max(floor, float(np.abs(b).max())))


def state_error(x_bank: FloatArray, x_ref: FloatArray) -> float:
    """Worst relative error of positions, velocities and accelerations, each on its own
    scale (so that a position of 1200 mm cannot hide an error in an acceleration)."""
    bank, ref = x_bank.reshape(3, 3), x_ref.reshape(3, 3)  # axis × [p, v, a]
    return max(relative_error(bank[:, j], ref[:, j]) for j in range(3))


NOISES: dict[str, tuple[ProcessNoise, float, int, int]] = {
    # model: (noise, base dt, frames, late event gap). The paper's Q takes ~1600 frames
    # to freeze the gain (at 100 fps, faster than at 200) and ~1200 to refreeze after a
    # disturbance, so its late events come in quick succession at the end; the
    # white-jerk gain freezes within ~270 frames, so it refreezes after each event.
    "paper": (PaperNoise(1e-3), 0.01, 2400, 50),
    "white_jerk": (WhiteJerkNoise(1e4), 0.005, 1750, 350),
}
SEEDS = (1, 2, 3)


def session_for(model: str, seed: int, n: int = 5) -> tuple[ProcessNoise, Session]:
    noise, dt_s, n_frames, event_gap = NOISES[model]
    return noise, random_session(seed, n, n_frames, dt_s, chaos=300, event_gap=event_gap)


# -- bank vs the textbook 9×9 filter ------------------------------------------------------


@pytest.mark.parametrize("seed", SEEDS, ids=lambda s: f"seed{s}")
@pytest.mark.parametrize("model", sorted(NOISES))
def test_bank_matches_textbook_filter(
    model: str, seed: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    noise, session = session_for(model, seed)
    n = session.z_mm.shape[1]
    bank = FilterBank(n, noise, R_MM2, P0_DIAG)
    paths = PathCounter(bank, monkeypatch)
    textbook = [TextbookFilter(noise, R_MM2, P0_DIAG) for _ in range(n)]
    worst = dict.fromkeys(["x", "P", "position", "std", "nis", "innovation", "S"], 0.0)

    for k, (z, dt) in enumerate(zip(session.z_mm, session.dt_s, strict=True)):
        if k in session.resets:
            bank.reset(np.array(session.resets[k]))
            for row in session.resets[k]:
                textbook[row].reset()
        result = bank.step(z, float(dt))
        for i, tb in enumerate(textbook):
            tb.step(z[i], float(dt))
            if tb.x is None or tb.P is None:
                assert np.isnan(result.position_mm[i]).all() and not bank.initialised[i]
                continue
            assert result.updated[i] == np.isfinite(tb.nis)
            worst["x"] = max(worst["x"], state_error(bank.x[i], tb.x))
            worst["P"] = max(worst["P"], relative_error(covariance_9(bank, i), tb.P, 0.0))
            worst["position"] = max(
                worst["position"], relative_error(result.position_mm[i], tb.position_mm)
            )
            worst["std"] = max(worst["std"], relative_error(result.std_mm[i], tb.std_mm, 0.0))
            if result.updated[i]:
                worst["nis"] = max(worst["nis"], abs(result.nis[i] - tb.nis) / max(1, tb.nis))
                worst["innovation"] = max(
                    worst["innovation"], relative_error(result.innovation_mm[i], tb.y)
                )
                worst["S"] = max(
                    worst["S"], relative_error(result.innovation_var_mm2[i], np.diag(tb.S), 0.0)
                )
            else:
                assert np.isnan(result.nis[i]) and np.isnan(result.innovation_mm[i]).all()

    print(f"worst relative errors: {worst}")
    assert all(err <= TOLERANCE for err in worst.values()), worst
    # Every path ran: groups split and merged, the gain froze, and fell back again.
    assert paths.max_groups >= 3
    assert paths.merges >= 1
    assert paths.steady_steps >= 100
    assert paths.group_steps >= 50  # one product per group: misses, coasting, restarts
    assert paths.left_steady >= (3 if model == "white_jerk" else 1)
    if model == "white_jerk":
        assert bank.groups.steady is not None, "the gain should have refrozen after each event"


# -- a jittering frame interval -------------------------------------------------------


class SplitIntervalFilter(TextbookFilter):
    """The textbook filter with ``FilterBank``'s rule for a jittering interval: the state
    moves by the frame's own interval, the covariance by the reference interval, which
    changes only when an interval differs from it by more than ``DT_JITTER_RTOL``."""

    def __init__(self, *args: object) -> None:
        super().__init__(*args)  # type: ignore[arg-type]
        self.reference_s = float("nan")

    def step(self, z_mm: FloatArray, dt_s: float) -> None:
        if not abs(dt_s - self.reference_s) <= DT_JITTER_RTOL * self.reference_s:
            self.reference_s = dt_s
        if self.x is None or self.P is None:
            super().step(z_mm, dt_s)
            return
        # x⁻ = A(dt) x, P⁻ = A(ref) P A(ref)ᵀ + Q(ref): the textbook's step over the
        # reference interval, from the state first moved by the difference.
        self.x = transition_9(dt_s - self.reference_s) @ self.x
        super().step(z_mm, self.reference_s)


def jittered_session(seed: int, n: int, n_frames: int, jitter: float) -> tuple[Session, FloatArray]:
    """Hand-like motion at 200 fps with each interval off by up to ``jitter`` (relative),
    one dropped frame and one fiducial missing for a frame near the end; and its truth,
    (T, N, 3) mm."""
    rng = np.random.default_rng(seed)
    dts = 0.005 * (1.0 + rng.uniform(-jitter, jitter, n_frames))
    dts[n_frames - 400] = 0.010
    t = np.cumsum(dts)[:, None, None]
    start = rng.uniform(-200.0, 200.0, size=(n, 3)) + np.array([0.0, 0.0, 1200.0])
    truth = start + 40.0 * np.sin(2.0 * np.pi * 0.3 * t + rng.uniform(0, 6, size=(n, 3)))
    z = truth + rng.normal(size=truth.shape) * np.sqrt(R_MM2)
    z[n_frames - 200, 1] = np.nan
    return Session(z_mm=z, dt_s=dts), truth


@pytest.mark.parametrize("model", sorted(NOISES))
def test_jittering_interval_moves_the_state_exactly_and_keeps_the_gain(
    model: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    noise = NOISES[model][0]
    # A bank of its own start paths: none of a nearby interval to join (``test_fused``
    # covers joining one), so its reference is its own first interval.
    session, _ = jittered_session(seed=4, n=3, n_frames=6000, jitter=0.04)
    n = session.z_mm.shape[1]
    bank = FilterBank(n, noise, R_MM2, P0_DIAG)
    paths = PathCounter(bank, monkeypatch)
    reference = [SplitIntervalFilter(noise, R_MM2, P0_DIAG) for _ in range(n)]
    worst = {"x": 0.0, "P": 0.0}
    for z, dt in zip(session.z_mm, session.dt_s, strict=True):
        bank.step(z, float(dt))
        for i, filt in enumerate(reference):
            filt.step(z[i], float(dt))
            assert filt.x is not None and filt.P is not None
            worst["x"] = max(worst["x"], state_error(bank.x[i].reshape(9), filt.x))
            worst["P"] = max(worst["P"], relative_error(covariance_9(bank, i), filt.P))
    print(f"worst relative errors: {worst}")
    assert all(err <= TOLERANCE for err in worst.values()), worst
    # The jitter did not keep the gain from freezing, nor a dropped frame from
    # unfreezing it: most frames took the frozen-gain step.
    assert paths.steady_steps > 2000
    assert paths.left_steady >= 1


def test_jitter_costs_almost_no_precision() -> None:
    # Against the exact filter (the covariance moved by every frame's own interval), on
    # the same jittered data: the frozen gain of the reference interval is within a
    # percent of the optimal one and loses a second-order amount of precision.
    noise = WhiteJerkNoise(1e5)
    session, truth = jittered_session(seed=5, n=4, n_frames=3000, jitter=0.05)
    n = session.z_mm.shape[1]
    bank = FilterBank(n, noise, R_MM2, (1.0, 1e4, 1e6))
    exact = [TextbookFilter(noise, R_MM2, (1.0, 1e4, 1e6)) for _ in range(n)]
    dt = session.dt_s
    err_bank, err_exact = [], []
    for k, (z, dt_k) in enumerate(zip(session.z_mm, dt, strict=True)):
        result = bank.step(z, float(dt_k))
        for f, z_f in zip(exact, z, strict=True):
            f.step(z_f, float(dt_k))
        if k >= 500:
            exact_mm = np.array([f.position_mm for f in exact])
            err_bank.append(result.position_mm - truth[k])
            err_exact.append(exact_mm - truth[k])
    rms_bank = float(np.sqrt(np.mean(np.square(err_bank))))
    rms_exact = float(np.sqrt(np.mean(np.square(err_exact))))
    print(f"RMS error: bank {rms_bank:.5f} mm, exact {rms_exact:.5f} mm")
    assert rms_bank <= 1.02 * rms_exact


# -- bank vs filterpy ----------------------------------------------------------------------


class FilterpyFiducial:
    """One fiducial as a filterpy user would write it: predict(), then update(z) if seen."""

    def __init__(self, noise: ProcessNoise) -> None:
        self.noise = noise
        self.kf: KalmanFilter | None = None

    def step(self, z: FloatArray, dt_s: float) -> None:
        seen = bool(np.isfinite(z).all())
        if self.kf is None:
            if seen:
                self.kf = KalmanFilter(dim_x=9, dim_z=3)
                self.kf.x = (H.T @ z).reshape(9, 1)
                self.kf.P = np.kron(np.eye(3), np.diag(P0_DIAG))
                self.kf.H = H.copy()
                self.kf.R = np.diag(R_MM2)
            return
        self.kf.F = transition_9(dt_s)
        self.kf.Q = process_noise_9(self.noise, dt_s)
        self.kf.predict()
        if seen:
            self.kf.update(z)


@pytest.mark.parametrize("seed", SEEDS[:2], ids=lambda s: f"seed{s}")
@pytest.mark.parametrize("model", sorted(NOISES))
def test_bank_matches_filterpy(model: str, seed: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """filterpy 2.0's ``update`` uses the Joseph form ``(I−KH)P⁻(I−KH)ᵀ + KRKᵀ``.

    With the optimal gain it equals the paper's ``(I−KH)P⁻`` in exact arithmetic; in
    floating point the two differ by rounding only, which this test bounds.
    """
    noise, session = session_for(model, seed)
    n = session.z_mm.shape[1]
    bank = FilterBank(n, noise, R_MM2, P0_DIAG)
    paths = PathCounter(bank, monkeypatch)
    reference = [FilterpyFiducial(noise) for _ in range(n)]
    worst_x = worst_p = worst_nis = 0.0
    for k, (z, dt) in enumerate(zip(session.z_mm, session.dt_s, strict=True)):
        if k in session.resets:
            bank.reset(np.array(session.resets[k]))
            for row in session.resets[k]:
                reference[row].kf = None
        result = bank.step(z, float(dt))
        for i, fp in enumerate(reference):
            fp.step(z[i], float(dt))
            if fp.kf is None:
                continue
            worst_x = max(worst_x, state_error(bank.x[i], fp.kf.x))
            worst_p = max(worst_p, relative_error(covariance_9(bank, i), fp.kf.P, 0.0))
            if result.updated[i]:
                nis_fp = (fp.kf.y.T @ fp.kf.SI @ fp.kf.y).item()
                worst_nis = max(worst_nis, abs(result.nis[i] - nis_fp) / max(1.0, nis_fp))
    print(f"worst relative errors: x {worst_x:.1e}, P {worst_p:.1e}, NIS {worst_nis:.1e}")
    assert max(worst_x, worst_p, worst_nis) <= TOLERANCE, (worst_x, worst_p, worst_nis)
    assert paths.steady_steps >= 100 and paths.merges >= 1


# -- noise models -----------------------------------------------------------------------


@pytest.mark.parametrize("dt_s", [0.001, 0.005, 0.05, 1.0])
def test_white_jerk_block_is_the_integral_of_phi_g_gt_phi_t(dt_s: float) -> None:
    # Q = q_j ∫₀^dt Φ(τ) G Gᵀ Φ(τ)ᵀ dτ, G = [0, 0, 1]ᵀ. The integrand is a polynomial
    # of degree 4 in τ, so 8-point Gauss–Legendre quadrature is exact to rounding.
    q_j = 3.7e4
    nodes, weights = np.polynomial.legendre.leggauss(8)
    g = np.array([[0.0], [0.0], [1.0]])
    integral = np.zeros((3, 3))
    for node, weight in zip(nodes, weights, strict=True):
        tau = 0.5 * dt_s * (node + 1.0)
        phi = transition_block(tau)
        integral += 0.5 * dt_s * weight * (phi @ g @ g.T @ phi.T)
    q = WhiteJerkNoise(q_j).q_block(dt_s)
    np.testing.assert_allclose(q, q_j * integral, rtol=1e-12, atol=0.0)
    np.testing.assert_array_equal(q, q.T)
    assert np.all(np.linalg.eigvalsh(q) > -1e-12 * np.abs(q).max())


@pytest.mark.parametrize("dt_s", [0.001, 0.005, 0.5])
def test_paper_noise_is_q_times_identity_for_any_dt(dt_s: float) -> None:
    np.testing.assert_array_equal(PaperNoise(2.5e-6).q_block(dt_s), 2.5e-6 * np.eye(3))


def test_transition_block_is_the_papers_constant_acceleration_model() -> None:
    dt = 0.02
    a = transition_block(dt)
    np.testing.assert_array_equal(a, [[1.0, dt, dt * dt / 2], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
    # Two steps of dt are one of 2·dt: the model is a proper flow.
    np.testing.assert_allclose(a @ a, transition_block(2 * dt), rtol=0, atol=1e-15)


# -- the bank's behaviour by hand -------------------------------------------------------


def paper_bank(n: int) -> FilterBank:
    return FilterBank(n, PaperNoise(1e-6), R_MM2, P0_DIAG)


def test_first_measurement_initialises_position_with_zero_rates_and_p0() -> None:
    bank = paper_bank(2)
    z = np.array([[1.0, 2.0, 3.0], [np.nan, np.nan, np.nan]])
    result = bank.step(z, 0.005)
    np.testing.assert_array_equal(bank.x[0], [[1.0, 0.0, 0.0], [2.0, 0.0, 0.0], [3.0, 0.0, 0.0]])
    np.testing.assert_array_equal(covariance_9(bank, 0), np.kron(np.eye(3), np.diag(P0_DIAG)))
    np.testing.assert_array_equal(result.position_mm[0], [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(result.velocity_mm_s[0], [0.0, 0.0, 0.0])
    np.testing.assert_array_equal(result.std_mm[0], np.sqrt([P0_DIAG[0]] * 3))
    assert result.initialised.tolist() == [True, False]
    assert result.updated.tolist() == [False, False]
    assert np.isnan(result.nis).all()
    assert bank.initialised.tolist() == [True, False]


def test_unseen_row_predicts_only() -> None:
    bank = paper_bank(2)
    bank.step(np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]), 0.005)
    bank.step(np.array([[1.1, 2.1, 3.1], [4.1, 5.1, 6.1]]), 0.005)
    x_before, p_before = bank.x[1].copy(), covariance_9(bank, 1)
    z = np.array([[1.2, 2.2, 3.2], [np.nan, 5.2, 6.2]])  # one NaN coordinate: not seen
    result = bank.step(z, 0.01)
    a9 = transition_9(0.01)
    # x⁻ = A x,  P⁻ = A P Aᵀ + Q
    np.testing.assert_allclose(bank.x[1].reshape(9), a9 @ x_before.reshape(9), rtol=1e-15)
    np.testing.assert_allclose(
        covariance_9(bank, 1), a9 @ p_before @ a9.T + process_noise_9(bank.noise, 0.01), rtol=1e-14
    )
    assert result.updated.tolist() == [True, False]
    assert np.isnan(result.nis[1]) and np.isnan(result.innovation_mm[1]).all()
    assert np.isfinite(result.nis[0])
    assert bank.groups.pg.shape[0] == 2  # the two rows' histories now differ


def test_infinite_coordinate_counts_as_not_seen() -> None:
    bank = paper_bank(1)
    bank.step(np.array([[1.0, 2.0, 3.0]]), 0.005)
    result = bank.step(np.array([[np.inf, 2.0, 3.0]]), 0.005)
    assert not result.updated[0]
    assert np.isfinite(bank.x).all()


def test_reset_rows_restart_at_their_next_measurement() -> None:
    bank = paper_bank(3)
    rng = np.random.default_rng(7)
    for _ in range(50):
        bank.step(rng.normal(size=(3, 3)), 0.005)
    x_kept = bank.x[[0, 2]].copy()
    bank.reset(np.array([1]))
    assert bank.initialised.tolist() == [True, False, True]
    assert np.isnan(bank.x[1]).all()
    np.testing.assert_array_equal(bank.x[[0, 2]], x_kept)
    z = rng.normal(size=(3, 3))
    result = bank.step(z, 0.005)
    assert result.initialised.tolist() == [False, True, False]
    np.testing.assert_array_equal(result.position_mm[1], z[1])
    np.testing.assert_array_equal(covariance_9(bank, 1), np.kron(np.eye(3), np.diag(P0_DIAG)))


def test_never_seen_row_stays_nan_while_others_filter() -> None:
    bank = paper_bank(2)
    rng = np.random.default_rng(3)
    for k in range(30):
        z = rng.normal(size=(2, 3))
        z[1] = np.nan
        result = bank.step(z, 0.005)
        for name in ("position_mm", "velocity_mm_s", "std_mm", "innovation_mm"):
            assert np.isnan(getattr(result, name)[1]).all(), name
        assert np.isnan(result.nis[1])
        # Row 0 starts on frame 0 and is updated from frame 1 on.
        assert np.isfinite(result.position_mm[0]).all() and np.isfinite(result.std_mm[0]).all()
        assert np.isfinite(result.nis[0]) == (k > 0)
    assert bank.initialised.tolist() == [True, False]


def converged_bank(n: int = 3) -> tuple[FilterBank, np.random.Generator]:
    bank = FilterBank(n, WhiteJerkNoise(1e4), R_MM2, P0_DIAG)
    rng = np.random.default_rng(11)
    for _ in range(400):
        bank.step(rng.normal(size=(n, 3)), 0.005)
    assert bank.groups.steady is not None
    return bank, rng


def test_results_are_not_rewritten_by_later_steps() -> None:
    # The steady step hands out views of its buffer; a later step, steady or not, must
    # leave every earlier result as it was.
    bank, rng = converged_bank()
    results, copies = [], []
    for k in range(6):
        z = rng.normal(size=(3, 3))
        if k == 3:
            z[1] = np.nan  # forces the general step on a buffer the steady step shared
        result = bank.step(z, 0.005)
        results.append(result)
        copies.append([np.array(f, copy=True) for f in result])
    for result, saved in zip(results, copies, strict=True):
        for got, want in zip(result, saved, strict=True):
            np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("steady", [False, True], ids=["general", "steady"])
def test_bad_shape_or_dt_is_rejected(steady: bool) -> None:
    bank, _ = converged_bank() if steady else (paper_bank(3), None)
    for bad_dt in (0.0, -0.005, float("nan")):
        with pytest.raises(ValueError, match="dt_s"):
            bank.step(np.zeros((3, 3)), bad_dt)
    for shape in [(2, 3), (3, 2), (3,), (3, 3, 1)]:
        with pytest.raises(ValueError, match="shape"):
            bank.step(np.zeros(shape), 0.005)
    with pytest.raises(ValueError, match="non-negative"):
        FilterBank(-1, PaperNoise(1e-6), R_MM2)


def test_empty_bank_steps() -> None:
    result = FilterBank(0, PaperNoise(1e-6), R_MM2).step(np.zeros((0, 3)), 0.005)
    assert result.position_mm.shape == (0, 3) and result.nis.shape == (0,)


def test_fiducial_missing_for_a_while_coasts_exactly_and_merges_back() -> None:
    # One fiducial unseen for 50 frames: its group coasts while the others update (no
    # split on those frames), then it is seen again and its covariance reconverges
    # onto the others', the groups merge and the gain refreezes.
    n = 4
    bank, rng = converged_bank(n)
    textbook = []
    for i in range(n):
        tb = TextbookFilter(bank.noise, R_MM2, P0_DIAG)
        tb.x, tb.P = bank.x[i].reshape(9).copy(), covariance_9(bank, i)
        textbook.append(tb)
    groups = []
    for k in range(1200):
        z = rng.normal(size=(n, 3))
        if 10 <= k < 60:
            z[2] = np.nan
        result = bank.step(z, 0.005)
        groups.append(bank.groups.pg.shape[0])
        for i, tb in enumerate(textbook):
            tb.step(z[i], 0.005)
            assert tb.x is not None and tb.P is not None
            assert state_error(bank.x[i], tb.x) <= TOLERANCE
            assert relative_error(covariance_9(bank, i), tb.P, 0.0) <= TOLERANCE
            assert result.updated[i] == np.isfinite(tb.nis)
    assert set(groups[10:60]) == {2}
    assert groups[-1] == 1 and bank.groups.steady is not None


@pytest.mark.parametrize("frames", [5, 400])  # before and after the gain froze
def test_a_proposal_changes_nothing_until_it_is_taken(frames: int) -> None:
    # Two banks on the same jittering stream. On each of the last frames one of them is
    # first asked for a proposal on a spiky frame that it then drops, as the gate does:
    # both must go on bit for bit alike, and a proposal taken must be that step.
    rng = np.random.default_rng(5)
    noise = WhiteJerkNoise(1e4)
    kept, asked = FilterBank(4, noise, R_MM2, P0_DIAG), FilterBank(4, noise, R_MM2, P0_DIAG)
    dts = 0.005 + rng.uniform(-20e-6, 20e-6, frames + 20)
    z = rng.normal(size=(frames + 20, 4, 3)) * 0.15
    proposals = 0
    for k in range(frames + 20):
        if k >= frames:
            spiky = z[k] + 5.0
            dropped = asked.propose(spiky, float(dts[k]))
            proposals += dropped is not None
            taken = asked.propose(z[k], float(dts[k]))
            assert taken is not None
            result = asked.take(taken)
        else:
            result = asked.step(z[k], float(dts[k]))
        reference = kept.step(z[k], float(dts[k]))
        np.testing.assert_array_equal(result.position_mm, reference.position_mm)
        np.testing.assert_array_equal(result.nis, reference.nis)
        np.testing.assert_array_equal(asked.groups.pg, kept.groups.pg)
    assert proposals == 20
    assert (asked.groups.steady is not None) == (frames > 100)


@pytest.mark.parametrize("dt_s", [0.005, 0.0051, 0.010], ids=["reference", "jitter", "new"])
def test_predict_is_the_next_steps_innovation(dt_s: float) -> None:
    # On the reference interval, on jitter of it (the state moves by the frame, the
    # covariance by the reference) and on a new interval, with one fiducial coasting.
    rng = np.random.default_rng(0)
    bank = FilterBank(3, WhiteJerkNoise(1e4), R_MM2)
    for k in range(10):
        z = rng.normal(size=(3, 3))
        if k == 9:
            z[2] = np.nan
        bank.step(z, 0.005)
    z = rng.normal(size=(3, 3))
    x_before = bank.x.copy()
    prior = bank.predict(dt_s)
    np.testing.assert_array_equal(bank.x, x_before)
    result = bank.step(z, dt_s)
    np.testing.assert_allclose(z - prior.position_mm, result.innovation_mm, atol=1e-12)
    np.testing.assert_allclose(prior.var_mm2, result.innovation_var_mm2, rtol=1e-12)


def test_no_proposal_for_an_unseen_fiducial_or_a_new_interval() -> None:
    bank, rng = converged_bank(4)
    z = rng.normal(size=(4, 3))
    assert bank.propose(z, 0.005) is not None
    assert bank.propose(z, 0.0051) is not None  # jitter of the reference
    assert bank.propose(z, 0.010) is None  # a dropped frame: the covariance moves
    z[1, 2] = np.inf
    assert bank.propose(z, 0.005) is None


# -- beyond the paper's filter: seeding, starting and damping rows (issue 14) ------------


def test_set_motion_replaces_rates_and_keeps_the_covariance_and_earlier_results() -> None:
    bank = FilterBank(3, WhiteJerkNoise(1e5), R_MM2, P0_DIAG)
    rng = np.random.default_rng(11)
    for _ in range(30):
        bank.step(rng.normal(size=(3, 3)), 0.005)
    before = bank.step(rng.normal(size=(3, 3)), 0.005)  # a fused step: views of the buffer
    kept = before.velocity_mm_s.copy()
    p_before = covariance_9(bank, 1)
    x_other = bank.x[[0, 2]].copy()
    v = np.array([[100.0, -50.0, 5.0]])
    a = np.array([[1e3, 0.0, -2e3]])
    bank.set_motion(np.array([1]), v, a)
    np.testing.assert_array_equal(bank.x[1, :, 1], v[0])
    np.testing.assert_array_equal(bank.x[1, :, 2], a[0])
    np.testing.assert_array_equal(bank.x[[0, 2]], x_other)
    np.testing.assert_array_equal(covariance_9(bank, 1), p_before)
    np.testing.assert_array_equal(before.velocity_mm_s, kept)
    # The next prediction moves by the given motion: p + v dt + a dt²/2.
    p = bank.x[1, :, 0].copy()
    result = bank.step(np.full((3, 3), np.nan), 0.005)
    np.testing.assert_allclose(result.position_mm[1], p + v[0] * 0.005 + a[0] * 0.005**2 / 2)


def test_start_puts_a_row_at_a_given_state_with_p0_and_it_then_filters_as_started() -> None:
    bank = FilterBank(2, WhiteJerkNoise(1e5), R_MM2, P0_DIAG)
    other = FilterBank(2, WhiteJerkNoise(1e5), R_MM2, P0_DIAG)
    rng = np.random.default_rng(3)
    z0 = rng.normal(size=(2, 3))
    bank.step(z0, 0.005)
    other.step(z0, 0.005)
    state = np.array([[[1.0, 10.0, 100.0], [2.0, 20.0, 200.0], [3.0, 30.0, 300.0]]])
    bank.reset(np.array([1]))
    other.reset(np.array([1]))
    bank.start(np.array([1]), state)
    np.testing.assert_array_equal(bank.x[1], state[0])
    np.testing.assert_array_equal(covariance_9(bank, 1), np.kron(np.eye(3), np.diag(P0_DIAG)))
    with pytest.raises(ValueError, match="already"):
        bank.start(np.array([0]), state)
    # From here on it is the filter a measurement-started one would be, from that state:
    # ``other`` starts at the same frame at the state's position and gets the rates.
    other.step(np.vstack([np.full(3, np.nan), state[0, :, 0]]), 0.005)
    other.set_motion(np.array([1]), state[:, :, 1], state[:, :, 2])
    other.x[0] = bank.x[0]  # row 0 coasted in ``other``; align it
    for _ in range(40):
        z = rng.normal(size=(2, 3))
        a, b = bank.step(z, 0.005), other.step(z, 0.005)
        np.testing.assert_allclose(a.position_mm[1], b.position_mm[1], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(a.std_mm[1], b.std_mm[1], rtol=1e-12)


def test_damp_shrinks_the_rates_of_the_rows_given_only() -> None:
    bank = FilterBank(2, WhiteJerkNoise(1e5), R_MM2, P0_DIAG)
    bank.step(np.zeros((2, 3)), 0.005)
    bank.set_motion(np.array([0, 1]), np.full((2, 3), 10.0), np.full((2, 3), 100.0))
    bank.damp(np.array([1]), 0.5, 0.25)
    np.testing.assert_array_equal(bank.x[0, :, 1:], [[10.0, 100.0]] * 3)
    np.testing.assert_array_equal(bank.x[1, :, 1:], [[5.0, 25.0]] * 3)
