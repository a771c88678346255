"""What one frame of 4 fiducials costs inside the service, without the bus.

Times, in one process and one run, per frame: the bare relay's work (decode a RawFrame,
build a FilteredFrame-shaped copy, encode it) as the baseline, and the daemon's own work
(decode, ``ArrayPipeline.on_frame``, encode) with the operating-room default, with and
without a configured array geometry. Each is split into the first 20 s of a stream
(frames 100–3900: the paper-Q still filter has not frozen its gain yet) and the rest
(frames 4100–8000). The first 20 s are timed twice: for the first stream of a
configuration, which builds the covariance path that banks share
(``kf_service.core.cache``: one ``FilterCache`` per configuration, as the daemon holds
one per service instance), and for a second stream, which replays it (an array that
enters the view later, a restart). Prints median and p99 in µs and the ratio to the
baseline. Then the same work after 20 s, paced as the daemon sees it: one frame every
5 ms, the process asleep in between (its caches go cold), against back to back.

    python benchmarks/frame_cost.py
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import msgspec
import numpy as np
from relay import relayed  # benchmarks/, beside this script

from kf_service.assembly import build_tracker
from kf_service.config import ArrayConfig, ServiceConfig
from kf_service.core import FilterCache
from kf_service.pipeline import ArrayPipeline
from kf_service.wire import RAW_DECODER, RawFiducial, RawFrame, encode

FIDUCIALS_MM = np.array(
    [
        [-180.0, 180.0, 1230.0],
        [170.0, -150.0, 1230.0],
        [50.0, -130.0, 1230.0],
        [70.0, -110.0, 1230.0],
    ]
)
N_FRAMES = 8000
COLD = slice(100, 3900)
WARM = slice(4100, N_FRAMES)


def payloads(seed: int = 0) -> list[bytes]:
    """A still array at 200 fps with the paper's noise, as RawFrame JSON."""
    rng = np.random.default_rng(seed)
    z = FIDUCIALS_MM + rng.normal(size=(N_FRAMES, 4, 3)) * np.array([0.15, 0.15, 0.21])
    t0 = 1_765_700_000_000_000_000
    return [
        encode(RawFrame(seq=k, t_ns=t0 + k * 5_000_000,
                        fiducials=[RawFiducial(i + 1, tuple(z[k, i].tolist())) for i in range(4)]))
        for k in range(N_FRAMES)
    ]  # fmt: skip


def relay_work(payload: bytes) -> bytes:
    return encode(relayed(RAW_DECODER.decode(payload)))


def service_work(with_geometry: bool, cache: FilterCache | None = None) -> Callable[[bytes], bytes]:
    centred = FIDUCIALS_MM - FIDUCIALS_MM.mean(axis=0)
    arrays = (
        (ArrayConfig(name="a", fiducials={i + 1: tuple(centred[i].tolist()) for i in range(4)}),)
        if with_geometry
        else ()
    )
    config = ServiceConfig(arrays=arrays)
    pipeline = ArrayPipeline(
        "t", "a", config, lambda ids: build_tracker(config, "a", ids, cache),
        fixed_ids=[1, 2, 3, 4] if with_geometry else None,
    )  # fmt: skip

    def work(payload: bytes) -> bytes:
        outcome = pipeline.on_frame(RAW_DECODER.decode(payload), 0)
        assert outcome.filtered is not None
        return encode(msgspec.structs.replace(outcome.filtered, t_pub_ns=time.time_ns()))

    return work


#: Frames timed at 200 fps (5 s), after a stream's first 20 s.
PACED = slice(4100, 5100)


def timings_us(
    work: Callable[[bytes], bytes], frames: list[bytes], pause_s: float = 0.0
) -> list[float]:
    out = []
    for payload in frames:
        if pause_s:
            time.sleep(pause_s)
        start = time.perf_counter_ns()
        work(payload)
        out.append((time.perf_counter_ns() - start) * 1e-3)
    return out


def median_p99(values: list[float]) -> tuple[float, float]:
    ordered = sorted(values)
    return statistics.median(ordered), ordered[int(0.99 * len(ordered))]


def main() -> None:
    frames = payloads()
    base = timings_us(relay_work, frames)
    base_median, base_p99 = median_p99(base[WARM])
    print("| work per frame (4 fiducials) | part | median µs | p99 µs | median vs relay |")
    print("|---|---|---:|---:|---:|")
    print(f"| bare relay (baseline) | all | {base_median:.0f} | {base_p99:.0f} | 1.0× |")
    for label, geometry in (("service, no geometry", False), ("service, with geometry", True)):
        cache = FilterCache()  # each configuration's first stream builds its own path
        first = timings_us(service_work(geometry, cache), frames)
        second = timings_us(service_work(geometry, cache), frames[: COLD.stop])
        for part, times, window in (
            ("first 20 s, first stream", first, COLD),
            ("first 20 s, later stream", second, COLD),
            ("after 20 s", first, WARM),
        ):
            median, p99 = median_p99(times[window])
            print(f"| {label} | {part} | {median:.0f} | {p99:.0f} | {median / base_median:.1f}× |")

    print("\n| after 20 s, 4 fiducials | back to back median µs | paced: median µs | p99 µs "
          "| paced / back to back | paced vs relay paced |")  # fmt: skip
    print("|---|---:|---:|---:|---:|---:|")
    relay_paced = 0.0
    for label, make in (
        ("bare relay (baseline)", lambda: relay_work),
        ("service, no geometry", lambda: service_work(False)),
        ("service, with geometry", lambda: service_work(True)),
    ):
        runs = []
        for pause_s in (0.0, 0.005):  # a fresh stream each, run to 20 s back to back
            work = make()
            for payload in frames[: PACED.start]:
                work(payload)
            runs.append(median_p99(timings_us(work, frames[PACED], pause_s)))
        (back_to_back, _), (median, p99) = runs
        relay_paced = relay_paced or median
        print(f"| {label} | {back_to_back:.0f} | {median:.0f} | {p99:.0f} "
              f"| {median / back_to_back:.1f}× | {median / relay_paced:.1f}× |")  # fmt: skip


if __name__ == "__main__":
    main()
