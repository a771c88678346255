"""The ``kf-report`` command: a recording's numbers, the paper's table and plots.

Reads a ``kf-record`` file (see ``docs/recording.md``); the numbers come from
``analysis`` (pure), the figures from ``plots`` (matplotlib, loaded only for --plots).
Text for people (summary first, detail after) or ``--json`` for programs; progress goes
to stderr so that stdout stays clean.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import sqlite3
import sys
from pathlib import Path
from typing import Any

import numpy as np

from . import analysis
from .recording import (
    Progress,
    RecordingError,
    StreamData,
    arrays,
    frame_counts,
    meta,
    open_for_reading,
    read_alerts,
    read_stream,
    undecodable_counts,
)

Json = dict[str, Any]


def _progress(stream: str, tracker: str, array: str) -> Progress:
    def show(rows: int, total: int) -> None:
        done = f"{rows:,} of {total:,} fiducial rows ({100 * rows / max(total, 1):.0f} %)"
        print(f"kf-report: {tracker}/{array} {stream}: {done}", file=sys.stderr, flush=True)

    return show


def aligned(
    truth: StreamData, raw: StreamData, filtered: StreamData, burn_in: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(seq, raw, filtered, truth)`` on the seqs all three streams have, after burn-in.

    Burn-in drops the first ``burn_in`` seq numbers of the truth stream (the paper drops
    its first 100 frames). Fiducials are truth's, in id order; NaN where a stream lacks one.
    Positions have shape (T, N, 3), seq (T,).
    """
    t_rows = np.flatnonzero(truth.seq >= truth.seq[0] + burn_in)
    it, raw_rows = analysis.match_by_seq(truth.seq[t_rows], raw.seq)
    t_rows = t_rows[it]
    it, filt_rows = analysis.match_by_seq(truth.seq[t_rows], filtered.seq)
    t_rows, raw_rows = t_rows[it], raw_rows[it]

    def columns(stream: StreamData, rows: np.ndarray) -> np.ndarray:
        out = np.full((rows.size, truth.ids.size, 3), np.nan)
        for c, fid in enumerate(truth.ids):
            where = np.flatnonzero(stream.ids == fid)
            if where.size:
                out[:, c] = stream.xyz_mm[rows, where[0]]
        return out

    return (
        truth.seq[t_rows],
        columns(raw, raw_rows),
        columns(filtered, filt_rows),
        truth.xyz_mm[t_rows],
    )


def _latency_us(t_ns: np.ndarray, later_ns: np.ndarray) -> Json:
    valid = later_ns >= 0
    return analysis.percentiles((later_ns[valid] - t_ns[valid]) / 1e3)


def array_report(
    conn: sqlite3.Connection, tracker: str, array: str, burn_in: int
) -> tuple[Json, dict[str, StreamData]]:
    """The JSON-ready report of one array, and its streams (for the plots)."""
    streams = {
        s: read_stream(conn, s, tracker, array, _progress(s, tracker, array))
        for s in ("raw", "truth", "filtered")
    }
    raw, truth, filtered = streams["raw"], streams["truth"], streams["filtered"]
    gaps = analysis.seq_gaps(raw.seq)
    rejected = analysis.unanswered(raw.seq, filtered.seq) if filtered.n_frames else None
    alert_rows = read_alerts(conn, tracker, array)
    episodes = analysis.alert_episodes(
        [
            analysis.AlertEvent(a.kind, a.fiducial, a.seq, a.t_ns, a.active, a.severity, a.value)
            for a in alert_rows
        ]
    )
    latency = {"filtered_publish": _latency_us(filtered.t_ns, filtered.t_pub_ns)}
    for name, data in streams.items():
        latency[f"recv_{name}"] = _latency_us(data.t_ns, data.recv_ns)
    latency["recv_alerts"] = analysis.percentiles(
        np.array([(a.recv_ns - a.t_ns) / 1e3 for a in alert_rows], dtype=np.float64)
    )
    table: Json | None = None
    if truth.n_frames and raw.n_frames and filtered.n_frames:
        seq, raw_mm, filt_mm, truth_mm = aligned(truth, raw, filtered, burn_in)
        cells = analysis.error_table(raw_mm, filt_mm, truth_mm)
        table = {
            "frames_matched": int(seq.size),
            "fiducials": [
                {"id": int(fid), **{ax: vars(c) for ax, c in zip(analysis.AXES, row, strict=True)}}
                for fid, row in zip(truth.ids, cells, strict=True)
            ],
            "mean": {
                key: analysis.mean_over_fiducials(cells, key) for key in ("raw_mse", "filtered_mse")
            },
        }
    report = {
        "tracker": tracker,
        "array": array,
        "frames": frame_counts(conn, tracker, array),
        "rejections": {
            "count": None if rejected is None else int(rejected.size),
            "first_seqs": [] if rejected is None else [int(s) for s in rejected[:20]],
        },
        "seq_gaps": {
            "missing": sum(b - a + 1 for a, b in gaps),
            "gaps": [list(g) for g in gaps[:50]],
            "gap_count": len(gaps),
        },
        "alerts": {
            "raised": sum(1 for e in episodes if e.raised_seq is not None),
            "active_at_end": sum(1 for e in episodes if e.cleared_seq is None),
            "episodes": [
                {**vars(e), "duration_s": e.duration_s, "duration_frames": e.duration_frames}
                for e in episodes
            ],
        },
        "latency_us": latency,
        "paper_table": table,
    }
    return report, streams


