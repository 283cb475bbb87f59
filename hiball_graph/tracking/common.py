"""Shared tracking types: sightings in, pose estimates out, the LED map, a fast single projection.

A *sighting* is one LED on one view at one time (docs/system.md: tracking): t (s), led_id (chain address), view
(0..25), measured (u, v) (normalized sensor units) and sigma per axis. Trackers consume them one
at a time from any iterator (a dataset, a simulator, later a live device) and emit
``PoseEstimate`` records: world_from_head (R, p) at the time of the latest sighting they used,
the origin's velocity in W, the body rate, and 1-sigma per axis of position (W, m) and
orientation (body tangent, rad).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from hiball_graph.geometry import skew
from hiball_graph.head import HeadModel

__all__ = [
    "CHI2_2DOF_999",
    "LedMap",
    "PoseEstimate",
    "Sighting",
    "SingleProjector",
    "ViewConstants",
    "iter_sightings",
    "project_one",
    "quat_exp_mul",
    "rot_from_quat",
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
    1-sigma (n, 3) m (None if the map file has none)."""

    positions: np.ndarray
    sigma: np.ndarray | None = None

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

    @classmethod
    def from_ids(cls, ids: np.ndarray, xyz: np.ndarray, sigma: np.ndarray | None) -> LedMap:
        """From a map file's rows (ids 0..n-1 in any order)."""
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
        return cls(pos, sig)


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


class SingleProjector:
    """Projection of one LED through one view with Jacobians, for per-sighting filters.

    Same model and conventions as ``head.project`` (tested equal), without its vectorization
    overhead: ``project(view, R, t, p_W)`` returns (uv (2,), depth, J_theta (2, 3) w.r.t. the
    body rotation increment (R' = R Exp(theta)), J_t (2, 3) w.r.t. the head position in W,
    J_p (2, 3) w.r.t. the LED position in W). Note J_t = -J_p.
    """

    def __init__(self, model: HeadModel) -> None:
        self.Rv = [np.array(r) for r in model.view_rotations]
        self.c = [np.array(c) for c in model.view_centres]
        self.fx = model.fx.tolist()
        self.fy = model.fy.tolist()
        self.sk = model.skew.tolist()
        self.u0 = model.u0.tolist()
        self.v0 = model.v0.tolist()

    def project(self, view: int, R: np.ndarray, t: np.ndarray, p_W: np.ndarray):
        p_H = R.T @ (p_W - t)
        Rv = self.Rv[view]
        xc = Rv @ (p_H - self.c[view])
        z = float(xc[2])
        fx, fy, sk = self.fx[view], self.fy[view], self.sk[view]
        xn, yn = xc[0] / z, xc[1] / z
        uv = np.array([fx * xn + sk * yn + self.u0[view], fy * yn + self.v0[view]])
        J_xc = np.array([[fx / z, sk / z, -(fx * xn + sk * yn) / z], [0.0, fy / z, -fy * yn / z]])
        J_pH = J_xc @ Rv
        J_theta = J_pH @ skew(p_H)
        J_p = J_pH @ R.T
        return uv, z, J_theta, -J_p, J_p


# -- scalar single-sighting math (per-sighting filters and factors: no numpy overhead) ---------
class ViewConstants:
    """Per-view constants of the pinhole model as Python floats: rows of R_v (camera_from_head),
    lens centre c (H), A0 = fx R_v[0] + s R_v[1], A1 = fy R_v[1], and (fx, fy, s, u0, v0)."""

    def __init__(self, model: HeadModel) -> None:
        self.rows = []
        for v in range(len(model.fx)):
            Rv = np.asarray(model.view_rotations[v], dtype=float)
            fx, fy, sk = float(model.fx[v]), float(model.fy[v]), float(model.skew[v])
            A0 = fx * Rv[0] + sk * Rv[1]
            A1 = fy * Rv[1]
            self.rows.append(
                (
                    *Rv.reshape(-1).tolist(),
                    *np.asarray(model.view_centres[v], dtype=float).tolist(),
                    *A0.tolist(),
                    *A1.tolist(),
                    fx,
                    fy,
                    sk,
                    float(model.u0[v]),
                    float(model.v0[v]),
                )
            )


