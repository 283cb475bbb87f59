"""Scalar single-sighting kernels: one LED through one view, and SO(3) helpers, in plain Python.

Per-sighting filters and factors (SCAAT, the iSAM2 gate, the tracking factors) project one LED at
a time, thousands of times a second: numpy's per-call overhead would dominate, so this module
does the same math as ``head.project`` (the reference, and the test holds these to it) with
Python floats. Conventions as in ``head``: pose world_from_head (R, p), p_W = R p_H + p, the
rotation as a unit quaternion (w, x, y, z) with body (right) increments R <- R Exp(theta);
(u, v) normalized sensor units. Behind the lens (depth <= 0) ``project_one`` returns NaN (u, v)
and a zero Jacobian: the caller applies ``head.behind_camera_error`` (2 fx of the view).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from hiball_graph.head import HeadModel

__all__ = [
    "TableConstants",
    "ViewConstants",
    "apparent_one",
    "ideal_one",
    "project_one",
    "quat_exp_mul",
    "rot_from_quat",
    "rotate_row_by",
    "row_times_jr",
]


class ViewConstants:
    """Per-view constants of the pinhole model as Python floats: rows of R_v (camera_from_head),
    lens centre c (H), A0 = fx R_v[0] + s R_v[1], A1 = fy R_v[1], and (fx, fy, s, u0, v0);
    ``fx[v]`` is view v's fx (for the behind-the-camera error)."""

    def __init__(self, model: HeadModel) -> None:
        self.rows = []
        self.fx = [float(f) for f in model.fx]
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


def apparent_one(views: ViewConstants, view: int, q: tuple, x: list, d: list, k: float) -> list:
    """The point a non-point LED d (W) with coefficient k (m) shows ``view`` from the pose
    (q, p = x[0:3]): d + k (w - (w . z) z) / |w|, w = lens centre (W) - d, the LED axis along
    -z of W (``hiball_graph.emission.apparent_points``, the reference, tested equal). A tracker
    projects it like a point LED; its (small, ~k / range) dependence on the pose is left out of
    the Jacobian."""
    c0, c1, c2 = views.rows[view][9:12]
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = rot_from_quat(*q)
    w0 = r00 * c0 + r01 * c1 + r02 * c2 + x[0] - d[0]
    w1 = r10 * c0 + r11 * c1 + r12 * c2 + x[1] - d[1]
    w2 = r20 * c0 + r21 * c1 + r22 * c2 + x[2] - d[2]
    s = k / math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
    return [d[0] + s * w0, d[1] + s * w1, d[2]]


def rotate_row_by(r0, r1, r2, a, b, c):
    """Row r times Exp(phi)^T, i.e. (Exp(phi) r^T)^T, phi = (a, b, c) (Rodrigues on a vector)."""
    th2 = a * a + b * b + c * c
    if th2 < 1e-16:
        s, k = 1.0 - th2 / 6.0, 0.5 - th2 / 24.0
    else:
        th = math.sqrt(th2)
        s, k = math.sin(th) / th, (1.0 - math.cos(th)) / th2
    # Exp(phi) r = r + s (phi x r) + k phi x (phi x r)
    x0, x1, x2 = b * r2 - c * r1, c * r0 - a * r2, a * r1 - b * r0
    y0, y1, y2 = b * x2 - c * x1, c * x0 - a * x2, a * x1 - b * x0
    return r0 + s * x0 + k * y0, r1 + s * x1 + k * y1, r2 + s * x2 + k * y2


def row_times_jr(r0, r1, r2, a, b, c):
    """Row r times J_r(phi) (SO(3) right Jacobian, J_r = I - k1 [phi]x + k2 [phi]x^2)."""
    th2 = a * a + b * b + c * c
    if th2 < 1e-12:
        k1, k2 = 0.5 - th2 / 24.0, 1.0 / 6.0 - th2 / 120.0
    else:
        th = math.sqrt(th2)
        k1 = (1.0 - math.cos(th)) / th2
        k2 = (th - math.sin(th)) / (th2 * th)
    # r [phi]x = r x phi; r [phi]x^2 = (r x phi) x phi
    x0, x1, x2 = r1 * c - r2 * b, r2 * a - r0 * c, r0 * b - r1 * a
    y0, y1, y2 = x1 * c - x2 * b, x2 * a - x0 * c, x0 * b - x1 * a
    return r0 - k1 * x0 + k2 * y0, r1 - k1 * x1 + k2 * y1, r2 - k1 * x2 + k2 * y2


class TableConstants:
    """The head's correction tables as Python lists, per view: [(distance_m, n, du rows, dv
    rows), ...] sorted by distance (``head.CorrectionTable``; views without tables: [])."""

    def __init__(self, model: HeadModel) -> None:
        self.views: list[list] = [[] for _ in range(len(model.fx))]
        for tb in model.tables:  # sorted by (view, distance)
            self.views[tb.view].append(
                (float(tb.distance_m), tb.du.shape[0], tb.du.tolist(), tb.dv.tolist())
            )


def _table_offset(n: int, du: list, dv: list, u: float, v: float) -> tuple[float, float]:
    gu = (min(max(u, -1.0), 1.0) + 1.0) * 0.5 * (n - 1)
    gv = (min(max(v, -1.0), 1.0) + 1.0) * 0.5 * (n - 1)
    iu = min(max(math.floor(gu), 0), n - 2)
    iv = min(max(math.floor(gv), 0), n - 2)
    fu, fv = gu - iu, gv - iv
    w00, w01, w10, w11 = (1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv
    a, b = du[iv], du[iv + 1]
    c, d = dv[iv], dv[iv + 1]
    return (
        a[iu] * w00 + a[iu + 1] * w01 + b[iu] * w10 + b[iu + 1] * w11,
        c[iu] * w00 + c[iu + 1] * w01 + d[iu] * w10 + d[iu + 1] * w11,
    )


def ideal_one(tc: TableConstants, view: int, u: float, v: float, distance_m: float):
    """Measured -> ideal (u, v) of one sighting through its view's tables, interpolated linearly
    in distance (clamped to the calibrated range): ``HeadModel.ideal_from_measured`` for one
    sighting (tested equal)."""
    tables = tc.views[view]
    if not tables:
        return u, v
    if len(tables) == 1 or distance_m <= tables[0][0]:
        _, n, du, dv = tables[0]
        ou, ov = _table_offset(n, du, dv, u, v)
        return u + ou, v + ov
    if distance_m >= tables[-1][0]:
        _, n, du, dv = tables[-1]
        ou, ov = _table_offset(n, du, dv, u, v)
        return u + ou, v + ov
    k = 0
    while tables[k + 1][0] < distance_m:
        k += 1
    d0, n0, du0, dv0 = tables[k]
    d1, n1, du1, dv1 = tables[k + 1]
    w = (distance_m - d0) / (d1 - d0)
    a0, b0 = _table_offset(n0, du0, dv0, u, v)
    a1, b1 = _table_offset(n1, du1, dv1, u, v)
    return u + (1 - w) * a0 + w * a1, v + (1 - w) * b0 + w * b1
