"""The ``kf-sim`` command: publish a scenario (or replay a recording) as a tracker would.

Exit codes: 0 done (also after SIGINT/SIGTERM, with the summary), 1 the bus or the
demo's service failed, 2 bad arguments or an unusable recording.

Discovery, measured on loopback (zenoh 1.x): ``zenoh.open`` returns once the
connections named by ``--connect`` are up and the peers' subscriptions are known, and
in multicast-scouting mode once scouting has found the peers present; in both cases a
subscriber that was running before kf-sim started received frame 0 onwards with no
wait at all (6 runs each, 200 frames, none lost). So kf-sim publishes at once; a
subscriber that starts later sees the stream from when it joined.

Publishers block rather than drop when the link is congested: measured with 16 arrays
at ``--speed 0`` on loopback, dropping publishers lost 7–8 % of 32,000 frames and
blocking ones none. A simulator drives tests and benchmarks that count what was sent,
so every frame it reports as sent must have been handed to the link; dropouts are
simulated on purpose by the ``dropout`` scenario, never by accident.
"""

from __future__ import annotations

import argparse
import inspect
import sys
import time
from collections.abc import Callable, Sequence

from kf_service.bus_flags import add_bus_arguments, settings_from_args
from kf_service.transport import Bus, BusError
from kf_service.wire import DEFAULT_PREFIX

