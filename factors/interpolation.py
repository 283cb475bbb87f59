"""Interpolated projection factor of the tracker: sightings between two states (world model).

The sightings between states i and j (t_i < t <= t_j) are modelled at the white-acceleration
prior's interpolated pose (Gaussian-process interpolation, as in Barfoot et al. 2014 "Batch
continuous-time trajectory estimation as exactly sparse GP regression"), not by extrapolating
state j alone: per axis, [x, v](t) = Lambda [x, v]_i + Psi [x, v]_j with Lambda = Phi(s) - Q(s)
Phi(dt - s)^T Q(dt)^-1 Phi(dt), Psi = Q(s) Phi(dt - s)^T Q(dt)^-1 (s = t - t_i; the spectral
density cancels, so one set of four scalar coefficients serves rotation and translation).
Position p = a_x p_i + a_v v_i + b_x p_j + b_v v_j; rotation R_i Exp(a_v omega_i + b_x xi + b_v
omega_j), xi = Log(R_i^T R_j) (the chart's J_r^-1(xi) on omega_j is dropped: |xi| ~ 1e-3 rad
over a state interval). Exact for the linear part of the model, it keeps the information the
sightings carry about the motion inside the interval consistent with the motion factor
(``factors.motion``; extrapolating from j alone double-counts it).

Variables as in ``factors.motion``: (X_i, V_i, X_j, V_j); LEDs fixed (known map). The N
sightings are stacked in one factor (2N), error e_k = h(pose_k, led_k) - uv_k (normalized sensor
units), diagonal noise of the sigmas, optionally Huber. Behind the lens: ``head.behind_camera_error``
(2 fx of the view per axis) with zero Jacobians.
"""

from __future__ import annotations

import functools

import gtsam
import numpy as np

from hiball_graph.factors.tracking_projection import stacked_noise
from hiball_graph.head import behind_camera_error
from hiball_graph.kernels import project_one, quat_exp_mul, rotate_row_by, row_times_jr

__all__ = [
    "gp_interpolation_coefficients",
    "gp_interpolation_coefficients_ca",
    "projection_error_interp",
    "projection_error_interp_ca",
    "projection_factor_interp",
    "projection_factor_interp_ca",
]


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
    and (X2, V2) (module docstring), and if asked the Jacobians (2N, 6) w.r.t. X1, V1, X2, V2.
    Per sighting, scalar Python; with rows r of d h / d theta at the sighting's rotation
    R_1 Exp(phi): d / d theta_1 = r Exp(phi)^T - b_x r J_r(phi) J_r^-1(xi) Exp(xi)^T,
    d / d omega_1 = a_v r J_r(phi), d / d theta_2 = b_x r J_r(phi) J_r^-1(xi),
    d / d omega_2 = b_v r J_r(phi); translations: a_x H_p R_1, a_v H_p, b_x H_p R_2, b_v H_p."""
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
            err[2 * k] = err[2 * k + 1] = behind_camera_error(views_c.fx[int(views[k])])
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
            e = rotate_row_by(h0, h1, h2, f0, f1, f2)
            g0, g1, g2 = row_times_jr(h0, h1, h2, f0, f1, f2)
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
    and (x2, v2) dt apart, on a fixed map (module docstring)."""
    views = [int(v) for v in np.asarray(views).reshape(-1)]
    n = len(views)
    leds_W = np.asarray(leds_W, dtype=float).reshape(n, 3).copy()
    uv = np.asarray(uv, dtype=float).reshape(n, 2).tolist()
    sig = np.broadcast_to(np.asarray(sigma, dtype=float).reshape(n, -1), (n, 2)).reshape(-1)
    coef = gp_interpolation_coefficients(np.asarray(s, dtype=float), dt)
    noise = stacked_noise(sig, robust_k)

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


