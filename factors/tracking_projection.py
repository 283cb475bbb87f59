"""Projection factor of the tracker: N sightings of KNOWN LEDs on one (pose, velocity) state.

Variables: ``X(i)`` ``gtsam.Pose3`` world_from_head, ``V(i)`` [omega (body, rad/s), v (W, m/s)]
(``factors.motion``); optionally ``L(j)`` LED positions (Point3, W, m) for the online map
refinement. Each sighting k (view, LED d_k in W, measured ideal (u, v), sigma per axis) is taken
at t_i + tau_k (tau_k <= 0: before the state), at the pose extrapolated by the motion model:
R_k = R Exp(tau_k omega), p_k = p + tau_k v. The N sightings are stacked in one factor of
dimension 2N (one Python call per linearization instead of N; the sum of squares is that of N
separate factors): e_k = h(R_k, p_k, d_k) - uv_k in normalized sensor units, whitened by a
diagonal noise model of the sigmas (or a full covariance), optionally robust (Huber).

Jacobians (analytic): with H_theta (2x3, body rotation at R_k) and H_p (2x3, W position) from
``kernels.project_one``, and Pose3 perturbation [dtheta, dt] (R' = R Exp(dtheta), p' = p + R dt):
d e / d X = [H_theta Exp(tau omega)^T, H_p R], d e / d V = [tau H_theta J_r(tau omega), tau H_p],
d e / d d_k = -H_p. Behind the lens (depth <= 0) a sighting's error is ``head.behind_camera_error``
(2 fx of its view per axis) with zero Jacobians, as GTSAM's own projection factors. The
per-sighting math is scalar Python (``kernels``), ~4x cheaper per call than ``head.project``.
"""

from __future__ import annotations

import gtsam
import numpy as np

from hiball_graph.head import behind_camera_error
from hiball_graph.kernels import project_one, quat_exp_mul, rotate_row_by, row_times_jr

__all__ = ["projection_error_world", "projection_factor_world", "stacked_noise"]


def stacked_noise(
    sigmas: np.ndarray, robust_k: float | None = None, covariance: np.ndarray | None = None
) -> gtsam.noiseModel.Base:
    """Noise of a stacked factor: diag(sigmas (2N,)^2) or a full ``covariance`` (2N, 2N),
    optionally wrapped in a Huber m-estimator of threshold ``robust_k`` (in sigmas)."""
    if covariance is None:
        noise = gtsam.noiseModel.Diagonal.Sigmas(np.array(sigmas, dtype=float))
    else:
        noise = gtsam.noiseModel.Gaussian.Covariance(np.asarray(covariance, dtype=float))
    if robust_k is not None:
        noise = gtsam.noiseModel.Robust.Create(
            gtsam.noiseModel.mEstimator.Huber.Create(robust_k), noise
        )
    return noise


