"""Compare tracker output with a truth trajectory, and latency / throughput statistics.

Only reports use this module (estimators never read truth). Truth is sampled (``truth_trajectory``
of a truth dataset, 500 Hz by default) and interpolated at the estimate times: position by cubic
Hermite on (p, v) (error ~ |jerk| dt^3 / 384, < 1e-8 m at 500 Hz for hand-held motion),
orientation by geodesic interpolation between neighbours (error ~ |alpha| dt^2 / 8 ~ 1e-6 rad).
Errors: position |p_est - p_true| (m); orientation the angle of R_true^T R_est (rad).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hiball_graph.geometry import angle_between_rotations, rotation_from_quat, so3_exp, so3_log

__all__ = ["ErrorStats", "TruthTrajectory", "error_stats", "latency_stats", "pose_errors"]


@dataclass(frozen=True)
class TruthTrajectory:
    """Sampled truth: t (M,) s strictly increasing, R (M, 3, 3), p (M, 3) m, v (M, 3) m/s."""

    t: np.ndarray
    R: np.ndarray
    p: np.ndarray
    v: np.ndarray

    @classmethod
    def from_table(cls, tab: dict) -> TruthTrajectory:
        """From a ``truth_trajectory`` table (column dict)."""
        q = np.column_stack([tab["qw"], tab["qx"], tab["qy"], tab["qz"]])
        return cls(
            np.asarray(tab["t"], float),
            rotation_from_quat(q),
            np.column_stack([tab["x"], tab["y"], tab["z"]]),
            np.column_stack([tab["vx"], tab["vy"], tab["vz"]]),
        )

    def at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Interpolated (R (N,3,3), p (N,3)) at times t within the sampled span."""
        t = np.asarray(t, float)
        k = np.clip(np.searchsorted(self.t, t, side="right") - 1, 0, len(self.t) - 2)
        h = self.t[k + 1] - self.t[k]
        s = ((t - self.t[k]) / h)[:, None]
        p0, p1, v0, v1 = (
            self.p[k],
            self.p[k + 1],
            self.v[k] * h[:, None],
            self.v[k + 1] * h[:, None],
        )
        h00 = 2 * s**3 - 3 * s**2 + 1
        h10 = s**3 - 2 * s**2 + s
        h01 = -2 * s**3 + 3 * s**2
        h11 = s**3 - s**2
        p = h00 * p0 + h10 * v0 + h01 * p1 + h11 * v1
        R0 = self.R[k]
        d = so3_log(np.swapaxes(R0, 1, 2) @ self.R[k + 1])
        R = R0 @ so3_exp(d * s)
        return R, p


def pose_errors(
    truth: TruthTrajectory, t: np.ndarray, R: np.ndarray, p: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Position errors (N,) m and orientation errors (N,) rad of estimates at times t."""
    if len(t) == 0:
        return np.zeros(0), np.zeros(0)
    Rt, pt = truth.at(t)
    return np.linalg.norm(p - pt, axis=1), angle_between_rotations(Rt, R)


@dataclass(frozen=True)
class ErrorStats:
    """RMS and max of position (mm) and orientation (deg) errors over n estimates."""

    n: int
    rms_pos_mm: float
    max_pos_mm: float
    rms_rot_deg: float
    max_rot_deg: float

    def to_dict(self) -> dict:
        return dict(self.__dict__)


def error_stats(e_pos_m: np.ndarray, e_rot_rad: np.ndarray) -> ErrorStats:
    """RMS / max in mm and degrees (NaN for an empty set)."""
    if len(e_pos_m) == 0:
        nan = float("nan")
        return ErrorStats(0, nan, nan, nan, nan)
    return ErrorStats(
        len(e_pos_m),
        float(np.sqrt(np.mean(e_pos_m**2)) * 1e3),
        float(np.max(e_pos_m) * 1e3),
        float(np.degrees(np.sqrt(np.mean(e_rot_rad**2)))),
        float(np.degrees(np.max(e_rot_rad))),
    )


def latency_stats(latency_s: np.ndarray) -> dict:
    """p50 / p95 / p99 / max / mean of per-sighting processing times, in ms."""
    if len(latency_s) == 0:
        return {k: float("nan") for k in ("p50_ms", "p95_ms", "p99_ms", "max_ms", "mean_ms")}
    ms = np.asarray(latency_s) * 1e3
    p50, p95, p99 = np.percentile(ms, [50, 95, 99])
    return {
        "p50_ms": float(p50),
        "p95_ms": float(p95),
        "p99_ms": float(p99),
        "max_ms": float(ms.max()),
        "mean_ms": float(ms.mean()),
    }
