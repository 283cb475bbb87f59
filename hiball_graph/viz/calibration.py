"""Plots, rerun recording and PLY export of a ceiling calibration (docs/system.md: calibration; all viz code here).

- ``plot_residual_histogram``: whitened residuals (u and v) of the used sightings vs N(0, 1).
- ``plot_per_view_rms``: RMS residual per view, µrad.
- ``plot_led_sigma_map``: the LEDs over the ceiling coloured by σz (mm, ceiling frame).
- ``plot_truth_error_map``: shape error vs truth (after a rigid fit), mm, when truth exists.
- ``plot_cost``: cost per iteration (log scale).
- ``write_rrd``: rerun 0.41 recording (own ``RecordingStream``, no global state): nominal and
  calibrated ceilings (Points3D, radii = 3σ), poses (Transform3D + Points3D), residual vectors per
  sighting (Arrows3D at the LED, magnified), cost per iteration (Scalars on an "iteration"
  timeline).
- ``write_ply``: calibrated ceiling as a point cloud via open3d (colour = σz).
Inputs in SI; plots label positions in m and errors in mm.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from hiball_graph.fileio import atomic_write_bytes


def _save(fig: Figure, path: str | Path) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    atomic_write_bytes(Path(path), buf.getvalue())
    return Path(path)


def plot_residual_histogram(whitened: np.ndarray, path: str | Path) -> Path:
    fig = Figure(figsize=(7, 4))
    ax = fig.subplots()
    w = whitened[np.all(np.isfinite(whitened), axis=1)]
    bins = np.linspace(-5, 5, 81)
    ax.hist(w[:, 0], bins=bins, density=True, alpha=0.5, label="u")
    ax.hist(w[:, 1], bins=bins, density=True, alpha=0.5, label="v")
    x = np.linspace(-5, 5, 400)
    ax.plot(x, np.exp(-0.5 * x**2) / np.sqrt(2 * np.pi), "k-", lw=1, label="N(0, 1)")
    ax.set_xlabel("whitened residual (residual / sigma)")
    ax.set_ylabel("density")
    ax.set_title(f"{len(w)} sightings, RMS {np.sqrt(np.mean(w**2)):.3f}")
    ax.legend()
    return _save(fig, path)


def plot_per_view_rms(per_view: list[dict], path: str | Path) -> Path:
    fig = Figure(figsize=(9, 4))
    ax = fig.subplots()
    v = [d["view"] for d in per_view]
    r = [d["rms_urad"] or 0.0 for d in per_view]
    ax.bar(v, r, color=["C0" if x < 6 else "C1" for x in v])
    ax.set_xlabel("view (0-5 primary, 6-25 secondary)")
    ax.set_ylabel("RMS residual (µrad)")
    ax.set_xticks(v)
    return _save(fig, path)


def plot_led_sigma_map(leds: np.ndarray, sigma: np.ndarray, seen: np.ndarray, path) -> Path:
    fig = Figure(figsize=(8, 7))
    ax = fig.subplots()
    sc = ax.scatter(leds[seen, 0], leds[seen, 1], c=1e3 * sigma[seen, 2], s=6, cmap="viridis")
    ax.scatter(leds[~seen, 0], leds[~seen, 1], c="r", marker="x", s=10, label="unseen")
    fig.colorbar(sc, ax=ax, label="σz (mm, ceiling frame)")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal")
    if (~seen).any():
        ax.legend(loc="upper right")
    return _save(fig, path)


def plot_truth_error_map(leds: np.ndarray, errors: np.ndarray, seen: np.ndarray, path) -> Path:
    fig = Figure(figsize=(8, 7))
    ax = fig.subplots()
    e = 1e3 * np.linalg.norm(errors[seen], axis=1)
    sc = ax.scatter(leds[seen, 0], leds[seen, 1], c=e, s=6, cmap="magma", vmax=np.percentile(e, 99))
    fig.colorbar(sc, ax=ax, label="|error| after rigid fit (mm)")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal")
    ax.set_title(f"shape error vs truth: RMS {np.sqrt(np.mean(e**2)):.3f} mm, max {e.max():.3f} mm")
    return _save(fig, path)


def plot_cost(history: list[tuple[int, int, float]], path) -> Path:
    fig = Figure(figsize=(7, 4))
    ax = fig.subplots()
    ax.semilogy(np.arange(len(history)), [c for _, _, c in history], "o-")
    ax.set_xlabel("iteration (all passes)")
    ax.set_ylabel("cost ½Σ‖whitened‖²")
    return _save(fig, path)


def write_rrd(
    path: str | Path,
    nominal: np.ndarray,
    leds: np.ndarray,
    sigma: np.ndarray,
    seen: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    residual_led_ids: np.ndarray,
    residual_vectors_W: np.ndarray,
    costs: list[float],
    magnify: float = 200.0,
) -> Path:
    """Rerun recording of a calibration (see module docstring). ``residual_vectors_W`` (N, 3):
    per-sighting residual displacement at the LED (m), drawn ``magnify`` times longer."""
    import rerun as rr

    rec = rr.RecordingStream("hiball-calibration")
    tmp = Path(path).with_name(f".{Path(path).name}.tmp")
    rec.save(str(tmp))
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rec.log(
        "world/leds/nominal", rr.Points3D(nominal, radii=0.004, colors=[150, 150, 150]), static=True
    )
    s = np.max(sigma, axis=1)
    rel = np.clip(s / max(np.percentile(s[seen], 95), 1e-12), 0, 1) if seen.any() else s * 0
    colors = np.stack([255 * rel, 255 * (1 - rel), np.full_like(rel, 80)], axis=1).astype(np.uint8)
    colors[~seen] = [255, 0, 0]
    rec.log(
        "world/leds/calibrated",
        rr.Points3D(leds, radii=np.clip(3 * s, 0.002, 0.02), colors=colors),
        static=True,
    )
    rec.log(
        "world/poses/origins",
        rr.Points3D(t, radii=0.01, colors=[60, 120, 255]),
        static=True,
    )
    for i in range(len(t)):
        rec.log(
            f"world/poses/pose_{i:04d}",
            rr.Transform3D(translation=t[i], mat3x3=R[i]),
            static=True,
        )
    if len(residual_led_ids):
        rec.log(
            "world/residuals",
            rr.Arrows3D(
                origins=leds[residual_led_ids],
                vectors=magnify * residual_vectors_W,
                colors=[255, 200, 0],
            ),
            static=True,
        )
    rec.send_columns(
        "plots/cost",
        indexes=[rr.TimeColumn("iteration", sequence=np.arange(len(costs)))],
        columns=rr.Scalars.columns(scalars=np.asarray(costs, dtype=float)),
    )
    rec.flush()
    rec.disconnect()
    tmp.replace(path)
    return Path(path)


def write_ply(path: str | Path, leds: np.ndarray, sigma: np.ndarray) -> Path:
    """Point cloud of the calibrated LEDs (m), grey level = relative σz, via open3d."""
    import open3d as o3d

    pc = o3d.geometry.PointCloud()
    pc.points = o3d.utility.Vector3dVector(np.asarray(leds, dtype=float))
    s = sigma[:, 2]
    g = np.clip(s / max(float(np.max(s)), 1e-12), 0, 1)
    pc.colors = o3d.utility.Vector3dVector(np.stack([g, 1 - g, np.zeros_like(g)], axis=1))
    tmp = Path(path).with_name(f".{Path(path).stem}.tmp.ply")
    if not o3d.io.write_point_cloud(str(tmp), pc, write_ascii=False):
        raise OSError(f"{path}: open3d could not write the PLY file")
    tmp.replace(path)
    return Path(path)
