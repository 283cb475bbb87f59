"""Finding the head with no prior pose, from one sweep of the ceiling (thesis §2.4.3).

The thesis's tracker lights every LED in turn, waits for one to appear on the central sensor,
assumes it came through the central lens and searches the rotation about z from a few more
LEDs. Here every LED is lit once with all six sensors reading (one DLD cycle each: 2,800 LEDs
take 1.4 s at 2,000 cycles/s, the head held still), and the pose is found from all the
detections at once:

1. each detection (LED j on sensor s at (u, v)) could have come through any of the views that
   end on sensor s; each such view backprojects (u, v) to a ray in H;
2. for every head orientation of a coarse grid (yaw every ``yaw_step``, tilt up to ``max_tilt``
   on a grid of ``tilt_step``) and every depth below the LEDs (``depths``), each ray fixes where
   the head must be for the ray to hit its LED: a vote (x, y). A Hough accumulator over (x, y)
   in ``cell_m`` cells collects the votes; the true pose collects one vote from (nearly) every
   detection, a wrong one only scattered votes;
3. the best cells are refined: every detection takes the view whose vote fell in the cell, the
   pose is resected (robust), then every detection takes the view that predicts it best from
   that pose and the pose is resected again. The first refinement that explains at least
   ``min_inliers`` detections (and ``min_fraction`` of them) within ``inlier_tol`` wins.

Frames: W the ceiling frame (z up, the head below), H the head frame; poses world_from_head.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hiball_graph.geometry import rot_z, so3_exp
from hiball_graph.head import VIEW_SENSOR, HeadModel, backproject, project
from hiball_graph.resection import resect

__all__ = ["Acquisition", "AcquisitionOptions", "acquire_pose"]


@dataclass(frozen=True)
class AcquisitionOptions:
    yaw_step_rad: float = math.radians(5.0)
    tilt_step_rad: float = math.radians(15.0)
    max_tilt_rad: float = math.radians(30.0)
    depths_m: tuple[float, ...] = tuple(np.round(np.arange(0.5, 3.01, 0.25), 2))
    cell_m: float = 0.25
    candidates: int = 8
    inlier_tol: float = 0.05  # sensor units
    min_inliers: int = 10
    min_fraction: float = 0.6


@dataclass(frozen=True)
class Acquisition:
    """A found pose: world_from_head (R, t), the view of every detection (-1: unexplained),
    the number explained and the RMS of their residuals (sensor units)."""

    R: np.ndarray
    t: np.ndarray
    views: np.ndarray
    n_inliers: int
    rms: float


def _rotations(o: AcquisitionOptions) -> np.ndarray:
    tilts = [(0.0, 0.0)]
    k = int(o.max_tilt_rad / o.tilt_step_rad + 1e-9)
    for i in range(-k, k + 1):
        for j in range(-k, k + 1):
            a, b = i * o.tilt_step_rad, j * o.tilt_step_rad
            if (i, j) != (0, 0) and math.hypot(a, b) <= o.max_tilt_rad + 1e-9:
                tilts.append((a, b))
    tilt_R = so3_exp(np.array([[a, b, 0.0] for a, b in tilts]))
    yaws = np.arange(0.0, 2 * np.pi, o.yaw_step_rad)
    return np.array([rot_z(y) @ T for y in yaws for T in tilt_R])


def _assign_by_prediction(model, R, t, leds_W, led, sensor, uv):
    """For each detection the view of its sensor whose prediction is nearest (or -1)."""
    n = len(led)
    best = np.full(n, -1)
    err = np.full(n, np.inf)
    for v in range(len(VIEW_SENSOR)):
        m = sensor == VIEW_SENSOR[v]
        if not m.any():
            continue
        idx = np.flatnonzero(m)
        with np.errstate(divide="ignore", invalid="ignore"):
            proj = project(model, np.full(len(idx), v), R, t, leds_W[led[idx]])
        e = np.max(np.abs(proj.uv - uv[idx]), axis=1)
        e = np.where(proj.depth > 0, e, np.inf)
        better = e < err[idx]
        best[idx[better]] = v
        err[idx[better]] = e[better]
    return best, err


def acquire_pose(
    model: HeadModel,
    leds_W: np.ndarray,
    led: np.ndarray,
    sensor: np.ndarray,
    uv: np.ndarray,
    options: AcquisitionOptions | None = None,
) -> Acquisition | None:
    """The head pose explaining a sweep's detections (module docstring), or None.

    led (N,) chain addresses, sensor (N,) 0..5, uv (N, 2) measured sensor coordinates (one DLD
    reading each); ``leds_W`` the map (n_leds, 3) in W."""
    o = options or AcquisitionOptions()
    led = np.asarray(led, dtype=np.int64)
    sensor = np.asarray(sensor, dtype=np.int64)
    uv = np.asarray(uv, dtype=float).reshape(-1, 2)
    if len(np.unique(led)) < o.min_inliers:
        return None
    # rays: every (detection, view of its sensor)
    det_idx, ray_view = [], []
    for v in range(len(VIEW_SENSOR)):
        idx = np.flatnonzero(sensor == VIEW_SENSOR[v])
        det_idx.append(idx)
        ray_view.append(np.full(len(idx), v))
    det_idx = np.concatenate(det_idx)
    ray_view = np.concatenate(ray_view)
    c_H, d_H = backproject(model, ray_view, uv[det_idx])
    P = leds_W[led[det_idx]]  # (M, 3)
    z_ceiling = float(np.median(leds_W[:, 2]))
    Rs = _rotations(o)  # (K, 3, 3)
    d_W = np.einsum("kij,mj->kmi", Rs, d_H)  # (K, M, 3)
    c_W = np.einsum("kij,mj->kmi", Rs, c_H)
    up = d_W[..., 2] > 0.05
    n_det = len(led)
    # dense accumulator over the map's extent plus a margin, in cells of 2 x cell_m
    big = 2 * o.cell_m
    lo_xy = leds_W[:, :2].min(axis=0) - 4.0
    hi_xy = leds_W[:, :2].max(axis=0) + 4.0
    G = np.ceil((hi_xy - lo_xy) / big).astype(np.int64) + 2
    K = len(Rs)
    cells = []
    for depth in o.depths_m:
        pz = z_ceiling - depth
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = (P[None, :, 2] - pz - c_W[..., 2]) / d_W[..., 2]
            x = P[None, :, 0] - c_W[..., 0] - lam * d_W[..., 0]
            y = P[None, :, 1] - c_W[..., 1] - lam * d_W[..., 1]
        ok = up & (lam > 0) & np.isfinite(x) & np.isfinite(y)
        ok &= (x > lo_xy[0]) & (x < hi_xy[0]) & (y > lo_xy[1]) & (y < hi_xy[1])
        kk = np.broadcast_to(np.arange(K)[:, None], ok.shape)[ok]
        fx = np.floor((x[ok] - lo_xy[0]) / o.cell_m).astype(np.int64)
        fy = np.floor((y[ok] - lo_xy[1]) / o.cell_m).astype(np.int64)
        for sx in (0, 1):
            for sy in (0, 1):
                gx, gy = (fx + sx) // 2, (fy + sy) // 2
                code = (kk * G[0] + gx) * G[1] + gy
                hist = np.bincount(code, minlength=K * G[0] * G[1]).reshape(K, -1)
                best = hist.argmax(axis=1)
                counts = hist[np.arange(K), best]
                for k in np.flatnonzero(counts >= o.min_inliers):
                    cells.append((int(counts[k]), int(k), pz, (int(best[k]), sx, sy), ok[k]))
    cells.sort(key=lambda c: -c[0])
    for count, k, pz, (key, sx, sy), m in cells[: o.candidates]:
        if count < o.min_inliers:
            break
        # the votes in the winning cell: detection -> view
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = (P[:, 2] - pz - c_W[k, :, 2]) / d_W[k, :, 2]
            x = P[:, 0] - c_W[k, :, 0] - lam * d_W[k, :, 0]
            y = P[:, 1] - c_W[k, :, 1] - lam * d_W[k, :, 1]
        gx = (np.floor((x - lo_xy[0]) / o.cell_m).astype(np.int64) + sx) // 2
        gy = (np.floor((y - lo_xy[1]) / o.cell_m).astype(np.int64) + sy) // 2
        inside = m & (gx * G[1] + gy == key)
        views = np.full(n_det, -1)
        views[det_idx[inside]] = ray_view[inside]
        sel = views >= 0
        if sel.sum() < o.min_inliers:
            continue
        p0 = np.array([np.median(x[inside]), np.median(y[inside]), pz])
        R0 = Rs[k]
        res = resect(
            model,
            views[sel],
            uv[sel],
            0.05,
            leds_W[led[sel]],
            initial=(R0, p0),
            huber_k=2.0,
            max_iter=100,
        )
        if not res.converged:
            continue
        R, t = np.asarray(res.R), np.asarray(res.t)
        for _ in range(2):
            views, err = _assign_by_prediction(model, R, t, leds_W, led, sensor, uv)
            sel = (views >= 0) & (err < 4 * o.inlier_tol)
            if sel.sum() < o.min_inliers:
                break
            res = resect(
                model,
                views[sel],
                uv[sel],
                o.inlier_tol,
                leds_W[led[sel]],
                initial=(R, t),
                huber_k=2.0,
                max_iter=100,
            )
            if not res.converged:
                break
            R, t = np.asarray(res.R), np.asarray(res.t)
        views, err = _assign_by_prediction(model, R, t, leds_W, led, sensor, uv)
        inl = (views >= 0) & (err < o.inlier_tol)
        if inl.sum() >= o.min_inliers and inl.sum() >= o.min_fraction * n_det:
            views = np.where(inl, views, -1)
            rms = float(np.sqrt(np.mean(err[inl] ** 2)))
            return Acquisition(R, t, views, int(inl.sum()), rms)
    return None