# -- constant acceleration (white jerk) ------------------------------------------------------
# With the states (X, V, A) of ``factors.motion``'s constant-acceleration model the same GP
# interpolation runs on [x, v, a] per axis (3x3 Phi and white-jerk Q): position p = a_x p_i +
# a_v v_i + a_a a_i + b_x p_j + b_v v_j + b_a a_j; rotation R_i Exp(a_v omega_i + a_a alpha_i +
# b_x xi + b_v omega_j + b_a alpha_j). The coefficients are computed at unit interval (well
# conditioned) and scaled by dt, dt^2.
def gp_interpolation_coefficients_ca(s: np.ndarray, dt: float) -> np.ndarray:
    """(N, 6) coefficients (a_x, a_v, a_a, b_x, b_v, b_a) of the interpolated position at s in
    (0, dt] under a white jerk. Cached like ``gp_interpolation_coefficients``."""
    key = (round(float(dt), 9), tuple(round(float(x), 9) for x in np.asarray(s).reshape(-1)))
    return np.array(_gp_coefficients_ca(*key))


@functools.lru_cache(maxsize=256)
def _gp_coefficients_ca(dt: float, s: tuple) -> tuple:

    def Phi(a):
        return np.array([[1.0, a, a * a / 2], [0.0, 1.0, a], [0.0, 0.0, 1.0]])

    def Q(a):
        return np.array(
            [
                [a**5 / 20, a**4 / 8, a**3 / 6],
                [a**4 / 8, a**3 / 3, a**2 / 2],
                [a**3 / 6, a**2 / 2, a],
            ]
        )

    Qi = np.linalg.inv(Q(1.0))
    scale = np.array([1.0, dt, dt * dt])
    out = []
    for sk in s:
        u = sk / dt
        Psi = Q(u) @ Phi(1.0 - u).T @ Qi
        Lam = Phi(u) - Psi @ Phi(1.0)
        out.append(tuple((Lam[0] * scale).tolist() + (Psi[0] * scale).tolist()))
    return tuple(out)


