"""Plots and rerun recording of a tracking run (all tracking visualization lives here).

- ``plot_errors``: position (mm) and orientation (deg) error vs time, with the tracker's reported
  1-sigma (PNG);
- ``plot_latency``: histogram of the per-sighting processing time (ms, log scale) (PNG);
- ``write_rrd``: rerun 0.41 recording — the map (static), the estimated trajectory and, with
  truth, the true one (line strips, static), the head pose on the timeline ``time`` (duration,
  s), and per-sighting series sent as columns: innovation chi-square, latency (ms), and errors
  when truth is given. Written to a temporary sibling and renamed (never a half file).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["plot_errors", "plot_latency", "write_rrd"]


def plot_errors(
    path: str | Path,
    t: np.ndarray,
    e_pos_m: np.ndarray,
    e_rot_rad: np.ndarray,
    sigma_p: np.ndarray | None = None,
    title: str = "",
) -> Path:
    """Error vs time (two panels) as a PNG."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(9, 5.5), constrained_layout=True)
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    ax1.plot(t, e_pos_m * 1e3, lw=0.6, label="|p error|")
    if sigma_p is not None and len(sigma_p):
        ax1.plot(
            t,
            np.linalg.norm(sigma_p, axis=1) * 1e3,
            lw=0.6,
            alpha=0.8,
            label="reported 1-sigma (norm)",
        )
    ax1.set_ylabel("position error (mm)")
    ax1.legend(loc="upper right")
    ax1.grid(alpha=0.3)
    ax2.plot(t, np.degrees(e_rot_rad), lw=0.6, color="C2")
    ax2.set_ylabel("orientation error (deg)")
    ax2.set_xlabel("time (s)")
    ax2.grid(alpha=0.3)
    if title:
        ax1.set_title(title)
    fig.savefig(path, dpi=110)
    return Path(path)


def plot_latency(path: str | Path, latency_s: np.ndarray, title: str = "") -> Path:
    """Histogram of per-sighting latency (ms) with p50/p99 marks, as a PNG."""
    from matplotlib.figure import Figure

    ms = np.asarray(latency_s) * 1e3
    fig = Figure(figsize=(7, 4), constrained_layout=True)
    ax = fig.subplots()
    lo = max(ms.min(), 1e-4) if len(ms) else 1e-4
    hi = max(ms.max(), lo * 10) if len(ms) else 1.0
    ax.hist(ms, bins=np.logspace(np.log10(lo), np.log10(hi), 80))
    ax.set_xscale("log")
    ax.set_yscale("log")
    for q, c in ((50, "k"), (99, "r")):
        if len(ms):
            v = np.percentile(ms, q)
            ax.axvline(v, color=c, ls="--", lw=1, label=f"p{q} = {v:.3f} ms")
    ax.set_xlabel("latency per sighting (ms)")
    ax.set_ylabel("sightings")
    ax.legend()
    if title:
        ax.set_title(title)
    fig.savefig(path, dpi=110)
    return Path(path)


def write_rrd(
    path: str | Path,
    leds_W: np.ndarray,
    t: np.ndarray,
    R: np.ndarray,
    p: np.ndarray,
    t_sighting: np.ndarray,
    d2: np.ndarray,
    latency_s: np.ndarray,
    truth_p: np.ndarray | None = None,
    e_pos_m: np.ndarray | None = None,
    e_rot_rad: np.ndarray | None = None,
    max_poses: int = 2000,
) -> Path:
    """Rerun recording of a tracking run (module docstring). Head poses on the timeline are
    decimated to at most ``max_poses``; the series are complete."""
    import rerun as rr

    rec = rr.RecordingStream("hiball-track")
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    rec.save(str(tmp))
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rec.log("world/leds", rr.Points3D(leds_W, radii=0.004, colors=[150, 150, 150]), static=True)
    if len(p):
        rec.log(
            "world/trajectory/estimated",
            rr.LineStrips3D([p], colors=[[60, 120, 255]], radii=0.001),
            static=True,
        )
    if truth_p is not None and len(truth_p):
        rec.log(
            "world/trajectory/true",
            rr.LineStrips3D([truth_p], colors=[[255, 160, 0]], radii=0.001),
            static=True,
        )
    step = max(1, len(t) // max_poses)
    for i in range(0, len(t), step):
        rec.set_time("time", duration=float(t[i]))
        rec.log("world/head", rr.Transform3D(translation=p[i], mat3x3=R[i]))
    if len(t_sighting):
        idx = [rr.TimeColumn("time", duration=np.asarray(t_sighting, float))]
        rec.send_columns(
            "plots/innovation_chi2",
            indexes=idx,
            columns=rr.Scalars.columns(scalars=np.nan_to_num(d2, nan=0.0)),
        )
        rec.send_columns(
            "plots/latency_ms",
            indexes=idx,
            columns=rr.Scalars.columns(scalars=np.asarray(latency_s) * 1e3),
        )
    if e_pos_m is not None and len(t):
        idx = [rr.TimeColumn("time", duration=np.asarray(t, float))]
        rec.send_columns(
            "plots/error_pos_mm", indexes=idx, columns=rr.Scalars.columns(scalars=e_pos_m * 1e3)
        )
        rec.send_columns(
            "plots/error_rot_deg",
            indexes=idx,
            columns=rr.Scalars.columns(scalars=np.degrees(e_rot_rad)),
        )
    rec.flush()
    rec.disconnect()
    tmp.replace(path)
    return path
