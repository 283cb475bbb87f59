"""Tracking factors: head pose (+ velocity) projection on known LEDs, constant-velocity motion.

Variables (keys from ``hiball_graph.keys``)
- ``X(i)``: ``gtsam.Pose3`` world_from_head at the state time t_i (p_W = R p_H + t, metres).
- ``V(i)``: 6-vector body twist [omega (rad/s), v (m/s)] in GTSAM's Pose3 tangent convention, so
  that the pose at t_i + tau is X_i Exp(tau V_i) (constant body twist over the interval: a screw
  motion). omega is the body angular rate (the ``w*`` columns of ``truth_trajectory``); the
  origin's world velocity is R_i v.

Projection factor (``projection_factor``): N sightings (view, known LED position in W, measured
ideal (u, v), sigma per axis) taken at times t_i + tau_k, stacked in one factor of dimension 2N
(one Python call per linearization instead of N; the sum of squares is that of N separate
factors). Error e_k = h(X_i Exp(tau_k V_i), view_k, led_k) - uv_k in normalized sensor units,
whitened by a diagonal noise model of the sigmas. With ``velocity_key=None`` (all tau = 0) the
factor is unary on the pose. Jacobians are analytic (``head.project``): with X_s = X Exp(tau V),
d h / d X = J_s Ad(Exp(-tau V)) and d h / d V = tau J_s J_r(tau V) (J_r: SE(3) right Jacobian,
``gtsam.Pose3.ExpmapDerivative``), J_s the pose Jacobian at X_s, all in the right-perturbation
tangent [omega, v]. Behind the lens (depth <= 0) the error is a constant ``BEHIND_ERROR`` per axis
with zero Jacobians (as GTSAM's projection factors do by default), so the optimizer is not pulled
toward a mirror solution.

Constant-velocity factor (``constant_velocity_factor``) between (X_i, V_i) and (X_j, V_j),
dt = t_j - t_i > 0: e = [Log(X_i^-1 X_j) - dt V_i ; V_j - V_i] (12), the white-noise-acceleration
model of SCAAT (thesis eq. 2.5-2.9, 2.15) on SE(3) (the GP-prior correction term
J_r^-1(Log(.)) V_j is dropped: dt is milliseconds). Its covariance is the discretized Q(dt) of a
continuous white acceleration with spectral densities q (per component of the twist, body frame):
[[dt^3/3 Qc, dt^2/2 Qc], [dt^2/2 Qc, dt Qc]]. Jacobians: d e1 / d X_j = J_r^-1(e1 + dt V_i)
(``Pose3.LogmapDerivative``), d e1 / d X_i = -J_r^-1 Ad(D^-1) with D = X_i^-1 X_j,
d e1 / d V_i = -dt I, d e2 / d V_j = I, d e2 / d V_i = -I.
"""

from __future__ import annotations

import gtsam
import numpy as np

from hiball_graph.head import HeadModel, project

__all__ = [
    "BEHIND_ERROR",
    "constant_velocity_covariance",
    "constant_velocity_error",
    "constant_velocity_factor",
    "projection_error",
    "projection_factor",
]

BEHIND_ERROR = 2.0  # normalized units per axis for an LED behind its lens (the sensor is [-1, 1])


def _poses_at(pose: gtsam.Pose3, twist: np.ndarray | None, tau: np.ndarray):
    """R (N,3,3), t (N,3) of X Exp(tau_k V) and, if twist is given, the per-sighting
    Ad(Exp(-tau V)) and tau J_r(tau V) (N, 6, 6) factors of the chain rule."""
    n = len(tau)
    if twist is None or not np.any(tau):
        R = np.broadcast_to(pose.rotation().matrix(), (n, 3, 3))
        t = np.broadcast_to(pose.translation(), (n, 3))
        return R, t, None, None
    R = np.empty((n, 3, 3))
    t = np.empty((n, 3))
    ad = np.empty((n, 6, 6))
    jv = np.empty((n, 6, 6))
    for k in range(n):
        xi = tau[k] * twist
        E = gtsam.Pose3.Expmap(xi)
        Xs = pose.compose(E)
        R[k] = Xs.rotation().matrix()
        t[k] = Xs.translation()
        ad[k] = E.inverse().AdjointMap()
        jv[k] = tau[k] * gtsam.Pose3.ExpmapDerivative(xi)
    return R, t, ad, jv


def projection_error(
    model: HeadModel,
    views: np.ndarray,
    leds_W: np.ndarray,
    uv: np.ndarray,
    pose: gtsam.Pose3,
    twist: np.ndarray | None = None,
    tau: np.ndarray | None = None,
    jacobians: bool = False,
):
    """Unwhitened stacked error (2N,) of N sightings and, if asked, its Jacobians (2N, 6) w.r.t.
    the pose and (2N, 6) w.r.t. the twist (None without a twist). See the module docstring."""
    n = len(views)
    tau = np.zeros(n) if tau is None else np.asarray(tau, dtype=float)
    R, t, ad, jv = _poses_at(pose, twist, tau)
    pr = project(model, views, R, t, leds_W, jacobians=jacobians)
    behind = ~(pr.depth > 0)
    err = pr.uv - uv
    err[behind] = BEHIND_ERROR
    if not jacobians:
        return err.reshape(-1), None, None
    Js = pr.J_pose.copy()
    Js[behind] = 0.0
    if ad is None:
        JX = Js
        JV = None if twist is None else np.zeros((n, 2, 6))
    else:
        JX = Js @ ad
        JV = Js @ jv
    return (
        err.reshape(-1),
        JX.reshape(2 * n, 6),
        None if JV is None else JV.reshape(2 * n, 6),
    )