def rot_from_quat(w: float, x: float, y: float, z: float) -> list[float]:
    """Row-major 3 x 3 rotation of a unit quaternion (w, x, y, z), as 9 floats."""
    return [
        1.0 - 2.0 * (y * y + z * z),
        2.0 * (x * y - w * z),
        2.0 * (x * z + w * y),
        2.0 * (x * y + w * z),
        1.0 - 2.0 * (x * x + z * z),
        2.0 * (y * z - w * x),
        2.0 * (x * z - w * y),
        2.0 * (y * z + w * x),
        1.0 - 2.0 * (x * x + y * y),
    ]


def quat_exp_mul(q: tuple, a: float, b: float, c: float) -> tuple:
    """q (x) Exp(theta) for theta = (a, b, c) rad (body increment: R <- R Exp(theta)),
    renormalized; scalar Python (faster than numpy for one quaternion)."""
    th2 = a * a + b * b + c * c
    if th2 < 1e-12:
        s = 0.5 - th2 / 48.0
        dw = 1.0 - th2 / 8.0
    else:
        th = math.sqrt(th2)
        s = math.sin(0.5 * th) / th
        dw = math.cos(0.5 * th)
    dx, dy, dz = s * a, s * b, s * c
    w, x, y, z = q
    nw = w * dw - x * dx - y * dy - z * dz
    nx = w * dx + x * dw + y * dz - z * dy
    ny = w * dy - x * dz + y * dw + z * dx
    nz = w * dz + x * dy - y * dx + z * dw
    n = 1.0 / math.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
    return (nw * n, nx * n, ny * n, nz * n)


def project_one(views: ViewConstants, view: int, q: tuple, x: list, d: list):
    """Projection of LED d (W) through ``view`` at pose (q, p = x[0:3]) and the 2 x 6 Jacobian
    w.r.t. [p (W), dtheta (body)] as 12 row-major floats: ((u, v), depth, H). Same model as
    ``head.project`` (tested equal); J_p (w.r.t. the LED) is -H[:, 0:3]."""
    (v00, v01, v02, v10, v11, v12, v20, v21, v22, c0, c1, c2,
     a00, a01, a02, a10, a11, a12, fx, fy, sk, u0, v0) = views.rows[view]  # fmt: skip
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = rot_from_quat(*q)
    e0 = d[0] - x[0]
    e1 = d[1] - x[1]
    e2 = d[2] - x[2]
    h0 = r00 * e0 + r10 * e1 + r20 * e2  # p_H = R^T (d - p)
    h1 = r01 * e0 + r11 * e1 + r21 * e2
    h2 = r02 * e0 + r12 * e1 + r22 * e2
    g0, g1, g2 = h0 - c0, h1 - c1, h2 - c2
    z = v20 * g0 + v21 * g1 + v22 * g2
    if not z > 0:
        return (math.nan, math.nan), z, [0.0] * 12
    iz = 1.0 / z
    xn = (v00 * g0 + v01 * g1 + v02 * g2) * iz
    yn = (v10 * g0 + v11 * g1 + v12 * g2) * iz
    a = fx * xn + sk * yn
    b = fy * yn
    # d uv / d p_H rows: (A0 - a R_v[2]) / z, (A1 - b R_v[2]) / z
    p0, p1, p2 = (a00 - a * v20) * iz, (a01 - a * v21) * iz, (a02 - a * v22) * iz
    q0, q1, q2 = (a10 - b * v20) * iz, (a11 - b * v21) * iz, (a12 - b * v22) * iz
    return (
        (a + u0, b + v0),
        z,
        [
            # d uv / d p = -(d uv / d p_H) R^T, i.e. -(R row): -R r
            -(r00 * p0 + r01 * p1 + r02 * p2),
            -(r10 * p0 + r11 * p1 + r12 * p2),
            -(r20 * p0 + r21 * p1 + r22 * p2),
            # d uv / d dtheta = (d uv / d p_H) [p_H]x: row r -> r x p_H
            p1 * h2 - p2 * h1,
            p2 * h0 - p0 * h2,
            p0 * h1 - p1 * h0,
            -(r00 * q0 + r01 * q1 + r02 * q2),
            -(r10 * q0 + r11 * q1 + r12 * q2),
            -(r20 * q0 + r21 * q1 + r22 * q2),
            q1 * h2 - q2 * h1,
            q2 * h0 - q0 * h2,
            q0 * h1 - q1 * h0,
        ],
    )
