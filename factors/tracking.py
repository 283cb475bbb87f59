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
J_r^-1(Log(.)) V_j is dropped: dt is milliseconds).

Two motion models share these variables: the *screw* model above (``projection_factor``,
``constant_velocity_factor``: V a body twist) and the *world* model (``*_world`` functions, section
at the end of this file: V = [body omega, v in W], SCAAT's model), which the iSAM2 tracker uses. Its covariance is the discretized Q(dt) of a
continuous white acceleration with spectral densities q (per component of the twist, body frame):
[[dt^3/3 Qc, dt^2/2 Qc], [dt^2/2 Qc, dt Qc]]. Jacobians: d e1 / d X_j = J_r^-1(e1 + dt V_i)
(``Pose3.LogmapDerivative``), d e1 / d X_i = -J_r^-1 Ad(D^-1) with D = X_i^-1 X_j,
d e1 / d V_i = -dt I, d e2 / d V_j = I, d e2 / d V_i = -I.
"""

from __future__ import annotations

import functools
import math

import gtsam
import numpy as np

from hiball_graph.head import HeadModel, project

__all__ = [
    "BEHIND_ERROR",
    "constant_velocity_covariance",
    "constant_velocity_error",
    "constant_velocity_error_world",
    "constant_velocity_factor",
    "constant_velocity_factor_world",
    "gp_interpolation_coefficients",
    "intra_state_covariance",
    "projection_error",
    "projection_error_interp",
    "projection_error_world",
    "projection_factor",
    "projection_factor_interp",
    "projection_factor_world",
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


def _two_state_factor(noise, x1: int, v1: int, x2: int, v2: int, error_fn) -> gtsam.CustomFactor:
    """CustomFactor on (X1, V1, X2, V2) from ``error_fn(X1, V1, X2, V2, jacobians) -> (err, J)``,
    J the four Jacobians (filled into GTSAM's list in Fortran order only when asked)."""

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list[np.ndarray]):
        err, J = error_fn(
            values.atPose3(x1),
            values.atVector(v1),
            values.atPose3(x2),
            values.atVector(v2),
            H is not None,
        )
        if H is not None:
            for k in range(4):
                H[k] = np.asfortranarray(J[k])
        return err

    return gtsam.CustomFactor(noise, [x1, v1, x2, v2], error)


def constant_velocity_factor(
    x1: int, v1: int, x2: int, v2: int, dt: float, q: np.ndarray
) -> gtsam.CustomFactor:
    """Constant-velocity factor between states (x1, v1) and (x2, v2), dt s apart, process noise
    spectral densities q (6,) for [omega, v] (see ``constant_velocity_covariance``)."""
    if not dt > 0:
        raise ValueError(f"constant_velocity_factor: dt must be > 0, got {dt}")
    noise = gtsam.noiseModel.Gaussian.Covariance(constant_velocity_covariance(dt, q))

    return _two_state_factor(
        noise,
        x1,
        v1,
        x2,
        v2,
        lambda X1, V1, X2, V2, jac: constant_velocity_error(X1, V1, X2, V2, dt, jacobians=jac),
    )


# -- the "world" motion model: SCAAT's process model on the manifold ------------------------------
#
# Same variables X(i) (Pose3) and V(i) (6-vector), but V = [omega (rad/s, body), v (m/s, W)]: the
# pose at t_i + tau is (R Exp(tau omega), p + tau v), rotation and translation decoupled, exactly
# the constant-velocity model of SCAAT (thesis eq. 2.9: white angular acceleration in the body,
# white linear acceleration in W). The screw model above couples them (a body-frame v changes in
# W as the head turns, so white noise on it is not white acceleration of the origin); at 180
# deg/s and 1 m/s its apparent acceleration omega x v ~ 3 m/s^2 is as large as the true one.
#
# Projection (``projection_factor_world``): e_k = h(R_k, p_k, d_k) - uv_k with R_k = R Exp(tau_k
# omega), p_k = p + tau_k v. With H_theta (2x3, body rotation at R_k) and H_p (2x3, W position),
# Pose3 perturbation [dtheta, dt] (R' = R Exp(dtheta), p' = p + R dt):
#   d e / d X = [H_theta Exp(tau omega)^T, H_p R],  d e / d V = [tau H_theta J_r(tau omega), tau H_p],
#   d e / d d_k (optional LED variables, W) = -H_p.
# Behind the lens: ``BEHIND_ERROR`` with zero Jacobians, as above. The per-sighting math is scalar
# Python (``hiball_graph.tracking.common.project_one``), ~4x cheaper per call than ``head.project``.
#
# Motion (``constant_velocity_factor_world``): e = [Log(R_i^T R_j) - dt omega_i ; p_j - p_i -
# dt v_i ; V_j - V_i] (12), covariance ``constant_velocity_covariance(dt, q)`` (q = [q_omega]*3 +
# [q_v]*3; the translation block is isotropic, so W or body axes give the same Q). Jacobians:
# d e_rot / d X_j = [J_r^-1(phi), 0], d e_rot / d X_i = [-J_r^-1(phi) Exp(phi)^T, 0] (phi =
# Log(R_i^T R_j)), d e_pos / d X_j = [0, R_j], d e_pos / d X_i = [0, -R_i], constant V blocks.


def _rotate_row_by(r0, r1, r2, a, b, c):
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


def _row_times_jr(r0, r1, r2, a, b, c):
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
    ``ViewConstants`` of the head model. See the section comment above."""
    from hiball_graph.tracking.common import project_one, quat_exp_mul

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
            err[2 * k] = err[2 * k + 1] = BEHIND_ERROR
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
                JX[2 * k + r, 0:3] = _rotate_row_by(h0, h1, h2, t * w0, t * w1, t * w2)
                JV[2 * k + r, 0:3] = [
                    t * c for c in _row_times_jr(h0, h1, h2, t * w0, t * w1, t * w2)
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
    """One factor for N sightings on (pose, twist) under the world model (section comment).

    ``led_keys``: None for a fixed map (``leds_W`` are constants), else one Point3 key per
    sighting (repeats allowed): the LEDs are variables and ``leds_W`` is ignored.
    ``covariance`` (2N, 2N): a full noise covariance replacing diag(sigma^2) (e.g.
    ``intra_state_covariance``, which adds the motion between a sighting and its state).
    """
    views = [int(v) for v in np.asarray(views).reshape(-1)]
    n = len(views)
    leds_W = np.asarray(leds_W, dtype=float).reshape(n, 3).copy()
    uv = np.asarray(uv, dtype=float).reshape(n, 2).copy()
    sig = np.broadcast_to(np.asarray(sigma, dtype=float).reshape(n, -1), (n, 2)).reshape(-1)
    tau = [float(t) for t in np.asarray(tau, dtype=float).reshape(n)]
    if covariance is None:
        noise = gtsam.noiseModel.Diagonal.Sigmas(sig.copy())
    else:
        noise = gtsam.noiseModel.Gaussian.Covariance(np.asarray(covariance, dtype=float))
    if robust_k is not None:
        noise = gtsam.noiseModel.Robust.Create(
            gtsam.noiseModel.mEstimator.Huber.Create(robust_k), noise
        )
    if led_keys is None:

        def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list[np.ndarray]):
            err, JX, JV, _ = projection_error_world(
                views_c,
                views,
                leds_W,
                uv,
                values.atPose3(pose_key),
                values.atVector(velocity_key),
                tau,
                jacobians=H is not None,
            )
            if H is not None:
                H[0] = np.asfortranarray(JX)
                H[1] = np.asfortranarray(JV)
            return err

        return gtsam.CustomFactor(noise, [pose_key, velocity_key], error)

    uniq = list(dict.fromkeys(int(k) for k in led_keys))
    slot = [uniq.index(int(k)) for k in led_keys]

    def error_leds(this: gtsam.CustomFactor, values: gtsam.Values, H: list[np.ndarray]):
        pts = np.array([values.atPoint3(k) for k in uniq])[slot]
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
            for u in range(len(uniq)):
                J = np.zeros((2 * n, 3), order="F")
                for k in range(n):
                    if slot[k] == u:
                        J[2 * k : 2 * k + 2] = Jd[k]
                H[2 + u] = J
        return err

    return gtsam.CustomFactor(noise, [pose_key, velocity_key, *uniq], error_leds)


def intra_state_covariance(
    sigma: np.ndarray, tau: np.ndarray, H: np.ndarray, q: np.ndarray
) -> np.ndarray:
    """Noise covariance (2N, 2N) of N sightings at offsets tau_k <= 0 from their state, under
    the white-acceleration model: diag(sigma_k^2) plus the motion the constant-velocity
    extrapolation X_j (+) tau V_j misses, H_k C(tau_k, tau_l) diag(q) H_l^T, where for the
    integrated Wiener process run backward from the state, C = m^3/3 + |tau_k - tau_l| m^2/2,
    m = min(|tau_k|, |tau_l|) (0 for the sighting at the state time). H (N, 2, 6): d uv / d
    [theta (body), p (W)] at the sighting (``projection_error_world``'s JX with its
    translation columns times R^T), q (6,) [q_omega]*3 + [q_v]*3. Without it the sightings of
    a state are taken as exact samples of a constant-velocity path, which over-trusts the
    older ones (at q_omega = 5 (rad/s)^2/s, 1.5 ms of white angular acceleration moves a sight
    line 1.5 m away by ~0.1 mm: as much as the measurement noise)."""
    sig = np.broadcast_to(np.asarray(sigma, float).reshape(len(tau), -1), (len(tau), 2))
    a = np.abs(np.asarray(tau, dtype=float))
    m = np.minimum(a[:, None], a[None, :])
    C = m**3 / 3 + np.abs(a[:, None] - a[None, :]) * m**2 / 2  # (N, N)
    Hq = H * np.asarray(q, dtype=float)  # (N, 2, 6): H diag(q)
    S = np.einsum("kai,lbi,kl->kalb", Hq, H, C).reshape(2 * len(a), 2 * len(a))
    S[np.diag_indices_from(S)] += sig.reshape(-1) ** 2
    return 0.5 * (S + S.T)


def constant_velocity_error_world(
    X1: gtsam.Pose3,
    V1: np.ndarray,
    X2: gtsam.Pose3,
    V2: np.ndarray,
    dt: float,
    jacobians: bool = False,
    _velocity_jacobians: tuple | None = None,
):
    """Error (12,) of the world constant-velocity model and, if asked, its four Jacobians
    (12, 6) w.r.t. X1, V1, X2, V2 (section comment above)."""
    R1, R2 = X1.rotation(), X2.rotation()
    D = R1.between(R2)
    phi = gtsam.Rot3.Logmap(D)
    V1 = np.asarray(V1, dtype=float)
    err = np.empty(12)
    err[0:3] = phi - dt * V1[0:3]
    err[3:6] = X2.translation() - X1.translation() - dt * V1[3:6]
    err[6:12] = np.asarray(V2, dtype=float) - V1
    if not jacobians:
        return err, None
    Jinv = gtsam.Rot3.LogmapDerivative(phi)
    JX1 = np.zeros((12, 6), order="F")
    JX2 = np.zeros((12, 6), order="F")
    JX1[0:3, 0:3] = -Jinv @ D.matrix().T
    JX1[3:6, 3:6] = -R1.matrix()
    JX2[0:3, 0:3] = Jinv
    JX2[3:6, 3:6] = R2.matrix()
    JV1, JV2 = _velocity_jacobians or _cv_world_velocity_jacobians(dt)
    return err, (JX1, JV1, JX2, JV2)


def _cv_world_velocity_jacobians(dt: float):
    JV1 = np.zeros((12, 6), order="F")
    JV1[0:6, 0:6] = -dt * np.eye(6)
    JV1[6:12, 0:6] = -np.eye(6)
    JV2 = np.zeros((12, 6), order="F")
    JV2[6:12, 0:6] = np.eye(6)
    return JV1, JV2


def constant_velocity_factor_world(
    x1: int, v1: int, x2: int, v2: int, dt: float, q: np.ndarray
) -> gtsam.CustomFactor:
    """World-model constant-velocity factor between (x1, v1) and (x2, v2), dt s apart, spectral
    densities q (6,) for [omega, v] (``constant_velocity_covariance``)."""
    if not dt > 0:
        raise ValueError(f"constant_velocity_factor_world: dt must be > 0, got {dt}")
    noise = gtsam.noiseModel.Gaussian.Covariance(constant_velocity_covariance(dt, q))
    JV1, JV2 = _cv_world_velocity_jacobians(dt)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list[np.ndarray]):
        X1, X2 = values.atPose3(x1), values.atPose3(x2)
        err, J = constant_velocity_error_world(
            X1, values.atVector(v1), X2, values.atVector(v2), dt, H is not None, (JV1, JV2)
        )
        if H is not None:
            H[0], H[1], H[2], H[3] = J[0], JV1, J[2], JV2
        return err

    return gtsam.CustomFactor(noise, [x1, v1, x2, v2], error)


# -- interpolated sightings (world model) ---------------------------------------------------------
#
# ``projection_factor_interp``: the sightings between states i and j (t_i < t <= t_j) are modelled
# at the white-acceleration prior's interpolated pose (Gaussian-process interpolation, as in
# Barfoot et al. 2014 "Batch continuous-time trajectory estimation as exactly sparse GP
# regression"), not by extrapolating state j alone: per axis, [x, v](t) = Lambda [x, v]_i +
# Psi [x, v]_j with Lambda = Phi(s) - Q(s) Phi(dt - s)^T Q(dt)^-1 Phi(dt), Psi = Q(s)
# Phi(dt - s)^T Q(dt)^-1 (s = t - t_i; the spectral density cancels, so one set of four scalar
# coefficients serves rotation and translation). Position p = a_x p_i + a_v v_i + b_x p_j + b_v
# v_j; rotation R_i Exp(a_v omega_i + b_x xi + b_v omega_j), xi = Log(R_i^T R_j) (the chart's
# J_r^-1(xi) on omega_j is dropped: |xi| ~ 1e-3 rad over a state interval). Exact for the linear
# part of the model, it keeps the information the sightings carry about the motion inside the
# interval consistent with the motion factor (extrapolating from j alone double-counts it).


def gp_interpolation_coefficients(s: np.ndarray, dt: float) -> np.ndarray:
    """(N, 4) coefficients (a_x, a_v, b_x, b_v) of the interpolated position at s in (0, dt].
    Cached on (s, dt) rounded to 1 ns: at a fixed sighting rate the pattern repeats."""
    key = (round(float(dt), 9), tuple(round(float(x), 9) for x in np.asarray(s).reshape(-1)))
    return np.array(_gp_coefficients(*key))


@functools.lru_cache(maxsize=256)
def _gp_coefficients(dt: float, s: tuple) -> tuple:

    def Phi(a):
        return np.array([[1.0, a], [0.0, 1.0]])

    def Q(a):
        return np.array([[a**3 / 3, a**2 / 2], [a**2 / 2, a]])

    Qi = np.linalg.inv(Q(dt))
    out = []
    for sk in s:
        Psi = Q(sk) @ Phi(dt - sk).T @ Qi
        Lam = Phi(sk) - Psi @ Phi(dt)
        out.append((float(Lam[0, 0]), float(Lam[0, 1]), float(Psi[0, 0]), float(Psi[0, 1])))
    return tuple(out)


def projection_error_interp(
    views_c,
    views,
    leds_W: np.ndarray,
    uv: np.ndarray,
    X1: gtsam.Pose3,
    V1: np.ndarray,
    X2: gtsam.Pose3,
    V2: np.ndarray,
    coef: np.ndarray,
    jacobians: bool = False,
):
    """Unwhitened stacked error (2N,) of N sightings at interpolated poses between (X1, V1)
    and (X2, V2) (section comment), and if asked the Jacobians (2N, 6) w.r.t. X1, V1, X2, V2.
    Per sighting, scalar Python; with rows r of d h / d theta at the sighting's rotation
    R_1 Exp(phi): d / d theta_1 = r Exp(phi)^T - b_x r J_r(phi) J_r^-1(xi) Exp(xi)^T,
    d / d omega_1 = a_v r J_r(phi), d / d theta_2 = b_x r J_r(phi) J_r^-1(xi),
    d / d omega_2 = b_v r J_r(phi); translations: a_x H_p R_1, a_v H_p, b_x H_p R_2, b_v H_p."""
    from hiball_graph.tracking.common import project_one, quat_exp_mul

    n = len(views)
    R1, R2 = X1.rotation(), X2.rotation()
    xi = gtsam.Rot3.Logmap(R1.between(R2))
    x0, x1, x2 = xi.tolist()
    w10, w11, w12, v10, v11, v12 = np.asarray(V1, dtype=float).tolist()
    w20, w21, w22, v20, v21, v22 = np.asarray(V2, dtype=float).tolist()
    p10, p11, p12 = X1.translation().tolist()
    p20, p21, p22 = X2.translation().tolist()
    rq = R1.toQuaternion()
    q1 = (rq.w(), rq.x(), rq.y(), rq.z())
    leds = np.asarray(leds_W, dtype=float).reshape(n, 3).tolist()
    err = np.empty(2 * n)
    if jacobians:
        Jxi = gtsam.Rot3.LogmapDerivative(xi)
        G2 = (Jxi @ gtsam.Rot3.Expmap(xi).matrix().T).tolist()
        Jxi = Jxi.tolist()
        rot = np.zeros((4, 2 * n, 3))
        Hp = np.zeros((2 * n, 3))
        cw = np.zeros((4, 2 * n))  # per-row translation weights a_x, a_v, b_x, b_v
    for k in range(n):
        ax, av, bx, bv = coef[k]
        f0 = av * w10 + bx * x0 + bv * w20
        f1 = av * w11 + bx * x1 + bv * w21
        f2 = av * w12 + bx * x2 + bv * w22
        pk = [
            ax * p10 + av * v10 + bx * p20 + bv * v20,
            ax * p11 + av * v11 + bx * p21 + bv * v21,
            ax * p12 + av * v12 + bx * p22 + bv * v22,
        ]
        (u, v), depth, H = project_one(
            views_c, int(views[k]), quat_exp_mul(q1, f0, f1, f2), pk, leds[k]
        )
        if not depth > 0:
            err[2 * k] = err[2 * k + 1] = BEHIND_ERROR
            continue
        err[2 * k] = u - uv[k][0]
        err[2 * k + 1] = v - uv[k][1]
        if not jacobians:
            continue
        for r in range(2):
            o = 6 * r
            row = 2 * k + r
            Hp[row] = H[o : o + 3]
            cw[:, row] = (ax, av, bx, bv)
            h0, h1, h2 = H[o + 3], H[o + 4], H[o + 5]
            e = _rotate_row_by(h0, h1, h2, f0, f1, f2)
            g0, g1, g2 = _row_times_jr(h0, h1, h2, f0, f1, f2)
            gG = [g0 * G2[0][c] + g1 * G2[1][c] + g2 * G2[2][c] for c in range(3)]
            gJ = [g0 * Jxi[0][c] + g1 * Jxi[1][c] + g2 * Jxi[2][c] for c in range(3)]
            rot[0, row] = (e[0] - bx * gG[0], e[1] - bx * gG[1], e[2] - bx * gG[2])
            rot[1, row] = (av * g0, av * g1, av * g2)
            rot[2, row] = (bx * gJ[0], bx * gJ[1], bx * gJ[2])
            rot[3, row] = (bv * g0, bv * g1, bv * g2)
    if not jacobians:
        return err, None
    J = [np.empty((2 * n, 6)) for _ in range(4)]
    for m in range(4):
        J[m][:, 0:3] = rot[m]
        J[m][:, 3:6] = cw[m][:, None] * Hp
    J[0][:, 3:6] = J[0][:, 3:6] @ R1.matrix()
    J[2][:, 3:6] = J[2][:, 3:6] @ R2.matrix()
    return err, J


def projection_factor_interp(
    views_c,
    views,
    leds_W: np.ndarray,
    uv: np.ndarray,
    sigma: np.ndarray,
    x1: int,
    v1: int,
    x2: int,
    v2: int,
    s: np.ndarray,
    dt: float,
    robust_k: float | None = None,
) -> gtsam.CustomFactor:
    """One factor for N sightings at times t_i + s_k (0 < s_k <= dt) between states (x1, v1)
    and (x2, v2) dt apart, on a fixed map (section comment)."""
    views = [int(v) for v in np.asarray(views).reshape(-1)]
    n = len(views)
    leds_W = np.asarray(leds_W, dtype=float).reshape(n, 3).copy()
    uv = np.asarray(uv, dtype=float).reshape(n, 2).tolist()
    sig = np.broadcast_to(np.asarray(sigma, dtype=float).reshape(n, -1), (n, 2)).reshape(-1)
    coef = gp_interpolation_coefficients(np.asarray(s, dtype=float), dt)
    noise = gtsam.noiseModel.Diagonal.Sigmas(sig.copy())
    if robust_k is not None:
        noise = gtsam.noiseModel.Robust.Create(
            gtsam.noiseModel.mEstimator.Huber.Create(robust_k), noise
        )

    return _two_state_factor(
        noise,
        x1,
        v1,
        x2,
        v2,
        lambda X1, V1, X2, V2, jac: projection_error_interp(
            views_c, views, leds_W, uv, X1, V1, X2, V2, coef, jacobians=jac
        ),
    )
