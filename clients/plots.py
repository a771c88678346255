"""The report's figures (matplotlib, Agg backend): PNG files named after what they show.

Per array with truth: raw vs filtered vs truth per fiducial and axis like the paper's
figures (the last 200 samples and the whole run), squared error per fiducial; per array:
an alert timeline and a latency histogram. Imported only for ``kf-report --plots``.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only: no display, no GUI toolkit

import matplotlib.pyplot as plt
import numpy as np

from . import analysis
from .recording import StreamData

LAST_SAMPLES = 200


def _safe(name: str) -> str:
    """A file-name-safe version of a tracker or array name."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name)


def _save(fig: Any, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _time_s(stream: StreamData, t0_ns: int) -> np.ndarray:
    return (stream.t_ns - t0_ns) / 1e9


def _xyz_figure(
    streams: dict[str, StreamData], fid: int, title: str, first_t_ns: int | None
) -> Any:
    """Three stacked axes (x, y, z): raw dots, filtered line, truth dashed."""
    truth = streams["truth"]
    t0 = int(truth.t_ns[0])
    fig, axes = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    for name, style in (("raw", "."), ("filtered", "-"), ("truth", "--")):
        data = streams[name]
        cols = np.flatnonzero(data.ids == fid)
        if not cols.size or not data.n_frames:
            continue
        keep = data.t_ns >= (first_t_ns if first_t_ns is not None else data.t_ns[0])
        t = _time_s(data, t0)[keep]
        for a, ax in enumerate(axes):
            kwargs: dict[str, Any] = {"label": name, "lw": 1.2 if name != "raw" else 0}
            if name == "raw":
                kwargs.update(ms=3, alpha=0.6)
            ax.plot(t, data.xyz_mm[keep, cols[0], a], style, **kwargs)
    for a, ax in enumerate(axes):
        ax.set_ylabel(f"{analysis.AXES[a]} (mm)")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    axes[0].set_title(title)
    axes[-1].set_xlabel("time since first truth frame (s)")
    return fig


def write_plots(
    outdir: Path, report: dict[str, Any], streams: dict[str, StreamData], burn_in: int
) -> list[Path]:
    """Write one array's figures into ``outdir`` (created if needed); return their paths."""
    outdir.mkdir(parents=True, exist_ok=True)
    stem = f"{_safe(report['tracker'])}-{_safe(report['array'])}"
    written: list[Path] = []
    truth = streams["truth"]
    if truth.n_frames and streams["raw"].n_frames:
        for fid in truth.ids:
            for span, first in (("whole", None), (f"last{LAST_SAMPLES}", -LAST_SAMPLES)):
                first_t = None if first is None else int(truth.t_ns[max(first, -truth.n_frames)])
                title = (
                    f"{report['tracker']}/{report['array']} fiducial {fid}: raw, filtered, truth"
                )
                fig = _xyz_figure(streams, int(fid), f"{title} ({span})", first_t)
                written.append(_save(fig, outdir / f"{stem}-fiducial{fid}-xyz-{span}.png"))
        written.append(_squared_error(outdir / f"{stem}-squared-error.png", streams, burn_in))
    written.append(_alert_timeline(outdir / f"{stem}-alerts.png", report, truth, streams))
    written.append(_latency_histogram(outdir / f"{stem}-latency.png", report, streams))
    return written


def _squared_error(path: Path, streams: dict[str, StreamData], burn_in: int) -> Path:
    truth = streams["truth"]
    n = truth.ids.size
    fig, axes = plt.subplots(n, 1, figsize=(9, 2.2 * n + 1), sharex=True, squeeze=False)
    t0 = int(truth.t_ns[0])
    for name in ("raw", "filtered"):
        data = streams[name]
        it, idata = analysis.match_by_seq(truth.seq, data.seq)
        t = _time_s(truth, t0)[it]
        for c, fid in enumerate(truth.ids):
            cols = np.flatnonzero(data.ids == fid)
            if not cols.size:
                continue
            err = data.xyz_mm[idata, cols[0]] - truth.xyz_mm[it, c]
            axes[c, 0].semilogy(t, np.sum(err * err, axis=1), lw=0.8, label=f"{name} |e|²")
    if truth.n_frames > burn_in:
        for ax in axes[:, 0]:
            ax.axvline(_time_s(truth, t0)[burn_in], color="grey", ls=":", label="end of burn-in")
    for c, fid in enumerate(truth.ids):
        axes[c, 0].set_ylabel(f"fiducial {fid}\n(mm²)")
        axes[c, 0].grid(alpha=0.3)
    axes[0, 0].legend(loc="upper right", fontsize=8)
    axes[0, 0].set_title("squared 3D error against truth")
    axes[-1, 0].set_xlabel("time since first truth frame (s)")
    return _save(fig, path)


def _alert_timeline(
    path: Path, report: dict[str, Any], truth: StreamData, streams: dict[str, StreamData]
) -> Path:
    episodes = report["alerts"]["episodes"]
    reference = streams["raw"] if streams["raw"].n_frames else truth
    t0 = int(reference.t_ns[0]) if reference.n_frames else 0
    t_end = (int(reference.t_ns[-1]) - t0) / 1e9 if reference.n_frames else 1.0
    fig, ax = plt.subplots(figsize=(9, 3))
    lanes: dict[str, int] = {}
    for e in episodes:
        lane = f"{e['kind']} " + ("array" if e["fiducial"] is None else f"#{e['fiducial']}")
        y = lanes.setdefault(lane, len(lanes))
        start = 0.0 if e["raised_t_ns"] is None else (e["raised_t_ns"] - t0) / 1e9
        end = t_end if e["cleared_t_ns"] is None else (e["cleared_t_ns"] - t0) / 1e9
        ax.broken_barh([(start, max(end - start, 1e-3))], (y - 0.4, 0.8), color=f"C{y % 10}")
        if e["cleared_t_ns"] is None:  # a bar that may be too short to see: say so
            ax.plot([start], [y], marker=">", color=f"C{y % 10}", ms=8)
            ax.annotate("still active", (start, y), xytext=(6, 8), textcoords="offset points")
    ax.set_yticks(range(len(lanes)), list(lanes))
    ax.set_xlim(0, max(t_end, 1e-3) * 1.05)
    ax.set_xlabel("time since first frame (s)")
    ax.set_title(f"{report['tracker']}/{report['array']} alerts (raise → clear)")
    if not lanes:
        ax.text(0.5, 0.5, "no alerts", transform=ax.transAxes, ha="center", va="center")
    return _save(fig, path)


def _latency_histogram(path: Path, report: dict[str, Any], streams: dict[str, StreamData]) -> Path:
    fig, ax = plt.subplots(figsize=(8, 4))
    filtered = streams["filtered"]
    series = {
        "filtered t_pub − t": (filtered.t_pub_ns - filtered.t_ns)[filtered.t_pub_ns >= 0] / 1e3
    }
    for name, data in streams.items():
        series[f"{name} recv − t"] = (data.recv_ns - data.t_ns) / 1e3
    drawn = [(label, v) for label, v in series.items() if v.size]
    for label, values in drawn:
        ax.hist(values, bins=60, histtype="step", label=f"{label} (n={values.size})")
    ax.set_xlabel("latency (µs)")
    ax.set_ylabel("frames")
    if drawn:
        ax.set_yscale("log")
        ax.legend(fontsize=8)
    else:
        ax.text(0.5, 0.5, "no timed frames", transform=ax.transAxes, ha="center", va="center")
    ax.set_title(f"{report['tracker']}/{report['array']} latency")
    return _save(fig, path)
