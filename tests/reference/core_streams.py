"""Fixed streams whose outputs the core must reproduce bit for bit.

Every ``kf-sim`` scenario (``clients/sim/scenarios``), two seeds, the paper model and the
operating-room default (``adaptive``) (and a single white-jerk bank on seed 0), with and
without the array's geometry, each run two ways:

* ``tracker``: ``ArrayTracker.step`` built from the core's own settings dataclasses,
  on the scenario's frames at its nominal interval (NaN rows for unseen fiducials);
* ``pipeline``: ``ArrayPipeline.on_frame`` with a tracker from ``assembly.build_tracker``
  on the frames as ``kf-sim`` would send them (``raw_frame``), whole-frame gaps left
  out; seed 1 with ±30 µs of timestamp jitter, so that the bank's jitter rule and the
  start paths of jittering streams run. What is digested is every published field of
  the FilteredFrame and of each alert, and whether the frame was rejected or restarted.

Besides, ``FilterBank.step`` alone on random sessions (``bank``: staggered starts,
misses, resets, whole-frame gaps and new intervals), for both noise models.

Each stream is digested in chunks of ``CHUNK`` frames (SHA-256 of the bytes of every
value: floats as IEEE doubles, NaN canonicalised since its sign is no output). Every
stream gets its own start-path cache (a ``FilterCache``, which every tracker the stream
builds shares; before issue 13 the module-global registry, emptied before each
stream), so that no stream's output depends on which ran before it in the process.

    python -m tests.reference.core_streams          # rewrites core_digests.json

Rewrite the file only for an intended change of the outputs, stated and measured in
the commit that makes it.
"""

from __future__ import annotations

import hashlib
import json
import math
import struct
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from kf_clients.sim.publish import raw_frame
from kf_clients.sim.scenarios import generator
from kf_clients.sim.scenarios.base import Scenario
from kf_service.assembly import build_tracker
from kf_service.config import ArrayConfig, FilterConfig, ServiceConfig
from kf_service.core import FilterBank, FilterCache
from kf_service.core.adaptive import SwitchSettings
from kf_service.core.noise import PaperNoise, WhiteJerkNoise
from kf_service.core.rigid_fusion import PoseModels
from kf_service.core.settings import FusionSettings
from kf_service.core.tracker import ArrayTracker, GateSettings, GeometrySettings, TrackResult
from kf_service.pipeline import ArrayPipeline, FrameOutcome

DIGESTS = Path(__file__).with_name("core_digests.json")
#: Frames per digest: a mismatch names the chunk, so the first frame that differs is
#: near.
CHUNK = 500
SEEDS = (0, 1)
MODELS = ("paper", "adaptive", "white_jerk")
R_MM2 = (0.0225, 0.0225, 0.0441)
P0_DIAG = (1.0, 1.0, 1.0)
T0_NS = 1_765_700_000_000_000_000

#: Scenario name, label and options: every scenario, shortened where its default is
#: long (the static stream still outlasts the paper model's 20 s to its frozen gain).
SCENARIOS: tuple[tuple[str, str, dict[str, Any]], ...] = (
    ("paper", "paper", {}),
    ("static", "static", {"duration_s": 24.0}),
    ("motion", "motion", {"duration_s": 12.0}),
    ("occlusion", "occlusion", {}),
    ("occlusion", "occlusion-moving", {"moving": True}),
    ("occlusion", "occlusion-hidden", {"hidden": True, "fiducial": 2}),
    ("dropout", "dropout", {}),
    ("fast", "fast", {"duration_s": 15.0}),
    ("fast", "fast-spiked", {"duration_s": 10.0, "return_spike_mm": 3.0}),
    ("drift", "drift", {"duration_s": 15.0}),
)


@dataclass(frozen=True)
class Stream:
    """One recorded run: a scenario, a model, with or without geometry, one path."""

    scenario: str
    label: str
    options: tuple[tuple[str, Any], ...]
    seed: int
    model: str
    geometry: bool
    path: str

    @property
    def key(self) -> str:
        geometry = "geometry" if self.geometry else "no-geometry"
        return f"{self.label}/seed{self.seed}/{self.model}/{geometry}/{self.path}"


def streams() -> list[Stream]:
    """Every recorded stream, in a fixed order."""
    out = [Stream("bank", "bank", (), seed, model, False, "bank") for seed in SEEDS
           for model in ("paper", "white_jerk")]  # fmt: skip
    for name, label, options in SCENARIOS:
        for seed in SEEDS:
            for model in MODELS if seed == 0 else MODELS[:2]:
                for geometry in (False, True):
                    for path in ("tracker", "pipeline"):
                        out.append(
                            Stream(name, label, tuple(options.items()), seed, model, geometry, path)
                        )
    return out