def projection_error_interp_ca(
    views_c,
    views,
    leds_W: np.ndarray,
    uv: np.ndarray,
    X1: gtsam.Pose3,
    V1: np.ndarray,
    A1: np.ndarray,
    X2: gtsam.Pose3,
    V2: np.ndarray,
    A2: np.ndarray,
    coef: np.ndarray,
    jacobians: bool = False,
):
    """Unwhitened stacked error (2N,) of N sightings at the constant-acceleration interpolated
    poses between (X1, V1, A1) and (X2, V2, A2), and if asked the Jacobians (2N, 6) w.r.t. X1,
    V1, A1, X2, V2, A2: as ``projection_error_interp``'s, with d / d alpha_1 = a_a r J_r(phi),
    d / d alpha_2 = b_a r J_r(phi) and the translations a_a H_p, b_a H_p."""
    n = len(views)
    R1, R2 = X1.rotation(), X2.rotation()
    xi = gtsam.Rot3.Logmap(R1.between(R2))
    x0, x1, x2 = xi.tolist()
    w10, w11, w12, v10, v11, v12 = np.asarray(V1, dtype=float).tolist()
    w20, w21, w22, v20, v21, v22 = np.asarray(V2, dtype=float).tolist()
    al10, al11, al12, c10, c11, c12 = np.asarray(A1, dtype=float).tolist()
    al20, al21, al22, c20, c21, c22 = np.asarray(A2, dtype=float).tolist()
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
        rot = np.zeros((6, 2 * n, 3))
        Hp = np.zeros((2 * n, 3))
        cw = np.zeros((6, 2 * n))  # per-row translation weights
    for k in range(n):
        ax, av, aa, bx, bv, ba = coef[k]
        f0 = av * w10 + aa * al10 + bx * x0 + bv * w20 + ba * al20
        f1 = av * w11 + aa * al11 + bx * x1 + bv * w21 + ba * al21
        f2 = av * w12 + aa * al12 + bx * x2 + bv * w22 + ba * al22
        pk = [
            ax * p10 + av * v10 + aa * c10 + bx * p20 + bv * v20 + ba * c20,
            ax * p11 + av * v11 + aa * c11 + bx * p21 + bv * v21 + ba * c21,
            ax * p12 + av * v12 + aa * c12 + bx * p22 + bv * v22 + ba * c22,
        ]
        (u, v), depth, H = project_one(
            views_c, int(views[k]), quat_exp_mul(q1, f0, f1, f2), pk, leds[k]
        )
        if not depth > 0:
            err[2 * k] = err[2 * k + 1] = behind_camera_error(views_c.fx[int(views[k])])
            continue
        err[2 * k] = u - uv[k][0]
        err[2 * k + 1] = v - uv[k][1]
        if not jacobians:
            continue
        for r in range(2):
            o = 6 * r
            row = 2 * k + r
            Hp[row] = H[o : o + 3]
            cw[:, row] = (ax, av, aa, bx, bv, ba)
            h0, h1, h2 = H[o + 3], H[o + 4], H[o + 5]
            e = rotate_row_by(h0, h1, h2, f0, f1, f2)
            g0, g1, g2 = row_times_jr(h0, h1, h2, f0, f1, f2)
            gG = [g0 * G2[0][c] + g1 * G2[1][c] + g2 * G2[2][c] for c in range(3)]
            gJ = [g0 * Jxi[0][c] + g1 * Jxi[1][c] + g2 * Jxi[2][c] for c in range(3)]
            rot[0, row] = (e[0] - bx * gG[0], e[1] - bx * gG[1], e[2] - bx * gG[2])
            rot[1, row] = (av * g0, av * g1, av * g2)
            rot[2, row] = (aa * g0, aa * g1, aa * g2)
            rot[3, row] = (bx * gJ[0], bx * gJ[1], bx * gJ[2])
            rot[4, row] = (bv * g0, bv * g1, bv * g2)
            rot[5, row] = (ba * g0, ba * g1, ba * g2)
    if not jacobians:
        return err, None
    J = [np.empty((2 * n, 6)) for _ in range(6)]
    for m in range(6):
        J[m][:, 0:3] = rot[m]
        J[m][:, 3:6] = cw[m][:, None] * Hp
    J[0][:, 3:6] = J[0][:, 3:6] @ R1.matrix()
    J[3][:, 3:6] = J[3][:, 3:6] @ R2.matrix()
    return err, J


def projection_factor_interp_ca(
    views_c,
    views,
    leds_W: np.ndarray,
    uv: np.ndarray,
    sigma: np.ndarray,
    state_keys: tuple[int, int, int, int, int, int],
    s: np.ndarray,
    dt: float,
    robust_k: float | None = None,
) -> gtsam.CustomFactor:
    """One factor for N sightings at times t_i + s_k (0 < s_k <= dt) between the
    constant-acceleration states ``state_keys`` = (x1, v1, a1, x2, v2, a2), dt apart, on a fixed
    map (comment above)."""
    views = [int(v) for v in np.asarray(views).reshape(-1)]
    n = len(views)
    leds_W = np.asarray(leds_W, dtype=float).reshape(n, 3).copy()
    uv = np.asarray(uv, dtype=float).reshape(n, 2).tolist()
    sig = np.broadcast_to(np.asarray(sigma, dtype=float).reshape(n, -1), (n, 2)).reshape(-1)
    coef = gp_interpolation_coefficients_ca(np.asarray(s, dtype=float), dt)
    noise = stacked_noise(sig, robust_k)
    x1, v1, a1, x2, v2, a2 = (int(k) for k in state_keys)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list[np.ndarray]):
        err, J = projection_error_interp_ca(
            views_c,
            views,
            leds_W,
            uv,
            values.atPose3(x1),
            values.atVector(v1),
            values.atVector(a1),
            values.atPose3(x2),
            values.atVector(v2),
            values.atVector(a2),
            coef,
            H is not None,
        )
        if H is not None:
            for k in range(6):
                H[k] = np.asfortranarray(J[k])
        return err

    return gtsam.CustomFactor(noise, [x1, v1, a1, x2, v2, a2], error)
