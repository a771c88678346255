"""The fused single-product step and the start path that banks share."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from kf_service.core import FilterBank, FilterCache, PaperNoise, WhiteJerkNoise
from kf_service.core.fused import Blocks, FusedStep
from kf_service.core.textbook import TextbookFilter, transition_9

FloatArray = NDArray[np.float64]

R_MM2 = (0.15**2, 0.15**2, 0.21**2)
DT_S = 0.005


def still_frames(seed: int, n: int, n_frames: int) -> FloatArray:
    rng = np.random.default_rng(seed)
    where = rng.uniform(-100.0, 100.0, size=(n, 3)) + np.array([0.0, 0.0, 1200.0])
    z: FloatArray = where + rng.normal(size=(n_frames, n, 3)) * np.sqrt(R_MM2)
    return z


def test_fused_step_is_one_textbook_step() -> None:
    rng = np.random.default_rng(0)
    noise = WhiteJerkNoise(1e5)
    textbook = TextbookFilter(noise, R_MM2, (1.0, 10.0, 100.0))
    z0, z1 = rng.normal(size=3), rng.normal(size=3)
    textbook.step(z0, DT_S)
    assert textbook.x is not None and textbook.P is not None
    p = np.stack([textbook.P[3 * i : 3 * i + 3, 3 * i : 3 * i + 3] for i in range(3)])
    fused = FusedStep.out_of(p, np.array(R_MM2), Blocks.over(DT_S, noise))
    row = np.concatenate([textbook.x, z1, np.zeros(6)])
    out = row @ fused.g
    textbook.step(z1, DT_S)
    np.testing.assert_allclose(out[:9], textbook.x, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(out[12:15], textbook.y, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(out[12:15] @ out[15:18], textbook.nis, rtol=1e-12)
    np.testing.assert_allclose(fused.std_mm, textbook.std_mm, rtol=1e-12)
    np.testing.assert_allclose(fused.s_mm2, np.diag(textbook.S), rtol=1e-12)


def test_a_second_bank_replays_the_start_path_and_is_still_the_textbook_filter() -> None:
    noise = PaperNoise(3.7e-6)
    cache = FilterCache()
    first = FilterBank(4, noise, R_MM2, cache=cache)
    for z in still_frames(1, 4, 600):
        first.step(z, DT_S)
    path = first.groups.sources[0].path
    assert path is not None and len(path) == 599  # every step after the start
    assert cache.paths.kept == 599
    second = FilterBank(3, noise, R_MM2, cache=cache)
    textbook = [TextbookFilter(noise, R_MM2, (1.0, 1.0, 1.0)) for _ in range(3)]
    worst = 0.0
    for z in still_frames(2, 3, 400):
        result = second.step(z, DT_S)
        for i, filt in enumerate(textbook):
            filt.step(z[i], DT_S)
            worst = max(worst, float(np.abs(result.position_mm[i] - filt.position_mm).max()))
            np.testing.assert_allclose(result.std_mm[i], filt.std_mm, rtol=1e-12)
    assert second.groups.sources[0].path is path and len(path) == 599  # replayed only
    assert worst < 1e-9


def groups_of(bank: FilterBank) -> list[list[int]]:
    groups = bank.groups
    return [np.flatnonzero(groups.group == g).tolist() for g in range(groups.pg.shape[0])]


def test_groups_keep_their_paths_through_a_miss_and_a_restart_joins_the_start_path() -> None:
    noise = PaperNoise(4.1e-6)
    cache = FilterCache()
    bank = FilterBank(3, noise, R_MM2, cache=cache)
    blocks = Blocks.over(DT_S, noise)
    path = cache.paths.path(noise, bank.r_mm2, bank.p0.diagonal(), DT_S, blocks)
    z = still_frames(3, 3, 300)
    for frame in z[:100]:
        bank.step(frame, DT_S)
    assert bank.groups.sources[0].path is path and bank.groups.sources[0].step == 99
    missing = z[100].copy()
    missing[1] = np.nan
    bank.step(missing, DT_S)
    # The seen fiducials go on along the path; the one that coasted leaves it.
    assert groups_of(bank) == [[0, 2], [1]]
    assert bank.groups.sources[0].path is path and bank.groups.sources[0].step == 100
    assert bank.groups.sources[1].path is None
    # One filter restarts: alone, it follows the same start path from its beginning.
    bank.reset(np.array([False, True, False]))
    bank.step(z[101], DT_S)  # row 1 starts
    bank.step(z[102], DT_S)
    assert groups_of(bank) == [[0, 2], [1]]
    assert bank.groups.sources[1].path is path and bank.groups.sources[1].step == 1
    assert bank.groups.sources[0].step == 102


def test_regular_streams_share_a_path_only_at_their_own_interval() -> None:
    # A regular tracker 20 µs slower per frame is another filter: sharing a path would
    # approximate it, so it gets its own.
    noise = PaperNoise(5.3e-6)
    cache = FilterCache()
    banks = [FilterBank(2, noise, R_MM2, cache=cache) for _ in range(3)]
    for bank, dt in zip(banks, (DT_S, DT_S, DT_S + 20e-6), strict=True):
        for z in still_frames(4, 2, 20):
            bank.step(z, dt)
    paths = [bank.groups.sources[0].path for bank in banks]
    assert paths[0] is paths[1] and paths[2] is not paths[0]
    assert [bank.covariance_interval_s for bank in banks] == [DT_S, DT_S, DT_S + 20e-6]


def test_a_jittered_start_joins_a_nearby_path_and_still_moves_by_its_own_intervals() -> None:
    noise = PaperNoise(5.9e-6)
    cache = FilterCache()
    first = FilterBank(2, noise, R_MM2, cache=cache)
    for z in still_frames(4, 2, 50):
        first.step(z, DT_S)
    # A second array whose timestamps jitter (intervals of whole nanoseconds, ±2 %).
    rng = np.random.default_rng(6)
    dts = np.round(DT_S * (1.0 + rng.uniform(-0.02, 0.02, 300)), 9)
    second = FilterBank(2, noise, R_MM2, cache=cache)
    reference = [TextbookFilter(noise, R_MM2, (1.0, 1.0, 1.0)) for _ in range(2)]
    worst = 0.0
    for k, z in enumerate(still_frames(5, 2, 300)):
        result = second.step(z, float(dts[k]))
        for i, filt in enumerate(reference):
            if filt.x is not None:
                # The joined path's interval is the reference; the state moves by the
                # frame's own interval.
                filt.x = transition_9(float(dts[k]) - DT_S) @ filt.x
            filt.step(z[i], DT_S)
            worst = max(worst, float(np.abs(result.position_mm[i] - filt.position_mm).max()))
    assert second.groups.sources[0].path is first.groups.sources[0].path
    assert second.covariance_interval_s == DT_S
    assert worst < 1e-9


def test_a_restarted_bank_replays_its_own_path_under_jitter() -> None:
    # The still model of the adaptive filter restarts after every reach: its reference
    # interval survives the restart, so it rejoins its own path however the frames jitter.
    noise = PaperNoise(6.1e-6)
    rng = np.random.default_rng(8)
    dts = DT_S * (1.0 + rng.uniform(-0.03, 0.03, 400))
    bank = FilterBank(2, noise, R_MM2)
    z = still_frames(7, 2, 400)
    for k in range(200):
        bank.step(z[k], float(dts[k]))
    path = bank.groups.sources[0].path
    assert path is not None
    built = len(path)
    bank.reset(np.ones(2, dtype=bool))
    for k in range(200, 350):
        bank.step(z[k], float(dts[k]))
    assert bank.groups.sources[0].path is path and len(path) == built


def test_odd_intervals_evict_the_least_recently_used_path_not_the_one_in_use() -> None:
    noise = PaperNoise(4.1e-6)
    cache = FilterCache()
    r, p0 = np.array(R_MM2), np.ones(3)

    def path_at(dt_s: float) -> object:
        return cache.paths.path(noise, r, p0, dt_s, Blocks.over(dt_s, noise))

    main = path_at(DT_S)
    odd = [path_at(DT_S * k) for k in range(2, 9)]  # 7 more: the table is full (8)
    assert path_at(DT_S) is main  # used again: now the most recent
    for k in range(9, 13):  # shed frames and gaps bring 4 more intervals
        path_at(DT_S * k)
    assert path_at(DT_S) is main  # kept through them
    assert all(path.closed for path in odd[:4])  # the least recently used went
    assert not any(path.closed for path in odd[4:])
