"""Motion factors of the tracker: SCAAT's constant-velocity process model on the manifold, and a
constant-acceleration (white-jerk) one (below, ``constant_acceleration_*``).

Variables (keys from ``hiball_graph.keys``): ``X(i)`` ``gtsam.Pose3`` world_from_head at the state
time t_i (p_W = R p_H + p, m); ``V(i)`` the 6-vector [omega (rad/s, body), v (m/s, W)]. The pose at
t_i + tau is (R Exp(tau omega), p + tau v): rotation and translation decoupled, exactly the
constant-velocity model of SCAAT (thesis eq. 2.9: white angular acceleration in the body, white
linear acceleration in W).

Factor between (X_i, V_i) and (X_j, V_j), dt = t_j - t_i > 0: e = [Log(R_i^T R_j) - dt omega_i ;
p_j - p_i - dt v_i ; V_j - V_i] (12), covariance ``constant_velocity_covariance(dt, q)``: the
discretized Q(dt) of a continuous white acceleration with spectral densities q (per component,
q = [q_omega]*3 + [q_v]*3; the translation block is isotropic, so W or body axes give the same
Q): [[dt^3/3 Qc, dt^2/2 Qc], [dt^2/2 Qc, dt Qc]]. Jacobians (Pose3 perturbation [dtheta, dt],
R' = R Exp(dtheta), p' = p + R dt): d e_rot / d X_j = [J_r^-1(phi), 0], d e_rot / d X_i =
[-J_r^-1(phi) Exp(phi)^T, 0] (phi = Log(R_i^T R_j), ``Rot3.LogmapDerivative``), d e_pos / d X_j
= [0, R_j], d e_pos / d X_i = [0, -R_i], constant V blocks (-dt I, -I, I).
"""

from __future__ import annotations

import gtsam
import numpy as np

__all__ = [
    "constant_acceleration_covariance",
    "constant_acceleration_error_world",
    "constant_acceleration_factor_world",
    "constant_velocity_covariance",
    "constant_velocity_error_world",
    "constant_velocity_factor_world",
]


