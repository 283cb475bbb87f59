"""Truth: LEDs that are not points (thesis §6.1, figure 6.1), off by default.

An LED seen from a lens appears at

    a = p + k_j (d - (d . n) n) + kn (1 - d . n) n,

p the LED's true position, n its emission axis (unit, pointing out of the LED: straight down for
the ceiling, toward the head on the goniometer), d the unit direction from the LED to the lens
centre that sees it, d . n = cos(angle off the axis). The first term is a dome lens or a die
off its package's centre seen obliquely: the apparent point slides toward the viewer by k_j times
the sine of the angle (k_j > 0 toward the viewer). The second is a die recessed under a window:
the apparent point moves along the axis as the view tilts (0 head-on). k_j = k + spread x N(0, 1)
per LED (the 'emission' random stream); kn is shared.

This module is the simulator's own implementation (the truth); the estimators model the first
term only, in ``hiball_graph.emission`` (a test holds the two together). Units: m; frames: those
of the caller (W for the ceiling, the goniometer's lab frame G for the goniometer).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["LedEmission", "apparent_truth"]


@dataclass(frozen=True)
class LedEmission:
    """Non-point LEDs of a simulation (module docstring): ``k_m`` the shared coefficient of the
    in-plane term, ``k_spread_m`` the standard deviation of each LED's own part, ``normal_m``
    the coefficient of the term along the axis. All zero: point LEDs (the default)."""

    k_m: float = 0.0
    k_spread_m: float = 0.0
    normal_m: float = 0.0

    def __post_init__(self) -> None:
        for name in ("k_m", "k_spread_m", "normal_m"):
            value = getattr(self, name)
            if not np.isfinite(value) or abs(value) > 0.05:
                raise ValueError(f"LedEmission.{name} = {value} m: must be finite, |.| <= 50 mm")
        if self.k_spread_m < 0:
            raise ValueError("LedEmission.k_spread_m must be >= 0")

    @property
    def active(self) -> bool:
        return bool(self.k_m or self.k_spread_m or self.normal_m)

    def coefficients(self, n_leds: int, rng: np.random.Generator | None) -> np.ndarray:
        """(n,) each LED's k_j (m); the spread draws from ``rng`` only when it is not 0."""
        k = np.full(n_leds, float(self.k_m))
        if self.k_spread_m:
            k += self.k_spread_m * rng.standard_normal(n_leds)
        return k

    def max_offset_m(self, k: np.ndarray) -> float:
        """A bound on |a - p| (m) for coefficients ``k``."""
        return float(np.max(np.abs(k), initial=0.0) + 2.0 * abs(self.normal_m))

    def to_dict(self, k: np.ndarray | None = None) -> dict:
        out = {
            "model": "a = p + k_j (d - (d.n) n) + kn (1 - d.n) n; d unit LED -> lens centre, "
            "n emission axis",
            "k_m": self.k_m,
            "k_spread_m": self.k_spread_m,
            "normal_m": self.normal_m,
        }
        if k is not None:
            out["per_led_k_m"] = [float(x) for x in k]
        return out


def apparent_truth(
    p: np.ndarray, lens: np.ndarray, axis: np.ndarray, k: np.ndarray, normal_m: float
) -> np.ndarray:
    """(N, 3) apparent points of LEDs p (N, 3) seen from lens centres ``lens`` (N, 3), emission
    axes ``axis`` (N, 3) or (3,) (unit), coefficients k (N,) (m) and the axis term ``normal_m``."""
    p = np.atleast_2d(np.asarray(p, dtype=float))
    w = np.atleast_2d(np.asarray(lens, dtype=float)) - p
    d = w / np.linalg.norm(w, axis=1, keepdims=True)
    n = np.broadcast_to(np.asarray(axis, dtype=float), p.shape)
    cos = np.sum(d * n, axis=1)
    k = np.broadcast_to(np.asarray(k, dtype=float), cos.shape)
    return p + k[:, None] * (d - cos[:, None] * n) + (normal_m * (1.0 - cos))[:, None] * n
