"""kf-sim's argument handling and scenario set-up (no bus)."""

from __future__ import annotations

import numpy as np
import pytest

from kf_clients.sim.cli import build_parser, build_scenarios, rate_line
from kf_clients.sim.publish import PaceReport
from kf_clients.sim.scenarios import paper


def test_defaults_are_the_papers_stream() -> None:
    args = build_parser().parse_args([])
    assert (args.scenario, args.tracker, args.arrays, args.rate) == ("paper", "sim", 1, None)
    # No --rate: each scenario keeps its own (the paper's 200 fps, fast's 120, drift's 70).
    for name, rate in (("paper", 200.0), ("fast", 120.0), ("drift", 70.0)):
        [scenario] = build_scenarios(
            name, arrays=1, seed=0, rate_hz=None, duration_s=1.0, noise_std_mm=None
        )
        assert scenario.rate_hz == rate and scenario.n_frames == round(rate)
    assert (args.speed, args.seed, args.prefix, args.truth) == (1.0, 0, "kf", False)
    assert args.duration is None and args.noise_mm is None
    assert args.connect == [] and args.listen == [] and args.mode is None


@pytest.mark.parametrize(
    "argv",
    [["--rate", "0"], ["--rate", "nan"], ["--speed", "-1"], ["--duration", "inf"],
     ["--noise-mm", "0.1", "0.1"], ["--scenario", "nope"]],
)  # fmt: skip
def test_bad_arguments_exit_2(argv: list[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(argv)
    assert exc.value.code == 2


def test_paper_duration_becomes_frames_and_each_array_its_own_seed() -> None:
    scenarios = build_scenarios(
        "paper", arrays=3, seed=10, rate_hz=100.0, duration_s=2.5, noise_std_mm=None
    )
    assert [s.n_frames for s in scenarios] == [250, 250, 250]
    for i, scenario in enumerate(scenarios):
        expected = paper.generate(seed=10 + i, n_frames=250, rate_hz=100.0)
        assert scenario.raw_mm.tobytes() == expected.raw_mm.tobytes()
    assert not np.array_equal(scenarios[0].raw_mm, scenarios[1].raw_mm)


def test_scenario_defaults_are_kept_unless_asked_and_noise_is_overridden() -> None:
    (static,) = build_scenarios(
        "static", arrays=1, seed=0, rate_hz=200.0, duration_s=None, noise_std_mm=None
    )
    assert static.n_frames == 12000  # its own 60 s
    (noisy,) = build_scenarios(
        "static", arrays=1, seed=0, rate_hz=50.0, duration_s=20.0, noise_std_mm=[1.0, 2.0, 3.0]
    )
    assert noisy.n_frames == 1000
    error = (noisy.raw_mm - noisy.truth_mm).reshape(-1, 3)
    np.testing.assert_allclose(error.std(axis=0), (1.0, 2.0, 3.0), rtol=0.06)


def test_rate_line_reports_achieved_against_requested() -> None:
    report = PaceReport(sent={0: 1000}, elapsed_s=5.0, last_offset_s=4.995)
    report.lateness.add(0.0002)
    line = rate_line(report, 200.0, 1.0)
    assert "in 5.000 s: 199.80 frames/s (requested 200.00)" in line
    assert "p50 0.2" in line
    assert "requested as fast as possible" in rate_line(report, 200.0, 0.0)
