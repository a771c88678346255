"""The paper's gently moving array with fiducials missing and whole frames never sent.

Three kinds of event, laid out one after another so that at most one thing is wrong
at any frame (the other three fiducials stay visible, enough for a rigid fit):

- short spells: one fiducial missing for 1–5 frames (label ``missing:{id}``); the
  service should coast through them and raise ``missing`` from the 2nd frame;
- long spells: one fiducial missing for 0.5–2 s, never under 60 frames (same label);
  long enough for the service to declare it ``lost`` and re-initialise it on return;
- gaps: whole frames not sent for 1–20 frames (label ``gap``); on the wire they are
  seq gaps, which the service counts as dropped and predicts across.

Per 10 s there are 8 short spells, 2 long ones and 4 gaps (at least one of each),
after a lead-in of the paper's 100-frame burn-in, with at least 50 frames between
events so that every alert clears before the next event. In the shuffled order, the
events that do not fit a short stream are left out.
"""

from __future__ import annotations

import numpy as np

from .base import PAPER_NOISE_STD_MM, Scenario, measured
from .paper import BURN_IN_FRAMES, PAPER_GEOMETRY_MM, paper_truth

SHORT_SPELL_FRAMES = (1, 5)
LONG_SPELL_S = (0.5, 2.0)
MIN_LONG_SPELL_FRAMES = 60
GAP_FRAMES = (1, 20)
SPACING_FRAMES = 50
EVENTS_PER_10_S = {"short": 8, "long": 2, "gap": 4}


def _event_lengths(
    rng: np.random.Generator, duration_s: float, rate_hz: float
) -> list[tuple[str, int]]:
    """``(kind, length_frames)`` of every event, in the (random) order they happen."""
    lengths: list[tuple[str, int]] = []
    for kind, per_10_s in EVENTS_PER_10_S.items():
        for _ in range(max(1, round(per_10_s * duration_s / 10.0))):
            if kind == "short":
                n = int(rng.integers(SHORT_SPELL_FRAMES[0], SHORT_SPELL_FRAMES[1] + 1))
            elif kind == "long":
                n = max(MIN_LONG_SPELL_FRAMES, round(rng.uniform(*LONG_SPELL_S) * rate_hz))
            else:
                n = int(rng.integers(GAP_FRAMES[0], GAP_FRAMES[1] + 1))
            lengths.append((kind, n))
    order = rng.permutation(len(lengths))
    return [lengths[i] for i in order]


def generate(
    seed: int = 0,
    duration_s: float = 10.0,
    rate_hz: float = 200.0,
    noise_std_mm: tuple[float, float, float] = PAPER_NOISE_STD_MM,
) -> Scenario:
    """The paper's trajectory for ``duration_s`` with dropouts recorded in ``events``.

    Args:
        seed: seed of ``numpy.random.default_rng``; noise is drawn first, then the
            events, so the same seed gives the same bits.
        duration_s: length of the stream, s.
        rate_hz: frames per second.
        noise_std_mm: standard deviation of the measurement noise per axis, mm.

    Frames that are not sent keep their measurements in ``raw_mm`` (the tracker saw
    them; it is the link that lost them); only ``frame_sent`` marks them.
    """
    n_frames = max(1, round(duration_s * rate_hz))
    truth = paper_truth(n_frames, rate_hz)
    rng = np.random.default_rng(seed)
    raw = measured(truth, rng, noise_std_mm)
    ids = np.arange(1, 5)

    planned = _event_lengths(rng, duration_s, rate_hz)
    # Drop events from the end of the shuffled plan until lead-in, events and the
    # spacing after each of them fit in the stream.
    while planned:
        needed = BURN_IN_FRAMES + sum(n for _, n in planned) + SPACING_FRAMES * len(planned)
        if needed <= n_frames:
            break
        planned.pop()
    slack = n_frames - BURN_IN_FRAMES - sum(n for _, n in planned) - SPACING_FRAMES * len(planned)
    # The spare frames go at random before each event and at the end.
    extra = rng.multinomial(max(slack, 0), np.full(len(planned) + 1, 1.0 / (len(planned) + 1)))

    frame_sent = np.ones(n_frames, dtype=bool)
    events: list[tuple[str, int, int]] = []
    first = BURN_IN_FRAMES
    for (kind, n), pad in zip(planned, extra[:-1], strict=True):
        first += int(pad)
        end = first + n
        if kind == "gap":
            frame_sent[first:end] = False
            events.append(("gap", first, end))
        else:
            row = int(rng.integers(0, len(ids)))
            raw[first:end, row] = np.nan
            events.append((f"missing:{ids[row]}", first, end))
        first = end + SPACING_FRAMES
    return Scenario(
        name="dropout",
        rate_hz=rate_hz,
        fiducial_ids=ids,
        geometry_mm=PAPER_GEOMETRY_MM,
        truth_mm=truth,
        raw_mm=raw,
        frame_sent=frame_sent,
        events=events,
    )