def projection_error_world(
    views_c,
    views: np.ndarray | list,
    leds_W: np.ndarray | list,
    uv: np.ndarray | list,
    pose: gtsam.Pose3,
    twist: np.ndarray | None = None,
    tau: np.ndarray | list | None = None,
    jacobians: bool = False,
):
    """Unwhitened stacked error (2N,) of N sightings under the world model and, if asked, its
    Jacobians (2N, 6) w.r.t. the pose, (2N, 6) w.r.t. the twist (None without a twist) and
    (2N, 3) w.r.t. each sighting's LED (rows 2k, 2k+1 only; J_led (N, 2, 3)). ``views_c``: a
    ``kernels.ViewConstants`` of the head model. See the module docstring."""
    n = len(views)
    views = [int(v) for v in views]
    leds = np.asarray(leds_W, dtype=float).reshape(n, 3).tolist()
    uvl = np.asarray(uv, dtype=float).reshape(n, 2).tolist()
    taus = [0.0] * n if tau is None else [float(t) for t in tau]
    Rm = pose.rotation().matrix()
    rq = pose.rotation().toQuaternion()
    q0 = (rq.w(), rq.x(), rq.y(), rq.z())
    p0 = pose.translation().tolist()
    if twist is None:
        w0 = w1 = w2 = v0 = v1 = v2 = 0.0
    else:
        w0, w1, w2, v0, v1, v2 = np.asarray(twist, dtype=float).tolist()
    err = [0.0] * (2 * n)
    rows_th = []  # per sighting, 2 rows of H_theta and H_p
    for k in range(n):
        t = taus[k]
        q = quat_exp_mul(q0, t * w0, t * w1, t * w2) if t else q0
        x = [p0[0] + t * v0, p0[1] + t * v1, p0[2] + t * v2]
        (u, v), depth, H = project_one(views_c, views[k], q, x, leds[k])
        if depth > 0:
            err[2 * k] = u - uvl[k][0]
            err[2 * k + 1] = v - uvl[k][1]
            rows_th.append(H)
        else:
            err[2 * k] = err[2 * k + 1] = behind_camera_error(views_c.fx[views[k]])
            rows_th.append(None)
    err = np.array(err)
    if not jacobians:
        return err, None, None, None
    JX = np.zeros((2 * n, 6))
    JV = None if twist is None else np.zeros((2 * n, 6))
    Jd = np.zeros((n, 2, 3))
    Hp = np.zeros((2 * n, 3))
    for k in range(n):
        H = rows_th[k]
        if H is None:
            continue
        t = taus[k]
        for r in range(2):
            o = 6 * r
            hp = H[o : o + 3]  # d h / d p (W); the LED's is its negative
            h0, h1, h2 = H[o + 3], H[o + 4], H[o + 5]
            Hp[2 * k + r] = hp
            Jd[k, r] = (-hp[0], -hp[1], -hp[2])
            if t:
                JX[2 * k + r, 0:3] = rotate_row_by(h0, h1, h2, t * w0, t * w1, t * w2)
                JV[2 * k + r, 0:3] = [
                    t * c for c in row_times_jr(h0, h1, h2, t * w0, t * w1, t * w2)
                ]
                JV[2 * k + r, 3:6] = (t * hp[0], t * hp[1], t * hp[2])
            else:
                JX[2 * k + r, 0:3] = (h0, h1, h2)
    JX[:, 3:6] = Hp @ Rm
    return err, JX, JV, Jd


def projection_factor_world(
    views_c,
    views: np.ndarray,
    leds_W: np.ndarray,
    uv: np.ndarray,
    sigma: np.ndarray,
    pose_key: int,
    velocity_key: int,
    tau: np.ndarray,
    led_keys: list[int] | None = None,
    robust_k: float | None = None,
    covariance: np.ndarray | None = None,
) -> gtsam.CustomFactor:
    """One factor for N sightings on (pose, twist) under the world model (module docstring).

    ``led_keys``: None for a fixed map (``leds_W`` are constants), else one Point3 key per
    sighting (repeats allowed): the LEDs are variables and ``leds_W`` is ignored.
    ``covariance`` (2N, 2N): a full noise covariance replacing diag(sigma^2).
    """
    views = [int(v) for v in np.asarray(views).reshape(-1)]
    n = len(views)
    leds_W = np.asarray(leds_W, dtype=float).reshape(n, 3).copy()
    uv = np.asarray(uv, dtype=float).reshape(n, 2).copy()
    sig = np.broadcast_to(np.asarray(sigma, dtype=float).reshape(n, -1), (n, 2)).reshape(-1)
    tau = [float(t) for t in np.asarray(tau, dtype=float).reshape(n)]
    noise = stacked_noise(sig, robust_k, covariance)
    uniq = [] if led_keys is None else list(dict.fromkeys(int(k) for k in led_keys))
    slot = [] if led_keys is None else [uniq.index(int(k)) for k in led_keys]

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list[np.ndarray]):
        pts = leds_W if led_keys is None else np.array([values.atPoint3(k) for k in uniq])[slot]
        err, JX, JV, Jd = projection_error_world(
            views_c,
            views,
            pts,
            uv,
            values.atPose3(pose_key),
            values.atVector(velocity_key),
            tau,
            jacobians=H is not None,
        )
        if H is not None:
            H[0] = np.asfortranarray(JX)
            H[1] = np.asfortranarray(JV)
            for u in range(len(uniq)):  # each LED variable: the rows of its sightings
                J = np.zeros((2 * n, 3), order="F")
                for k in range(n):
                    if slot[k] == u:
                        J[2 * k : 2 * k + 2] = Jd[k]
                H[2 + u] = J
        return err

    return gtsam.CustomFactor(noise, [pose_key, velocity_key, *uniq], error)