def noise_report(conn: sqlite3.Connection, tracker: str, array: str) -> Json | None:
    """The noise estimate of one array's raw stream, or None without enough raw frames."""
    raw = read_stream(conn, "raw", tracker, array, _progress("raw", tracker, array))
    try:
        est = analysis.estimate_noise(raw.xyz_mm)
    except ValueError:
        return None
    r = est.recommended_r_mm2
    return {
        "tracker": tracker,
        "array": array,
        "frames": raw.n_frames,
        "r_mm2": [float(v) for v in est.var_mm2],
        "r_ci95_mm2": est.ci95_mm2.tolist(),
        "std_mm": [float(v) for v in est.std_mm],
        "dof": [int(k) for k in est.dof],
        "diff_r_mm2": [float(v) for v in est.diff_var_mm2],
        "drift_mm": [float(v) for v in est.drift_mm],
        "drift_limit_mm": [float(v) for v in est.drift_limit_mm],
        "still": est.still,
        "recommended_r_mm2": [float(v) for v in r],
        "yaml": "filter:\n  r_mm2: [" + ", ".join(f"{v:.4g}" for v in r) + "]\n",
    }


def _finite_or_none(value: Any) -> Any:
    """JSON has no NaN: turn every non-finite float into null."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite_or_none(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite_or_none(v) for v in value]
    return value


def _num(value: float | None, fmt: str) -> str:
    return "-" if value is None or not math.isfinite(value) else format(value, fmt)


def _axes3(values: list[float] | None) -> str:
    return "-" if values is None else "/".join(_num(v, ".1e") for v in values)


def render_report(doc: Json) -> str:
    """The report as text: one summary line per array, then each array's detail."""
    lines = [f"kf-report {doc['file']}  (burn-in {doc['burn_in']} frames)", "", "Summary"]
    lines.append(
        f"  {'tracker/array':<20} {'raw':>7} {'truth':>7} {'filt':>7} {'alerts':>6} "
        f"{'rejected':>8} {'missing':>7} {'p50/p99 µs':>13}  MSE raw x/y/z → filtered x/y/z (mm²)"
    )
    for r in doc["arrays"]:
        f, lat, tab = r["frames"], r["latency_us"]["filtered_publish"], r["paper_table"]
        mse = (
            "-"
            if tab is None or tab["mean"] is None
            else (f"{_axes3(tab['mean']['raw_mse'])} → {_axes3(tab['mean']['filtered_mse'])}")
        )
        rejected = r["rejections"]["count"]
        lines.append(
            f"  {r['tracker'] + '/' + r['array']:<20} {f['raw']:>7} {f['truth']:>7} "
            f"{f['filtered']:>7} {f['alerts']:>6} {'-' if rejected is None else rejected:>8} "
            f"{r['seq_gaps']['missing']:>7} "
            f"{_num(lat['p50'], '.0f') + '/' + _num(lat['p99'], '.0f'):>13}  {mse}"
        )
    if any(doc["undecodable"].values()):
        lines.append(f"  undecodable messages: {doc['undecodable']}")
    for r in doc["arrays"]:
        lines += ["", f"{r['tracker']}/{r['array']}", *_detail(r)]
    return "\n".join(lines)


def _detail(r: Json) -> list[str]:
    f = r["frames"]
    out = [
        f"  frames: raw {f['raw']}, truth {f['truth']}, filtered {f['filtered']}, "
        f"alerts {f['alerts']}"
    ]
    rej = r["rejections"]
    if rej["count"] is not None:
        first = f" (first seqs: {rej['first_seqs']})" if rej["count"] else ""
        out.append(f"  rejections seen (raw with no filtered): {rej['count']}{first}")
    gaps = r["seq_gaps"]
    out.append(
        f"  seq gaps in raw: {gaps['missing']} missing in {gaps['gap_count']} gaps"
        + (f", first {gaps['gaps'][:5]}" if gaps["gaps"] else "")
    )
    tab = r["paper_table"]
    if tab is not None:
        out.append(f"  paper table ({tab['frames_matched']} frames matched by seq, mm²):")
        out.append(
            f"    {'fid':>4} {'axis':>4} {'raw MSE':>9} {'KF MSE':>9} {'raw var':>9} "
            f"{'KF var':>9} {'ratio':>7} {'n':>6}"
        )
        for row in tab["fiducials"]:
            for ax in analysis.AXES:
                c = row[ax]
                out.append(
                    f"    {row['id']:>4} {ax:>4} {_num(c['raw_mse'], '.2e'):>9} "
                    f"{_num(c['filtered_mse'], '.2e'):>9} {_num(c['raw_error_var'], '.2e'):>9} "
                    f"{_num(c['filtered_error_var'], '.2e'):>9} {_num(c['ratio'], '.1f'):>7} "
                    f"{c['n']:>6}"
                )
    al = r["alerts"]
    out.append(f"  alerts: {al['raised']} raised, {al['active_at_end']} still active at the end")
    for e in al["episodes"]:
        where = "array" if e["fiducial"] is None else f"fiducial {e['fiducial']}"
        raised = "before start" if e["raised_seq"] is None else f"seq {e['raised_seq']}"
        cleared = "still active" if e["cleared_seq"] is None else f"seq {e['cleared_seq']}"
        took = (
            ""
            if e["duration_s"] is None
            else (f", {e['duration_s']:.3f} s / {e['duration_frames']} frames")
        )
        out.append(f"    {e['kind']:<9} {where:<12} raised {raised}, cleared {cleared}{took}")
    out.append(f"  latency (µs): {'n':>8} {'p50':>9} {'p90':>9} {'p99':>9} {'max':>9}")
    for name, p in r["latency_us"].items():
        if p["n"]:
            out.append(
                f"    {name:<18} {p['n']:>8} {_num(p['p50'], '.1f'):>9} {_num(p['p90'], '.1f'):>9}"
                f" {_num(p['p99'], '.1f'):>9} {_num(p['max'], '.1f'):>9}"
            )
    return out


