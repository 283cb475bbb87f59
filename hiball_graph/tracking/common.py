"""Shared tracking types: sightings in, pose estimates out, the LED map.

A *sighting* is one LED on one view at one time (docs/system.md: tracking): t (s), led_id (chain address), view
(0..25), measured (u, v) (normalized sensor units) and sigma per axis. Trackers consume them one
at a time from any iterator (a dataset, a simulator, later a live device) and emit
``PoseEstimate`` records: world_from_head (R, p) at the time of the latest sighting they used,
the origin's velocity in W, the body rate, and 1-sigma per axis of position (W, m) and
orientation (body tangent, rad). The scalar per-sighting projection the trackers use is
``hiball_graph.kernels.project_one``.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

__all__ = [
    "CHI2_2DOF_999",
    "LedMap",
    "PoseEstimate",
    "Sighting",
    "iter_sightings",
]

CHI2_2DOF_999 = -2.0 * math.log(1e-3)  # 13.8: 99.9 % quantile of chi-square with 2 dof


class Sighting(NamedTuple):
    """One timestamped sighting (see the module docstring)."""

    t: float
    led_id: int
    view: int
    u: float
    v: float
    sigma: float


class PoseEstimate(NamedTuple):
    """One tracker output. status: 'tracking', 'init' (first estimates after a (re)start)."""

    t: float
    R: np.ndarray  # (3, 3) world_from_head
    p: np.ndarray  # (3,) m in W
    v: np.ndarray  # (3,) m/s in W
    omega: np.ndarray  # (3,) rad/s, body
    sigma_p: np.ndarray  # (3,) m, W axes
    sigma_r: np.ndarray  # (3,) rad, body axes
    status: str


@dataclass(frozen=True)
class LedMap:
    """The map the tracker uses: positions (n, 3) m in W indexed by chain address, and their
    1-sigma (n, 3) m (None if the map file has none); ``k`` (n,) m the LEDs' non-point
    coefficients (None: point LEDs; ``kernels.apparent_one``, docs/led_model.md)."""

    positions: np.ndarray
    sigma: np.ndarray | None = None
    k: np.ndarray | None = None

    def __post_init__(self) -> None:
        pos = np.asarray(self.positions, dtype=float)
        if pos.ndim != 2 or pos.shape[1] != 3 or not np.all(np.isfinite(pos)):
            raise ValueError(f"LedMap.positions: expected finite (n, 3), got {pos.shape}")
        object.__setattr__(self, "positions", pos)
        if self.sigma is not None:
            sig = np.asarray(self.sigma, dtype=float)
            if sig.shape != pos.shape or not np.all(sig > 0):
                raise ValueError("LedMap.sigma: expected positive values shaped like positions")
            object.__setattr__(self, "sigma", sig)
        if self.k is not None:
            k = np.asarray(self.k, dtype=float)
            if k.shape != pos.shape[:1] or not np.all(np.isfinite(k)):
                raise ValueError("LedMap.k: expected finite (n,) coefficients")
            object.__setattr__(self, "k", k)

    @classmethod
    def from_ids(
        cls, ids: np.ndarray, xyz: np.ndarray, sigma: np.ndarray | None, k: np.ndarray | None = None
    ) -> LedMap:
        """From a map file's rows (ids 0..n-1 in any order; ``k`` its non-point coefficients)."""
        ids = np.asarray(ids, dtype=np.int64)
        n = int(ids.max()) + 1
        if len(ids) != n or len(np.unique(ids)) != n:
            raise ValueError(f"ceiling map: LED ids must be 0..{n - 1} without gaps")
        pos = np.empty((n, 3))
        pos[ids] = xyz
        sig = None
        if sigma is not None:
            sig = np.empty((n, 3))
            sig[ids] = sigma
        kk = None
        if k is not None:
            kk = np.empty(n)
            kk[ids] = k
        return cls(pos, sig, kk)


def iter_sightings(
    t: np.ndarray,
    led_id: np.ndarray,
    view: np.ndarray,
    uv: np.ndarray,
    sigma: np.ndarray,
    chunk: int = 4096,
) -> Iterator[Sighting]:
    """Sightings from column arrays (a dataset table or a simulated stream), in order. Rows are
    converted to Python values ``chunk`` at a time, so the iterator's memory stays bounded
    whatever the stream's length."""
    t = np.asarray(t, float)
    led_id = np.asarray(led_id)
    view = np.asarray(view)
    uv = np.asarray(uv, float)
    sigma = np.asarray(sigma, float)
    n = len(t)
    if not (len(led_id) == len(view) == len(uv) == len(sigma) == n):
        raise ValueError("iter_sightings: columns of different lengths")
    for a in range(0, n, chunk):
        b = min(a + chunk, n)
        for row in zip(
            t[a:b].tolist(),
            led_id[a:b].tolist(),
            view[a:b].tolist(),
            uv[a:b, 0].tolist(),
            uv[a:b, 1].tolist(),
            sigma[a:b].tolist(),
            strict=True,
        ):
            yield Sighting(*row)