class Digest:
    """SHA-256 of a stream's values, one per ``CHUNK`` frames."""

    def __init__(self) -> None:
        self.chunks: list[str] = []
        self._hash = hashlib.sha256()
        self._frames = 0

    def frame_done(self) -> None:
        self._frames += 1
        if self._frames % CHUNK == 0:
            self._flush()

    def _flush(self) -> None:
        self.chunks.append(self._hash.hexdigest()[:16])
        self._hash = hashlib.sha256()

    def finish(self) -> list[str]:
        if self._frames % CHUNK:
            self._flush()
        return self.chunks

    def array(self, value: NDArray[Any] | None) -> None:
        if value is None:
            self._hash.update(b"N")
            return
        a = np.asarray(value)
        if a.dtype.kind == "f":
            a = np.where(np.isnan(a), np.nan, a).astype(np.float64)
        self._hash.update(f"{a.dtype.str}{a.shape}".encode())
        self._hash.update(np.ascontiguousarray(a).tobytes())

    def value(self, value: object) -> None:
        """A scalar, None, string or (nested) tuple/list of them."""
        update = self._hash.update
        if value is None:
            update(b"N")
        elif isinstance(value, bool):
            update(b"T" if value else b"F")
        elif isinstance(value, int):
            update(b"i" + str(value).encode())
        elif isinstance(value, float):
            update(b"f" + struct.pack("<d", math.nan if math.isnan(value) else value))
        elif isinstance(value, str):
            update(b"s" + value.encode() + b"\0")
        elif isinstance(value, (tuple, list)):
            update(b"(")
            for item in value:
                self.value(item)
            update(b")")
        else:
            raise TypeError(f"cannot digest {type(value).__name__}")


def scenario_of(stream: Stream) -> Scenario:
    return generator(stream.scenario)(seed=stream.seed, **dict(stream.options))


def core_tracker(stream: Stream, scenario: Scenario, cache: FilterCache) -> ArrayTracker:
    """The tracker of ``stream`` from the core's own settings and their defaults."""
    n = scenario.raw_mm.shape[1]
    geometry = GeometrySettings(geometry_mm=scenario.geometry_mm) if stream.geometry else None
    if stream.model == "paper":
        return ArrayTracker(n, PaperNoise(1e-6), R_MM2, P0_DIAG, geometry=geometry, cache=cache)
    # The rigid fusion (on by default where the occlusion tests run: not the paper's).
    fusion = PoseModels.of(PaperNoise(1e-6), n, FusionSettings()) if stream.geometry else None
    if stream.model == "white_jerk":
        return ArrayTracker(
            n,
            WhiteJerkNoise(1e4),
            R_MM2,
            P0_DIAG,
            gate=GateSettings(),
            geometry=geometry,
            cache=cache,
            fusion=PoseModels.of(WhiteJerkNoise(1e4), n, FusionSettings())
            if stream.geometry
            else None,
        )
    return ArrayTracker(
        n,
        PaperNoise(1e-6),
        R_MM2,
        P0_DIAG,
        moving_noise=WhiteJerkNoise(1e5),
        switch=SwitchSettings(),
        fast_noise=WhiteJerkNoise(1e8),
        gate=GateSettings(),
        geometry=geometry,
        cache=cache,
        fusion=fusion,
    )


def digest_result(digest: Digest, result: TrackResult) -> None:
    for value in (
        result.position_mm,
        result.velocity_mm_s,
        result.std_mm,
        result.nis,
        result.status,
        result.occluded,
        result.occlusion_shift_mm,
    ):
        digest.array(value)
    pose = result.pose
    if pose is None:
        digest.value(None)
    else:
        digest.array(pose.rotation)
        digest.array(pose.translation_mm)
        digest.value(float(pose.fre_mm))
        digest.array(pose.used)
    digest.value(bool(result.geometry_alarm))
    digest.value(bool(result.moving))
    if result.own_position_mm is not None:  # the rigid fusion's (none before it)
        digest.array(result.own_position_mm)
        digest.array(result.own_std_mm)
        digest.value(bool(result.fused))
        digest.value(float(result.moving_probability))


def run_tracker(stream: Stream, scenario: Scenario) -> list[str]:
    tracker = core_tracker(stream, scenario, FilterCache())
    dt_s = 1.0 / scenario.rate_hz
    digest = Digest()
    for k, z in enumerate(scenario.raw_mm):
        digest_result(digest, tracker.step(z, dt_s if k else 1.0))
        digest.frame_done()
    return digest.finish()


def service_config(stream: Stream, scenario: Scenario) -> ServiceConfig:
    arrays = ()
    if stream.geometry:
        fiducials = {
            int(fid): tuple(row)
            for fid, row in zip(
                scenario.fiducial_ids.tolist(), scenario.geometry_mm.tolist(), strict=True
            )
        }
        arrays = (ArrayConfig(name="a", fiducials=fiducials),)
    return ServiceConfig(filter=FilterConfig(model=stream.model), arrays=arrays)


def frame_times_ns(stream: Stream, scenario: Scenario) -> NDArray[np.int64]:
    """Capture times of every frame: nominal, or jittered by ±30 µs for seed 1."""
    k = np.arange(scenario.n_frames)
    t = T0_NS + np.round(k * (1e9 / scenario.rate_hz)).astype(np.int64)
    if stream.seed == 1:
        rng = np.random.default_rng(1234)
        t = t + rng.integers(-30_000, 30_001, size=t.shape)
    return t


