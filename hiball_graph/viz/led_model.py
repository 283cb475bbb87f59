"""The figure of the non-point LED tests (docs/led_model.md): residual against the in-plane
viewing direction.

``plot_nonpoint_residuals``: for every used sighting, x = sin of the angle between the LED's axis
and the direction toward the lens (the length of the in-plane viewing direction), y = the whitened
residual's component along d uv / d k, the direction in which a non-point coefficient moves the
sighting on its sensor (dimensionless, sigma units). Binned means with their standard errors;
point LEDs (or a right model) give a flat zero; an unmodelled coefficient gives a curve, which
the score test's one-step estimate predicts (drawn when there is one: the part of d uv / d k
that the LEDs and poses cannot absorb, times k_hat).
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from hiball_graph.fileio import atomic_write_bytes

__all__ = ["binned", "plot_nonpoint_residuals"]


def binned(x: np.ndarray, y: np.ndarray, n_bins: int = 12) -> tuple[np.ndarray, ...]:
    """(bin centres, means, standard errors, counts) of y in equal-count bins of x."""
    if len(x) == 0:
        z = np.zeros(0)
        return z, z, z, z
    edges = np.unique(np.quantile(x, np.linspace(0, 1, n_bins + 1)))
    which = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, len(edges) - 2)
    centres, means, errs, counts = [], [], [], []
    for b in range(len(edges) - 1):
        m = which == b
        n = int(m.sum())
        if n == 0:
            continue
        centres.append(float(np.mean(x[m])))
        means.append(float(np.mean(y[m])))
        errs.append(float(np.std(y[m]) / np.sqrt(n)) if n > 1 else np.nan)
        counts.append(n)
    return np.array(centres), np.array(means), np.array(errs), np.array(counts)


def plot_nonpoint_residuals(tests: dict, path: str | Path) -> Path:
    """The figure of the module docstring from ``CalibrationResult.led_tests``."""
    res = tests["residuals"]
    score, lr = tests.get("score"), tests.get("likelihood_ratio")
    fig = Figure(figsize=(7, 4.2))
    ax = fig.subplots()
    cx, my, ey, _ = binned(res.sin_off_axis, res.along)
    ax.errorbar(cx, my, yerr=ey, fmt="o-", ms=4, capsize=2, label="residuals (binned mean ± s.e.)")
    if score is not None and len(score.expected_along) == len(res.along):
        ex, me, _, _ = binned(res.sin_off_axis, score.expected_along)
        ax.plot(ex, me, "s--", ms=3, label=f"what k = {1e3 * score.k_m:.3f} mm would leave")
    ax.axhline(0.0, color="0.4", lw=0.8)
    ax.set_xlabel("sin(angle between the LED axis and the direction to the lens)")
    ax.set_ylabel("whitened residual along d(u,v)/dk (sigma)")
    if score is not None:
        what = (
            f"score test at the point-LED fit: k ≈ {1e3 * score.k_m:.3f} ± "
            f"{1e3 * score.sigma_m:.3f} mm, z = {score.z:.1f} "
            f"({'fires' if score.fires else 'does not fire'} at {score.alpha:g})"
        )
    elif lr is not None:
        what = (
            f"{lr.model} model fitted; likelihood ratio vs points {lr.statistic:.1f} on "
            f"{lr.dof} dof ({'fires' if lr.fires else 'does not fire'} at {lr.alpha:g})"
        )
    else:
        what = "residuals of the solution"
    ax.set_title("non-point LEDs: residual vs in-plane viewing direction\n" + what, fontsize=9)
    ax.legend(fontsize=8)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    atomic_write_bytes(Path(path), buf.getvalue())
    return Path(path)