from .lockstep import Lockstep
from .publish import PaceReport, StopFlag, pace, scenario_messages, scenario_publishers
from .scenarios import NAMES, Scenario, generator
from .tools import publish_tools


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0."""
    value = float(text)
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return value


def speed_factor(text: str) -> float:
    """argparse type: a finite number ≥ 0 (0 = as fast as possible)."""
    value = float(text)
    if not value >= 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text}")
    return value


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``kf-sim``."""
    parser = argparse.ArgumentParser(
        prog="kf-sim",
        description="Publish simulated optical-tracker frames (RawFrame) on the kf bus.",
        epilog="examples:\n"
        "  kf-sim --demo                                 the paper, through a kf-service\n"
        "  kf-sim --connect tcp/127.0.0.1:7447 --truth   the paper's 5 s at 200 fps\n"
        "  kf-sim --scenario dropout --arrays 16 --speed 0\n"
        "  kf-sim --replay run.db --speed 2              a kf-record recording, 2x",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--scenario", choices=NAMES, default="paper", help="default: paper")
    parser.add_argument("--tracker", default="sim", help="tracker key segment (default: sim)")
    parser.add_argument(
        "--arrays", type=int, default=1, metavar="N", help="arrays array0..N-1, seeds seed+i"
    )
    parser.add_argument(
        "--rate",
        type=positive_float,
        default=None,
        metavar="FPS",
        help="frames per second (default: the scenario's own: 200, fast 120, drift 70)",
    )
    parser.add_argument(
        "--duration",
        type=positive_float,
        default=None,
        metavar="S",
        help="seconds of stream (default: the scenario's own length; paper: 5 s)",
    )
    parser.add_argument("--seed", type=int, default=0, help="noise seed (default: 0)")
    parser.add_argument(
        "--noise-mm",
        type=positive_float,
        nargs=3,
        default=None,
        metavar=("X", "Y", "Z"),
        help="noise standard deviation per axis, mm (default: 0.15 0.15 0.21)",
    )
    parser.add_argument("--truth", action="store_true", help="also publish {prefix}/truth/...")
    parser.add_argument(
        "--speed",
        type=speed_factor,
        default=1.0,
        metavar="F",
        help="run the clock F times faster; 0 = as fast as possible (default: 1)",
    )
    parser.add_argument(
        "--no-tools",
        action="store_true",
        help="do not publish the arrays' tool definitions on {prefix}/geometry/... (a"
        " tracker that does not know its tools: the service then needs the YAML's arrays)",
    )
    parser.add_argument(
        "--lockstep",
        action="store_true",
        help="publish each raw frame only once the service answered the array's previous"
        " one: every frame filtered, in order, whatever the load (validation runs and"
        " bit-exact replays; the service otherwise sheds frames a newer one overtakes)",
    )
    parser.add_argument(
        "--replay",
        default=None,
        metavar="DB",
        help="republish a kf-record recording's raw frames (--truth: and truth) at the"
        " recorded pace times --speed",
    )
    parser.add_argument(
        "--demo",
        action="store_true",
        help="find or start a kf-service, stream the paper's dataset through it, print"
        " live errors and the paper's table (honours --duration, --speed, --seed)",
    )
    parser.add_argument("--prefix", default=DEFAULT_PREFIX, help="key prefix (default: kf)")
    add_bus_arguments(parser)
    return parser


def build_scenarios(
    name: str,
    *,
    arrays: int,
    seed: int,
    rate_hz: float | None,
    duration_s: float | None,
    noise_std_mm: Sequence[float] | None,
) -> list[Scenario]:
    """One scenario per array, array ``i`` drawn with seed ``seed + i``.

    Options are passed only when given, so each scenario keeps its own defaults (its
    frame rate among them); a generator that counts frames (``n_frames``, the paper's)
    gets the duration as ``round(duration_s · rate)`` frames.
    """
    generate = generator(name)
    accepted = inspect.signature(generate).parameters
    options: dict[str, object] = {}
    if rate_hz is not None:
        options["rate_hz"] = rate_hz
    rate = rate_hz if rate_hz is not None else float(accepted["rate_hz"].default)
    if noise_std_mm is not None:
        options["noise_std_mm"] = tuple(noise_std_mm)
    if duration_s is not None:
        if "duration_s" in accepted:
            options["duration_s"] = duration_s
        else:
            options["n_frames"] = max(1, round(duration_s * rate))
    return [generate(seed=seed + i, **options) for i in range(arrays)]


def rate_line(report: PaceReport, rate_hz: float, speed: float) -> str:
    """``duration, achieved frames/s vs requested`` for the summary."""
    if report.elapsed_s > 0:
        achieved = f"{report.last_offset_s * rate_hz / report.elapsed_s:.2f}"
    else:
        achieved = "n/a"
    requested = f"{rate_hz * speed:.2f}" if speed > 0 else "as fast as possible"
    line = f"in {report.elapsed_s:.3f} s: {achieved} frames/s (requested {requested})"
    if speed > 0:
        late = report.lateness
        line += (
            f"; sent late by p50 {late.percentile_s(0.5) * 1e3:.2f} ms,"
            f" p99 {late.percentile_s(0.99) * 1e3:.2f} ms, max {late.max_s * 1e3:.2f} ms"
        )
    return line


def simulate(args: argparse.Namespace, stop: Callable[[], bool]) -> int:
    """Publish the chosen scenario on every array; print the summary on stderr."""
    try:
        scenarios = build_scenarios(
            args.scenario,
            arrays=args.arrays,
            seed=args.seed,
            rate_hz=args.rate,
            duration_s=args.duration,
            noise_std_mm=args.noise_mm,
        )
    except ValueError as exc:
        print(f"kf-sim: {exc}", file=sys.stderr)
        return 2
    names = [f"array{i}" for i in range(args.arrays)]
    with Bus(settings_from_args(args)) as bus:
        publishers = scenario_publishers(bus, args.prefix, args.tracker, names, truth=args.truth)
        if not args.no_tools:
            publish_tools(bus, args.prefix, args.tracker, names, scenarios)
        lockstep = Lockstep(bus, args.prefix) if args.lockstep else None
        if lockstep is not None:
            for i, name in enumerate(names):
                publishers[2 * i] = lockstep.wrap(args.tracker, name, publishers[2 * i])
        t0_ns = time.time_ns()
        messages = scenario_messages(scenarios, t0_ns, truth=args.truth)
        report = pace(messages, publishers, speed=args.speed, should_stop=stop)
    sent = [report.sent.get(2 * i, 0) for i in range(len(names))]
    per_array = ", ".join(f"{name} {count}" for name, count in zip(names, sent, strict=True))
    truth = " (and as many truth frames)" if args.truth else ""
    how = "stopped by signal" if report.stopped else "done"
    unanswered = "" if lockstep is None else f"; in lockstep, unanswered {lockstep.unanswered}"
    print(
        f"kf-sim: {how}: {args.scenario} on {args.prefix}/raw/{args.tracker}/*: frames sent"
        f" per array: {per_array}{truth}; {rate_line(report, scenarios[0].rate_hz, args.speed)}"
        f"{unanswered}",
        file=sys.stderr,
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    """Run ``kf-sim``; returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.arrays < 1:
        parser.error("--arrays must be at least 1")
    if args.demo and args.replay:
        parser.error("--demo and --replay exclude each other")
    stop = StopFlag().install()
    try:
        if args.demo:
            from .demo import run_demo

            return run_demo(args, stop)
        if args.replay is not None:
            from .replay import run_replay

            return run_replay(args, stop)
        return simulate(args, stop)
    except BusError as exc:
        print(f"kf-sim: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