def digest_outcome(digest: Digest, outcome: FrameOutcome) -> None:
    digest.value(outcome.rejected.reason if outcome.rejected is not None else None)
    digest.value(outcome.dropped)
    digest.value(outcome.restarted)
    frame = outcome.filtered
    if frame is None:
        digest.value(None)
    else:
        digest.value((frame.seq, frame.t_ns, frame.restarted))
        for f in frame.fiducials:
            digest.value((f.id, f.xyz, f.vel, f.std, f.status, f.nis))
        pose = frame.pose
        digest.value(
            None if pose is None else (pose.R, pose.t, pose.fre_mm, tuple(pose.fiducials_used))
        )
        for own in frame.own or ():  # the rigid fusion's (none before it)
            digest.value((own.id, own.xyz, own.std))
    for alert in outcome.alerts:
        digest.value(
            (alert.seq, alert.t_ns, alert.kind, alert.active, alert.fiducial, alert.severity)
        )
        digest.value(alert.value)


def run_pipeline(stream: Stream, scenario: Scenario) -> list[str]:
    config = service_config(stream, scenario)
    ids = scenario.fiducial_ids.tolist()
    cache = FilterCache()  # every tracker the stream builds shares it
    pipeline = ArrayPipeline(
        "t",
        "a",
        config,
        lambda rows: build_tracker(config, "a", rows, cache),
        fixed_ids=ids if stream.geometry else None,
    )
    times = frame_times_ns(stream, scenario)
    digest = Digest()
    for k in range(scenario.n_frames):
        if not scenario.frame_sent[k]:
            continue
        t_ns = int(times[k])
        frame = raw_frame(k, t_ns, ids, scenario.raw_mm[k])
        digest_outcome(digest, pipeline.on_frame(frame, t_ns - T0_NS))
        digest.frame_done()
    return digest.finish()


def run_bank(stream: Stream, n: int = 5, n_frames: int = 3000) -> list[str]:
    """``FilterBank.step`` on a random session: staggered starts, 15 % misses, resets,
    whole-frame gaps, intervals that change (a dropped frame, another rate)."""
    rng = np.random.default_rng(100 + stream.seed)
    noise = PaperNoise(1e-6) if stream.model == "paper" else WhiteJerkNoise(1e4)
    bank = FilterBank(n, noise, R_MM2, P0_DIAG, FilterCache())
    start = rng.integers(0, 40, size=n)
    truth = rng.normal(size=(n, 3)) * 50.0
    digest = Digest()
    dt_s = 0.005
    for k in range(n_frames):
        if k % 700 == 350:
            dt_s = float(rng.choice([0.005, 0.01, 1 / 120]))
        step_dt = 2 * dt_s if rng.random() < 0.01 else dt_s
        z = truth + rng.normal(size=(n, 3)) * 0.15 + 0.3 * math.sin(k / 50.0)
        unseen = (k < start) | (rng.random(n) < (0.15 if 1000 < k < 2000 else 0.02))
        z[unseen] = np.nan
        if rng.random() < 0.005:
            bank.reset(rng.random(n) < 0.4)
        result = bank.step(z, step_dt)
        for value in result:
            digest.array(value)
        digest.array(bank.x)
        digest.frame_done()
    return digest.finish()


def run(stream: Stream, scenarios: dict[tuple[str, int], Scenario]) -> list[str]:
    """The chunk digests of ``stream`` (``scenarios`` caches the generated streams)."""
    if stream.path == "bank":
        return run_bank(stream)
    key = (stream.label, stream.seed)
    scenario = scenarios.get(key)
    if scenario is None:
        scenario = scenarios[key] = scenario_of(stream)
    if stream.path == "tracker":
        return run_tracker(stream, scenario)
    return run_pipeline(stream, scenario)


def record(chosen: list[Stream] | None = None) -> Iterator[tuple[Stream, list[str]]]:
    """Each stream (all by default) with its chunk digests."""
    scenarios: dict[tuple[str, int], Scenario] = {}
    for stream in chosen if chosen is not None else streams():
        yield stream, run(stream, scenarios)


def load() -> dict[str, list[str]]:
    """The recorded digests, by stream key."""
    recorded: dict[str, list[str]] = json.loads(DIGESTS.read_text())["streams"]
    return recorded


def main(progress: Callable[[str], None] = print) -> None:
    out: dict[str, list[str]] = {}
    for stream, chunks in record():
        out[stream.key] = chunks
        progress(f"{stream.key}: {len(chunks)} chunks")
    document = {"chunk_frames": CHUNK, "streams": out}
    DIGESTS.write_text(json.dumps(document, indent=1, sort_keys=True) + "\n")
    progress(f"wrote {DIGESTS} ({len(out)} streams)")


if __name__ == "__main__":
    main(lambda line: print(line, file=sys.stderr))
