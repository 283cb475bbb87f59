"""Comparison of two ceiling maps: id matching, rigid / similarity alignment, differences (docs/system.md: ceiling, validation).

Two maps of the same ceiling (e.g. a calibrated map and the truth, or two calibrations) are
matched LED by LED on their ids (chain addresses), never by proximity: ICP aliases on the
regular LED grid (docs/system.md: library notes). The rigid motion (and, separately, the best similarity scale) that
maps A onto B is the closed-form least-squares solution of Umeyama (1991) / Kabsch on the
id-matched points: B ≈ s R A + t.

Differences are B − (R A + t) after the rigid alignment (the map's gauge is removed: a map is
only defined up to the frame it is expressed in), and B − A raw. When both maps carry 1-σ
columns, the combined σ per axis is sqrt(σ_A² + σ_B²), and an LED is "within 3σ" when its
normalized difference norm sqrt(Σ_k (d_k / σ_k)²) ≤ 3 (97.1 % of LEDs for Gaussian errors with
the right σ, chi-square with 3 degrees of freedom).

Frames: both maps in their own world frame W (m); R, t, s map A's frame onto B's. SI units; the
``MapDifferences`` properties give metres, the command prints mm and ppm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "CHI3_WITHIN_3SIGMA",
    "MapDifferences",
    "MapMismatchError",
    "align_maps",
    "map_differences",
    "match_ids",
]

#: P(chi-square with 3 dof <= 9): expected fraction of LEDs within 3 combined σ.
CHI3_WITHIN_3SIGMA = 0.9707091134651118


class MapMismatchError(ValueError):
    """The two maps do not hold the same LED ids (the message says how many are missing where)."""


def align_maps(
    A: np.ndarray, B: np.ndarray, with_scale: bool = False
) -> tuple[np.ndarray, np.ndarray, float]:
    """(R (3, 3), t (3,) m, s) minimizing Σ |B_i − (s R A_i + t)|² over id-matched points (N, 3).

    Umeyama's closed form (SVD of the cross-covariance, determinant sign fixed so R is a proper
    rotation). ``with_scale=False`` gives the rigid (Kabsch) solution with s = 1.
    Needs at least 3 non-collinear points; raises ValueError otherwise.
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    if A.ndim != 2 or A.shape[1] != 3 or A.shape != B.shape:
        raise ValueError(f"align_maps: expected two (N, 3) arrays, got {A.shape} and {B.shape}")
    if len(A) < 3:
        raise ValueError(f"align_maps: need at least 3 matched points, got {len(A)}")
    if not (np.all(np.isfinite(A)) and np.all(np.isfinite(B))):
        raise ValueError("align_maps: non-finite coordinates")
    mu_a, mu_b = A.mean(axis=0), B.mean(axis=0)
    Ac, Bc = A - mu_a, B - mu_b
    cov = Bc.T @ Ac / len(A)
    U, S, Vt = np.linalg.svd(cov)
    if S[1] < 1e-12 * max(S[0], 1e-300):
        raise ValueError("align_maps: the matched points are collinear; the rotation is undefined")
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1.0
    R = U @ D @ Vt
    s = 1.0
    if with_scale:
        var_a = float(np.sum(Ac**2)) / len(A)
        s = float(np.sum(S * np.diag(D)) / var_a)
    t = mu_b - s * R @ mu_a
    return R, t, s


