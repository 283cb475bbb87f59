"""Colour scales shared by the plots, the rerun recordings and the PLY export (one place, so a
colour means the same thing in every output).

- Whitened residuals (dimensionless, residual / sigma): a *fixed* scale, 0 to
  ``WHITENED_MAX`` = 5 sigma on the ``WHITENED_CMAP`` colour map; larger values take the end
  colour. A consistent residual is dark (|w| ~ 1), an outlier bright yellow.
- Uncertainties (LED sigma, mm): a *robust* scale from the ``SIGMA_PERCENTILES`` (2nd and 98th)
  percentiles of the values shown (``robust_limits``), so a single badly determined LED does not
  wash out the others; values outside take the end colours, and every figure states the limits.

Pure functions on numpy arrays; matplotlib's colour maps only (no pyplot state).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "SIGMA_CMAP",
    "SIGMA_PERCENTILES",
    "WHITENED_CMAP",
    "WHITENED_MAX",
    "rgb",
    "robust_limits",
    "sigma_rgb",
    "whitened_rgb",
]

WHITENED_MAX = 5.0  # sigma: top of the fixed whitened-residual colour scale
WHITENED_CMAP = "plasma"
SIGMA_CMAP = "viridis"
SIGMA_PERCENTILES = (2.0, 98.0)


def robust_limits(
    values: np.ndarray, percentiles: tuple[float, float] = SIGMA_PERCENTILES
) -> tuple[float, float]:
    """(low, high) percentiles of the finite ``values``; a non-empty interval even when every
    value is the same; (0, 1) without finite values."""
    v = np.asarray(values, dtype=float).ravel()
    v = v[np.isfinite(v)]
    if v.size == 0:
        return 0.0, 1.0
    lo, hi = (float(x) for x in np.percentile(v, percentiles))
    if not hi > lo:
        pad = max(abs(hi) * 1e-3, 1e-12)
        lo, hi = lo - pad, hi + pad
    return lo, hi


def rgb(values: np.ndarray, lo: float, hi: float, cmap: str) -> np.ndarray:
    """(N, 3) uint8 colours of ``values`` on [lo, hi] of colour map ``cmap`` (clipped; NaN grey)."""
    from matplotlib import colormaps

    v = np.asarray(values, dtype=float).ravel()
    x = np.clip((v - lo) / (hi - lo), 0.0, 1.0)
    out = (255 * colormaps[cmap](np.nan_to_num(x))[:, :3] + 0.5).astype(np.uint8)
    out[~np.isfinite(v)] = 128
    return out


def whitened_rgb(norm: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 colours of whitened residual sizes on the fixed 0..``WHITENED_MAX`` scale."""
    return rgb(norm, 0.0, WHITENED_MAX, WHITENED_CMAP)


def sigma_rgb(sigma: np.ndarray, limits: tuple[float, float]) -> np.ndarray:
    """(N, 3) uint8 colours of uncertainties on ``limits`` (``robust_limits``), same units."""
    return rgb(sigma, limits[0], limits[1], SIGMA_CMAP)