def render_noise(doc: Json) -> str:
    """The noise estimates as text, each ending with the YAML snippet to paste."""
    if not doc["noise"]:
        return "kf-report: no array has enough raw frames to estimate the noise"
    lines: list[str] = []
    for n in doc["noise"]:
        lines.append(f"{n['tracker']}/{n['array']}: {n['frames']} raw frames")
        for a, ax in enumerate(analysis.AXES):
            lo, hi = n["r_ci95_mm2"][a]
            lines.append(
                f"  {ax}: R = {n['r_mm2'][a]:.4g} mm² (95 % interval {lo:.4g} to {hi:.4g}), "
                f"σ = {n['std_mm'][a]:.4f} mm; frame-to-frame estimate {n['diff_r_mm2'][a]:.4g}"
                f"; drift {n['drift_mm'][a]:.3f} mm (limit {n['drift_limit_mm'][a]:.3f})"
            )
        if not n["still"]:
            lines.append(
                "  WARNING: the array was not still (drift larger than the noise); the about-"
                "the-mean variance is inflated, so the snippet uses the frame-to-frame estimate"
            )
        lines += ["  paste into the config:", *("    " + y for y in n["yaml"].splitlines()), ""]
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``kf-report``."""
    parser = argparse.ArgumentParser(
        prog="kf-report", description="Analyse a kf-record recording (SQLite)."
    )
    parser.add_argument("db", type=Path, metavar="FILE.db", help="recording made by kf-record")
    parser.add_argument("--tracker", help="only this tracker")
    parser.add_argument("--array", help="only this array")
    parser.add_argument("--json", action="store_true", help="machine-readable JSON on stdout")
    parser.add_argument("--plots", type=Path, metavar="DIR", help="write PNG figures to DIR")
    parser.add_argument(
        "--burn-in", type=int, default=100, metavar="N", help="frames left out of MSE (default 100)"
    )
    parser.add_argument(
        "--estimate-noise",
        action="store_true",
        help="estimate R per axis from a still recording's raw stream and print the YAML",
    )
    return parser


def main(argv: list[str] | None = None) -> int:
    """0 on success, 2 on bad use (no such file, not a recording, no matplotlib)."""
    args = build_parser().parse_args(argv)
    if args.plots is not None and importlib.util.find_spec("matplotlib") is None:
        print(
            "kf-report: --plots needs matplotlib: pip install 'kf-service[plots]'", file=sys.stderr
        )
        return 2
    if args.burn_in < 0:
        print("kf-report: --burn-in must be >= 0", file=sys.stderr)
        return 2
    try:
        conn = open_for_reading(args.db)
    except RecordingError as exc:
        print(f"kf-report: {exc}", file=sys.stderr)
        return 2
    with conn:
        chosen = [
            (t, a) for t, a in arrays(conn) if args.tracker in (None, t) and args.array in (None, a)
        ]
        head = {"file": str(args.db), "meta": meta(conn), "undecodable": undecodable_counts(conn)}
        if args.estimate_noise:
            found = [n for t, a in chosen if (n := noise_report(conn, t, a)) is not None]
            doc = {**head, "noise": found}
            print(json.dumps(_finite_or_none(doc), indent=2) if args.json else render_noise(doc))
            return 0 if found else 1
        reports = []
        for tracker, array in chosen:
            report, streams = array_report(conn, tracker, array, args.burn_in)
            reports.append(report)
            if args.plots is not None:
                from .plots import write_plots

                for path in write_plots(args.plots, report, streams, args.burn_in):
                    print(f"kf-report: wrote {path}", file=sys.stderr)
    doc = {**head, "burn_in": args.burn_in, "arrays": reports}
    print(json.dumps(_finite_or_none(doc), indent=2) if args.json else render_report(doc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