def constant_velocity_covariance(dt: float, q: np.ndarray) -> np.ndarray:
    """Q(dt) (12, 12) of a white acceleration with spectral densities q (6,) of the twist
    [omega, v] ((rad/s)^2/s and (m/s)^2/s): blocks [[dt^3/3, dt^2/2], [dt^2/2, dt]] x diag(q)."""
    Qc = np.diag(np.asarray(q, dtype=float).reshape(6))
    return np.block([[dt**3 / 3 * Qc, dt**2 / 2 * Qc], [dt**2 / 2 * Qc, dt * Qc]])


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
    (12, 6) w.r.t. X1, V1, X2, V2 (module docstring)."""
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


# -- constant acceleration (white jerk) ------------------------------------------------------
# Variables add ``A(i)`` the 6-vector [alpha (rad/s^2, body), a (m/s^2, W)]: the pose at t_i + tau
# is (R Exp(tau omega + tau^2/2 alpha), p + tau v + tau^2/2 a), the twist V + tau A (the body
# rate's chart correction J_r^-1 dropped, as the constant-velocity model drops it on omega_j).
# Factor between (X_i, V_i, A_i) and (X_j, V_j, A_j): e = [Log(R_i^T R_j) - dt omega_i - dt^2/2
# alpha_i ; p_j - p_i - dt v_i - dt^2/2 a_i ; V_j - V_i - dt A_i ; A_j - A_i] (18), covariance
# the discretized Q(dt) of a white jerk of spectral densities q (6,) [(rad/s^3)^2/s, (m/s^3)^2/s]:
# [[dt^5/20, dt^4/8, dt^3/6], [dt^4/8, dt^3/3, dt^2/2], [dt^3/6, dt^2/2, dt]] x diag(q). The pose
# Jacobians are those of the constant-velocity factor; the V, A blocks are constant.
def constant_acceleration_covariance(dt: float, q: np.ndarray) -> np.ndarray:
    """Q(dt) (18, 18) of a white jerk with spectral densities q (6,) of [omega, v]."""
    Qc = np.diag(np.asarray(q, dtype=float).reshape(6))
    c = [[dt**5 / 20, dt**4 / 8, dt**3 / 6], [dt**4 / 8, dt**3 / 3, dt**2 / 2]]
    c.append([dt**3 / 6, dt**2 / 2, dt])
    return np.block([[c[r][k] * Qc for k in range(3)] for r in range(3)])


def _ca_constant_jacobians(dt: float):
    JV1 = np.zeros((18, 6), order="F")
    JV1[0:6] = -dt * np.eye(6)
    JV1[6:12] = -np.eye(6)
    JA1 = np.zeros((18, 6), order="F")
    JA1[0:6] = -(dt * dt / 2) * np.eye(6)
    JA1[6:12] = -dt * np.eye(6)
    JA1[12:18] = -np.eye(6)
    JV2 = np.zeros((18, 6), order="F")
    JV2[6:12] = np.eye(6)
    JA2 = np.zeros((18, 6), order="F")
    JA2[12:18] = np.eye(6)
    return JV1, JA1, JV2, JA2


def constant_acceleration_error_world(
    X1: gtsam.Pose3,
    V1: np.ndarray,
    A1: np.ndarray,
    X2: gtsam.Pose3,
    V2: np.ndarray,
    A2: np.ndarray,
    dt: float,
    jacobians: bool = False,
    _constant_jacobians: tuple | None = None,
):
    """Error (18,) of the constant-acceleration model and, if asked, its six Jacobians (18, 6)
    w.r.t. X1, V1, A1, X2, V2, A2 (comment above)."""
    R1, R2 = X1.rotation(), X2.rotation()
    D = R1.between(R2)
    phi = gtsam.Rot3.Logmap(D)
    V1 = np.asarray(V1, dtype=float)
    A1 = np.asarray(A1, dtype=float)
    h = dt * dt / 2
    err = np.empty(18)
    err[0:3] = phi - dt * V1[0:3] - h * A1[0:3]
    err[3:6] = X2.translation() - X1.translation() - dt * V1[3:6] - h * A1[3:6]
    err[6:12] = np.asarray(V2, dtype=float) - V1 - dt * A1
    err[12:18] = np.asarray(A2, dtype=float) - A1
    if not jacobians:
        return err, None
    Jinv = gtsam.Rot3.LogmapDerivative(phi)
    JX1 = np.zeros((18, 6), order="F")
    JX2 = np.zeros((18, 6), order="F")
    JX1[0:3, 0:3] = -Jinv @ D.matrix().T
    JX1[3:6, 3:6] = -R1.matrix()
    JX2[0:3, 0:3] = Jinv
    JX2[3:6, 3:6] = R2.matrix()
    JV1, JA1, JV2, JA2 = _constant_jacobians or _ca_constant_jacobians(dt)
    return err, (JX1, JV1, JA1, JX2, JV2, JA2)


def constant_acceleration_factor_world(
    x1: int, v1: int, a1: int, x2: int, v2: int, a2: int, dt: float, q: np.ndarray
) -> gtsam.CustomFactor:
    """Constant-acceleration (white-jerk) factor between (x1, v1, a1) and (x2, v2, a2), dt s
    apart, jerk spectral densities q (6,) for [omega, v] (``constant_acceleration_covariance``)."""
    if not dt > 0:
        raise ValueError(f"constant_acceleration_factor_world: dt must be > 0, got {dt}")
    noise = gtsam.noiseModel.Gaussian.Covariance(constant_acceleration_covariance(dt, q))
    const = _ca_constant_jacobians(dt)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list[np.ndarray]):
        err, J = constant_acceleration_error_world(
            values.atPose3(x1),
            values.atVector(v1),
            values.atVector(a1),
            values.atPose3(x2),
            values.atVector(v2),
            values.atVector(a2),
            dt,
            H is not None,
            const,
        )
        if H is not None:
            for k in range(6):
                H[k] = J[k]
        return err

    return gtsam.CustomFactor(noise, [x1, v1, a1, x2, v2, a2], error)