def projection_factor(
    model: HeadModel,
    views: np.ndarray,
    leds_W: np.ndarray,
    uv: np.ndarray,
    sigma: np.ndarray,
    pose_key: int,
    velocity_key: int | None = None,
    tau: np.ndarray | None = None,
    robust_k: float | None = None,
) -> gtsam.CustomFactor:
    """One factor for N sightings of known LEDs on pose ``pose_key`` (and twist ``velocity_key``).

    views (N,), leds_W (N, 3) m in W, uv (N, 2) ideal sensor coordinates, sigma (N,) or (N, 2)
    per axis, tau (N,) s: sighting time minus the state time (needs ``velocity_key`` if nonzero).
    ``robust_k`` wraps the noise model in a Huber m-estimator with that threshold (in sigmas).
    """
    views = np.asarray(views, dtype=np.int64).reshape(-1)
    n = len(views)
    leds_W = np.asarray(leds_W, dtype=float).reshape(n, 3).copy()
    uv = np.asarray(uv, dtype=float).reshape(n, 2).copy()
    sig = np.broadcast_to(np.asarray(sigma, dtype=float).reshape(n, -1), (n, 2)).reshape(-1)
    tau = np.zeros(n) if tau is None else np.asarray(tau, dtype=float).reshape(n).copy()
    if velocity_key is None and np.any(tau):
        raise ValueError("projection_factor: nonzero tau needs a velocity key")
    noise = gtsam.noiseModel.Diagonal.Sigmas(sig.copy())
    if robust_k is not None:
        noise = gtsam.noiseModel.Robust.Create(
            gtsam.noiseModel.mEstimator.Huber.Create(robust_k), noise
        )

    if velocity_key is None:

        def error_pose(this: gtsam.CustomFactor, values: gtsam.Values, H: list[np.ndarray]):
            pose = values.atPose3(pose_key)
            err, JX, _ = projection_error(
                model, views, leds_W, uv, pose, None, None, jacobians=H is not None
            )
            if H is not None:
                H[0] = np.asfortranarray(JX)
            return err

        return gtsam.CustomFactor(noise, [pose_key], error_pose)

    def error_pose_twist(this: gtsam.CustomFactor, values: gtsam.Values, H: list[np.ndarray]):
        pose = values.atPose3(pose_key)
        twist = values.atVector(velocity_key)
        err, JX, JV = projection_error(
            model, views, leds_W, uv, pose, twist, tau, jacobians=H is not None
        )
        if H is not None:
            H[0] = np.asfortranarray(JX)
            H[1] = np.asfortranarray(JV)
        return err

    return gtsam.CustomFactor(noise, [pose_key, velocity_key], error_pose_twist)


def constant_velocity_covariance(dt: float, q: np.ndarray) -> np.ndarray:
    """Q(dt) (12, 12) of a white acceleration with spectral densities q (6,) of the twist
    [omega, v] ((rad/s)^2/s and (m/s)^2/s): blocks [[dt^3/3, dt^2/2], [dt^2/2, dt]] x diag(q)."""
    Qc = np.diag(np.asarray(q, dtype=float).reshape(6))
    return np.block([[dt**3 / 3 * Qc, dt**2 / 2 * Qc], [dt**2 / 2 * Qc, dt * Qc]])


def constant_velocity_error(
    X1: gtsam.Pose3,
    V1: np.ndarray,
    X2: gtsam.Pose3,
    V2: np.ndarray,
    dt: float,
    jacobians: bool = False,
):
    """Error (12,) of the constant-velocity model and, if asked, its four Jacobians (12, 6)
    w.r.t. X1, V1, X2, V2 (see the module docstring)."""
    D = X1.between(X2)
    log = gtsam.Pose3.Logmap(D)
    err = np.concatenate([log - dt * V1, V2 - V1])
    if not jacobians:
        return err, None
    Jinv = gtsam.Pose3.LogmapDerivative(log)
    I6 = np.eye(6)
    Z6 = np.zeros((6, 6))
    JX1 = np.vstack([-Jinv @ D.inverse().AdjointMap(), Z6])
    JV1 = np.vstack([-dt * I6, -I6])
    JX2 = np.vstack([Jinv, Z6])
    JV2 = np.vstack([Z6, I6])
    return err, (JX1, JV1, JX2, JV2)


def constant_velocity_factor(
    x1: int, v1: int, x2: int, v2: int, dt: float, q: np.ndarray
) -> gtsam.CustomFactor:
    """Constant-velocity factor between states (x1, v1) and (x2, v2), dt s apart, process noise
    spectral densities q (6,) for [omega, v] (see ``constant_velocity_covariance``)."""
    if not dt > 0:
        raise ValueError(f"constant_velocity_factor: dt must be > 0, got {dt}")
    noise = gtsam.noiseModel.Gaussian.Covariance(constant_velocity_covariance(dt, q))

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list[np.ndarray]):
        err, J = constant_velocity_error(
            values.atPose3(x1),
            values.atVector(v1),
            values.atPose3(x2),
            values.atVector(v2),
            dt,
            jacobians=H is not None,
        )
        if H is not None:
            for k in range(4):
                H[k] = np.asfortranarray(J[k])
        return err

    return gtsam.CustomFactor(noise, [x1, v1, x2, v2], error)
