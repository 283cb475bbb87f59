"""Plot of a campaign plan: predicted per-LED depth uncertainty and the bar positions (docs/system.md: calibration).

A bare ``matplotlib.figure.Figure`` (no pyplot, no global backend state); written atomically.
"""

from __future__ import annotations

import io
from pathlib import Path


def plot_plan(path: Path, layout, leds, sigma_z, placements, spacing, threshold, title) -> None:
    """PNG of predicted sigma_z (m, log colour scale in mm) over the LEDs, LEDs above
    ``threshold`` (m) circled in red, and the bars' stations (``placements``: rows of
    bar_position, x, y, yaw_rad, z) drawn in black."""
    import numpy as np
    from matplotlib.figure import Figure

    from hiball_graph.fileio import atomic_write_bytes
    from hiball_graph.planning import nominal_bar_poses

    fig = Figure(figsize=(8, 8))
    ax = fig.add_subplot(1, 1, 1)
    s = np.maximum(sigma_z * 1e3, 1e-4)
    sc = ax.scatter(
        leds[:, 0], leds[:, 1], c=np.log10(s), s=6, cmap="viridis", vmin=np.log10(0.005), vmax=0.5
    )
    bad = sigma_z > threshold
    ax.scatter(leds[bad, 0], leds[bad, 1], s=14, facecolors="none", edgecolors="red", lw=0.5)
    cbar = fig.colorbar(sc, ax=ax, shrink=0.8)
    cbar.set_label("predicted σ_z, log10(mm)")
    _, t = nominal_bar_poses(placements, spacing)
    for k, st in enumerate(t):
        ax.plot(st[:4, 0], st[:4, 1], "-o", color="black", ms=3, lw=1.5)
        ax.annotate(str(k), st[:4, :2].mean(axis=0), color="tab:red", fontsize=7, ha="center")
    ax.set_aspect("equal")
    ax.set_xlabel("x, m")
    ax.set_ylabel("y, m")
    ax.set_title(title, fontsize=9)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    atomic_write_bytes(path, buf.getvalue())
