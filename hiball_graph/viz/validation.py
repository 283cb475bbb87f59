"""Plots of the validation and map comparison reports (matplotlib, PNG; docs/system.md: validation).

- ``plot_bar_errors``: histogram of the bar metric's translation errors |known − estimated|
  (thesis §4.2.4), with the max, the RMS and the requirement of thesis table 1.1 (0.5 mm).
- ``plot_pose_error_map``: the poses' (x, y) over the ceiling's LEDs, coloured by position error.
- ``plot_map_differences``: per-LED difference vectors (x, y components) of two maps after
  alignment, coloured by |difference|, over the LED (x, y).

Inputs in SI units (m, rad); the axes are labelled in m (positions) and mm (errors). The Agg
canvas of a bare ``matplotlib.figure.Figure`` is used (no pyplot, no global backend state), so no
display is needed.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from hiball_graph.bar import REQUIREMENT_POSITION_M, BarMetric
from hiball_graph.compare import MapDifferences
from hiball_graph.fileio import atomic_write_bytes

__all__ = ["plot_bar_errors", "plot_map_differences", "plot_pose_error_map"]


def _save(fig, path: str | Path) -> Path:
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120, bbox_inches="tight")
    atomic_write_bytes(Path(path), buf.getvalue())
    return Path(path)


def plot_bar_errors(metric: BarMetric, path: str | Path, title: str = "") -> Path:
    """Histogram of the bar translation errors (mm) and per-axis orientation errors (deg)."""
    fig = Figure(figsize=(11, 4))
    ax1, ax2 = fig.subplots(1, 2)
    err = metric.error_m * 1e3
    if err.size:
        ax1.hist(err, bins=min(50, max(10, err.size // 5)), color="tab:blue", alpha=0.8)
        tr = metric.translation
        ax1.axvline(tr["max"] * 1e3, color="tab:red", label=f"max {tr['max'] * 1e3:.3f} mm")
        ax1.axvline(tr["rms"] * 1e3, color="tab:green", label=f"RMS {tr['rms'] * 1e3:.3f} mm")
        if tr["max"] > 0.3 * REQUIREMENT_POSITION_M:
            ax1.axvline(
                REQUIREMENT_POSITION_M * 1e3, color="k", ls="--", label="requirement 0.5 mm"
            )
        ax1.legend()
        rot = np.degrees(metric.rotation_rad)
        for k, (name, colour) in enumerate(zip("xyz", ("tab:red", "tab:green", "tab:blue"))):
            ax2.hist(rot[:, k], bins=30, histtype="step", color=colour, label=f"about {name} (W)")
        ax2.legend()
    ax1.set_xlabel("|known − estimated distance| (mm)")
    ax1.set_ylabel("station pairs")
    ax1.set_title(title or f"bar metric: {metric.n_pairs} station pairs")
    ax2.set_xlabel("relative rotation between stations (deg)")
    ax2.set_title("orientation (meaningful only with a perfect bar)")
    return _save(fig, path)


def plot_pose_error_map(
    t_xy: np.ndarray,
    error_m: np.ndarray,
    leds_xy: np.ndarray | None,
    path: str | Path,
    title: str = "position error vs truth",
    failed_xy: np.ndarray | None = None,
) -> Path:
    """Poses at t_xy (P, 2) m coloured by error_m (P,) (shown in mm), LEDs (M, 2) in grey."""
    fig = Figure(figsize=(7, 6))
    ax = fig.subplots()
    if leds_xy is not None and len(leds_xy):
        ax.scatter(leds_xy[:, 0], leds_xy[:, 1], s=1, c="0.8", label="LEDs")
    sc = ax.scatter(t_xy[:, 0], t_xy[:, 1], c=np.asarray(error_m) * 1e3, s=12, cmap="viridis")
    fig.colorbar(sc, ax=ax, label="|position error| (mm)")
    if failed_xy is not None and len(failed_xy):
        ax.scatter(failed_xy[:, 0], failed_xy[:, 1], marker="x", c="tab:red", label="failed")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, W)")
    ax.set_ylabel("y (m, W)")
    ax.set_title(title)
    ax.legend(loc="upper right", fontsize=8)
    return _save(fig, path)


def plot_map_differences(
    diff: MapDifferences, xy: np.ndarray, path: str | Path, title: str = ""
) -> Path:
    """Difference vectors (x, y) after alignment at the LED positions xy (N, 2) m, coloured by
    the full |difference| (mm); arrows scaled so the largest is about 3 LED pitches long."""
    fig = Figure(figsize=(8, 7))
    ax = fig.subplots()
    norm_mm = diff.aligned_norm * 1e3
    d = diff.aligned[:, :2]
    biggest = float(np.max(np.linalg.norm(d, axis=1), initial=0.0))
    span = float(np.max(np.ptp(xy, axis=0))) if len(xy) else 1.0
    scale = 0.03 * span / biggest if biggest > 0 else 1.0
    sc = ax.scatter(xy[:, 0], xy[:, 1], c=norm_mm, s=6, cmap="magma_r")
    ax.quiver(
        xy[:, 0],
        xy[:, 1],
        d[:, 0] * scale,
        d[:, 1] * scale,
        norm_mm,
        cmap="magma_r",
        angles="xy",
        scale_units="xy",
        scale=1.0,
        width=0.002,
    )
    fig.colorbar(sc, ax=ax, label="|difference| after rigid alignment (mm)")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(
        title
        or f"map differences: RMS {diff.rms * 1e3:.3f} mm, max {diff.max * 1e3:.3f} mm "
        f"(arrows x{scale:.0f})"
    )
    return _save(fig, path)