def match_ids(
    ids_a: np.ndarray,
    ids_b: np.ndarray,
    name_a: str = "A",
    name_b: str = "B",
    allow_partial: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(common ids sorted, index into A, index into B).

    Raises ``MapMismatchError`` when the id sets differ (unless ``allow_partial``), saying how
    many ids of each map are missing from the other, with examples; and when ids repeat.
    """
    ids_a = np.asarray(ids_a, dtype=np.int64)
    ids_b = np.asarray(ids_b, dtype=np.int64)
    for ids, name in ((ids_a, name_a), (ids_b, name_b)):
        u, counts = np.unique(ids, return_counts=True)
        if np.any(counts > 1):
            raise MapMismatchError(f"{name}: LED id {u[counts > 1][0]} appears more than once")
    only_a = np.setdiff1d(ids_a, ids_b)
    only_b = np.setdiff1d(ids_b, ids_a)
    if (only_a.size or only_b.size) and not allow_partial:
        parts = []
        if only_b.size:
            parts.append(
                f"{only_b.size} LED id(s) of {name_b} are missing from {name_a} "
                f"(e.g. {', '.join(map(str, only_b[:5]))})"
            )
        if only_a.size:
            parts.append(
                f"{only_a.size} LED id(s) of {name_a} are missing from {name_b} "
                f"(e.g. {', '.join(map(str, only_a[:5]))})"
            )
        raise MapMismatchError("the maps hold different LEDs: " + "; ".join(parts))
    common, ia, ib = np.intersect1d(ids_a, ids_b, assume_unique=True, return_indices=True)
    if common.size < 3:
        raise MapMismatchError(f"only {common.size} LED id(s) in common: cannot align the maps")
    return common, ia, ib


@dataclass(frozen=True)
class MapDifferences:
    """Per-LED differences between map B and map A (m), A aligned onto B.

    ids (N,): common LED ids (sorted). raw (N, 3): B − A in B's frame, no alignment.
    aligned (N, 3): B − (R A + t) after the rigid alignment (R, t).
    scale: best similarity scale s of B ≈ s R_s A + t_s (1 when the maps agree in scale).
    sigma (N, 3) or None: combined 1-σ per axis, sqrt(σ_A² + σ_B²), when both maps carry σ.
    n_only_a, n_only_b: LEDs present in one map only (0 unless a partial comparison was asked).
    """

    ids: np.ndarray
    raw: np.ndarray
    aligned: np.ndarray
    R: np.ndarray
    t: np.ndarray
    scale: float
    R_similarity: np.ndarray
    t_similarity: np.ndarray
    sigma: np.ndarray | None = None
    n_only_a: int = 0
    n_only_b: int = 0

    @property
    def aligned_norm(self) -> np.ndarray:
        """|aligned difference| per LED (N,), m."""
        return np.linalg.norm(self.aligned, axis=1)

    @property
    def raw_norm(self) -> np.ndarray:
        return np.linalg.norm(self.raw, axis=1)

    @property
    def rms(self) -> float:
        """RMS of the aligned difference norm, m (sqrt of the mean squared distance)."""
        return float(np.sqrt(np.mean(np.sum(self.aligned**2, axis=1))))

    @property
    def max(self) -> float:
        return float(np.max(self.aligned_norm))

    @property
    def rms_axes(self) -> np.ndarray:
        """RMS of the aligned difference per axis x, y, z (3,), m."""
        return np.sqrt(np.mean(self.aligned**2, axis=0))

    @property
    def raw_rms(self) -> float:
        return float(np.sqrt(np.mean(np.sum(self.raw**2, axis=1))))

    @property
    def raw_max(self) -> float:
        return float(np.max(self.raw_norm))

    @property
    def raw_rms_axes(self) -> np.ndarray:
        return np.sqrt(np.mean(self.raw**2, axis=0))

    @property
    def scale_ppm(self) -> float:
        """(s − 1) in parts per million."""
        return (self.scale - 1.0) * 1e6

    @property
    def rotation_deg(self) -> float:
        """Angle of the rigid alignment's rotation, degrees."""
        c = (np.trace(self.R) - 1.0) / 2.0
        return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))

    @property
    def normalized_norm(self) -> np.ndarray | None:
        """sqrt(Σ_k (aligned_k / σ_k)²) per LED, or None without σ."""
        if self.sigma is None:
            return None
        return np.linalg.norm(self.aligned / self.sigma, axis=1)

    @property
    def within_3sigma(self) -> float | None:
        """Fraction of LEDs whose normalized aligned difference is ≤ 3 (None without σ)."""
        z = self.normalized_norm
        return None if z is None else float(np.mean(z <= 3.0))

    def summary_dict(self) -> dict:
        """JSON-ready summary in SI units (m, ppm, deg)."""
        return {
            "n_leds": len(self.ids),
            "n_only_a": self.n_only_a,
            "n_only_b": self.n_only_b,
            "rigid": {
                "R": self.R.tolist(),
                "t_m": self.t.tolist(),
                "rotation_deg": self.rotation_deg,
            },
            "similarity": {
                "scale": self.scale,
                "scale_minus_1_ppm": self.scale_ppm,
                "R": self.R_similarity.tolist(),
                "t_m": self.t_similarity.tolist(),
            },
            "aligned": {
                "rms_m": self.rms,
                "max_m": self.max,
                "rms_axes_m": self.rms_axes.tolist(),
                "max_led_id": int(self.ids[np.argmax(self.aligned_norm)]),
            },
            "raw": {
                "rms_m": self.raw_rms,
                "max_m": self.raw_max,
                "rms_axes_m": self.raw_rms_axes.tolist(),
            },
            "within_3sigma": self.within_3sigma,
            "within_3sigma_expected": CHI3_WITHIN_3SIGMA if self.sigma is not None else None,
        }


def map_differences(
    ids_a: np.ndarray,
    xyz_a: np.ndarray,
    ids_b: np.ndarray,
    xyz_b: np.ndarray,
    sigma_a: np.ndarray | None = None,
    sigma_b: np.ndarray | None = None,
    name_a: str = "A",
    name_b: str = "B",
    allow_partial: bool = False,
) -> MapDifferences:
    """Match two maps by LED id, align A onto B rigidly (and by similarity), and difference them.

    ids (N,) int, xyz (N, 3) m, optional sigma (N, 3) m per map, in any row order. Raises
    ``MapMismatchError`` for different id sets (unless ``allow_partial``: the common LEDs are
    compared and the counts of the others are kept).
    """
    xyz_a = np.asarray(xyz_a, dtype=float)
    xyz_b = np.asarray(xyz_b, dtype=float)
    common, ia, ib = match_ids(ids_a, ids_b, name_a, name_b, allow_partial)
    A, B = xyz_a[ia], xyz_b[ib]
    R, t, _ = align_maps(A, B, with_scale=False)
    R_s, t_s, s = align_maps(A, B, with_scale=True)
    sigma = None
    if sigma_a is not None and sigma_b is not None:
        sigma = np.sqrt(np.asarray(sigma_a, float)[ia] ** 2 + np.asarray(sigma_b, float)[ib] ** 2)
    n_a, n_b = len(np.asarray(ids_a)), len(np.asarray(ids_b))
    return MapDifferences(
        ids=common,
        raw=B - A,
        aligned=B - (A @ R.T + t),
        R=R,
        t=t,
        scale=s,
        R_similarity=R_s,
        t_similarity=t_s,
        sigma=sigma,
        n_only_a=n_a - len(common),
        n_only_b=n_b - len(common),
    )
