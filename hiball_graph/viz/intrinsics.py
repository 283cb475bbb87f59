"""Plots and rerun recording of the intrinsic calibration report (thesis §5.3, docs/system.md: intrinsics).

- ``plot_residual_fields``: one quiver panel per view (6 x 5 grid, 26 used) of the residuals
  predicted - measured (or, with tables, predicted - ideal) averaged in 12 x 12 bins over the sensor;
  arrows magnified (the scale is printed), colour = bin RMS in 1e-4 sensor units.
- ``write_rerun``: a .rrd file with the head model (lens centres, sensor axes), the goniometer LED
  positions in H coloured by residual, and the per-view RMS as series on a "view" timeline.

Inputs in SI units (m) and normalized sensor units. matplotlib via a bare ``Figure`` (Agg, no
pyplot state); all rerun calls live here (the API moves fast, docs/system.md: library notes).
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from hiball_graph.fileio import atomic_write_bytes
from hiball_graph.head import N_VIEWS, VIEWS, HeadModel

__all__ = ["plot_residual_fields", "write_rerun"]


def _save(fig: Figure, path: str | Path) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    atomic_write_bytes(Path(path), buf.getvalue())
    return Path(path)


def _binned(uv: np.ndarray, res: np.ndarray, bins: int = 12, limit: float = 0.8):
    edges = np.linspace(-limit, limit, bins + 1)
    iu = np.clip(np.digitize(uv[:, 0], edges) - 1, 0, bins - 1)
    iv = np.clip(np.digitize(uv[:, 1], edges) - 1, 0, bins - 1)
    idx = iv * bins + iu
    n = np.bincount(idx, minlength=bins * bins)
    mean = np.stack([np.bincount(idx, res[:, k], bins * bins) for k in range(2)], 1)
    sq = np.bincount(idx, np.sum(res**2, axis=1) / 2, bins * bins)
    ok = n > 0
    mean[ok] /= n[ok, None]
    rms = np.sqrt(np.where(ok, sq / np.maximum(n, 1), np.nan))
    centres = 0.5 * (edges[:-1] + edges[1:])
    cu, cv = np.meshgrid(centres, centres)
    return cu.ravel()[ok], cv.ravel()[ok], mean[ok], rms[ok]


def plot_residual_fields(
    views: np.ndarray,
    uv: np.ndarray,
    residual: np.ndarray,
    path: str | Path,
    title: str,
    limit: float = 0.8,
) -> Path:
    """Quiver of each view's binned residual field (see module docstring)."""
    fig = Figure(figsize=(15, 17))
    axes = fig.subplots(6, 5).ravel()
    peak = 0.0
    binned = []
    for v in range(N_VIEWS):
        m = views == v
        binned.append(_binned(uv[m], residual[m], limit=limit) if np.any(m) else None)
        if binned[-1] is not None and len(binned[-1][2]):
            peak = max(peak, float(np.max(np.linalg.norm(binned[-1][2], axis=1))))
    scale = 0.12 / peak if peak > 0 else 1.0  # longest arrow ~ one bin
    for v, ax in enumerate(axes):
        if v >= N_VIEWS:
            ax.set_visible(False)
            continue
        lens, sensor = VIEWS[v]
        b = binned[v]
        if b is not None and len(b[0]):
            cu, cv, mean, rms = b
            q = ax.quiver(
                cu,
                cv,
                mean[:, 0] * scale,
                mean[:, 1] * scale,
                rms * 1e4,
                angles="xy",
                scale_units="xy",
                scale=1.0,
                cmap="viridis",
            )
            fig.colorbar(q, ax=ax, fraction=0.046, pad=0.02)
            total = float(np.sqrt(np.mean(residual[views == v] ** 2)))
            ax.set_title(f"view {v} ({lens}→{sensor}) rms {total * 1e4:.2f}e-4", fontsize=9)
        else:
            ax.set_title(f"view {v} ({lens}→{sensor}): no data", fontsize=9)
        ax.set_xlim(-1, 1)
        ax.set_ylim(-1, 1)
        ax.set_aspect("equal")
        ax.tick_params(labelsize=7)
    fig.suptitle(
        f"{title}\narrows ×{scale:.0f} (binned mean residual), colour: bin RMS (1e-4 sensor units)",
        fontsize=12,
    )
    return _save(fig, path)


def write_rerun(
    head: HeadModel,
    led_positions_H: np.ndarray,
    residual: np.ndarray,
    per_view_rms: dict[str, np.ndarray],
    path: str | Path,
    max_points: int = 30000,
) -> Path:
    """Write a rerun recording (.rrd) of the calibrated head and its residuals."""
    import rerun as rr

    rec = rr.RecordingStream("hiball-intrinsics")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rec.save(str(path))
    rec.log(
        "head/lenses",
        rr.Points3D(head.lens_centres, radii=0.001, labels=[f"lens {k}" for k in range(6)]),
        static=True,
    )
    origins, vectors = [], []
    for s in range(6):
        R = head.sensor_rotations[s]
        for row in R:
            origins.append(np.zeros(3))
            vectors.append(0.01 * row)
    rec.log("head/sensor_axes", rr.Arrows3D(origins=origins, vectors=vectors), static=True)
    n = len(led_positions_H)
    idx = np.linspace(0, n - 1, min(n, max_points)).astype(np.int64)
    mag = np.linalg.norm(residual[idx], axis=1)
    t = np.clip(mag / max(np.percentile(mag, 99), 1e-12), 0, 1)
    colours = np.stack([255 * t, 80 * np.ones_like(t), 255 * (1 - t)], 1).astype(np.uint8)
    p = led_positions_H[idx]
    p = p / np.linalg.norm(p, axis=1, keepdims=True) * 0.1  # directions on a 10 cm sphere
    rec.log("goniometer/led_directions", rr.Points3D(p, colors=colours, radii=0.0004), static=True)
    for v in range(N_VIEWS):
        rec.set_time("view", sequence=v)
        for name, rms in per_view_rms.items():
            if np.isfinite(rms[v]):
                rec.log(f"plots/rms_per_view/{name}", rr.Scalars(float(rms[v]) * 1e4))
    rec.flush()
    return path
