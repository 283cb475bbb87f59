"""Rotation and pose helpers shared by the library (pure numpy, vectorized).

Conventions (docs/system.md: frames): a pose is ``world_from_head`` (R, t) with p_W = R p_H + t. Quaternions are
(w, x, y, z), unit norm, w >= 0 after normalisation. Tangent-space perturbations follow GTSAM's
``Pose3`` convention: T' = T * Exp(xi), xi = [omega (rad), v (m)], so that to first order
R' = R (I + [omega]x) and t' = t + R v.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "angle_between_rotations",
    "compose_perturbation",
    "quat_from_rotation",
    "rot_x",
    "rot_y",
    "rot_z",
    "rotation_from_quat",
    "skew",
    "so3_exp",
    "so3_log",
]


def skew(w: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrix [w]x for w of shape (..., 3) -> (..., 3, 3)."""
    w = np.asarray(w, dtype=float)
    out = np.zeros((*w.shape[:-1], 3, 3))
    out[..., 0, 1] = -w[..., 2]
    out[..., 0, 2] = w[..., 1]
    out[..., 1, 0] = w[..., 2]
    out[..., 1, 2] = -w[..., 0]
    out[..., 2, 0] = -w[..., 1]
    out[..., 2, 1] = w[..., 0]
    return out


def rot_x(a: float) -> np.ndarray:
    """Rotation by angle a (rad) about x."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    """Rotation by angle a (rad) about y."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    """Rotation by angle a (rad) about z."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rodrigues' formula: rotation vector(s) (..., 3) in rad -> rotation matrices (..., 3, 3)."""
    w = np.asarray(w, dtype=float)
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    K = skew(w)
    small = theta < 1e-8
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    eye = np.broadcast_to(np.eye(3), K.shape)
    return eye + a * K + b * (K @ K)


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> rotation vectors (..., 3) in rad (angle in [0, pi])."""
    q = quat_from_rotation(R)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1)
    angle = 2.0 * np.arctan2(s, q[..., 0])
    scale = np.where(s < 1e-12, 2.0, angle / np.where(s < 1e-12, 1.0, s))
    return v * scale[..., None]


def rotation_from_quat(q: np.ndarray) -> np.ndarray:
    """Unit quaternion(s) (w, x, y, z) of shape (..., 4) -> rotation matrices (..., 3, 3)."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty((*q.shape[:-1], 3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - w * z)
    R[..., 0, 2] = 2 * (x * z + w * y)
    R[..., 1, 0] = 2 * (x * y + w * z)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - w * x)
    R[..., 2, 0] = 2 * (x * z - w * y)
    R[..., 2, 1] = 2 * (y * z + w * x)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def quat_from_rotation(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> unit quaternions (w, x, y, z) with w >= 0 (..., 4).

    Shepperd's method, vectorized: each matrix uses the largest of the four squared components.
    """
    R = np.asarray(R, dtype=float)
    m = R.reshape(-1, 3, 3)
    m00, m11, m22 = m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]
    squares = np.stack(
        [1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], axis=1
    )
    k = np.argmax(squares, axis=1)
    s = 2.0 * np.sqrt(np.maximum(squares[np.arange(len(m)), k], 1e-300))
    d21, d02, d10 = m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]
    s01, s02, s12 = m[:, 0, 1] + m[:, 1, 0], m[:, 0, 2] + m[:, 2, 0], m[:, 1, 2] + m[:, 2, 1]
    candidates = np.stack(
        [
            np.stack([0.25 * s, d21 / s, d02 / s, d10 / s], axis=1),
            np.stack([d21 / s, 0.25 * s, s01 / s, s02 / s], axis=1),
            np.stack([d02 / s, s01 / s, 0.25 * s, s12 / s], axis=1),
            np.stack([d10 / s, s02 / s, s12 / s, 0.25 * s], axis=1),
        ],
        axis=1,
    )
    out = candidates[np.arange(len(m)), k]
    out /= np.linalg.norm(out, axis=1, keepdims=True)
    out[out[:, 0] < 0] *= -1.0
    return out.reshape(*R.shape[:-2], 4)


def compose_perturbation(
    R: np.ndarray, t: np.ndarray, xi: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Apply T * Exp(xi) with xi = [omega, v] (GTSAM Pose3 retract, first-order exact in v).

    Uses the exact SE(3) exponential so that it matches ``gtsam.Pose3.retract`` with the default
    (full exponential) chart closely; shapes R (..., 3, 3), t (..., 3), xi (..., 6).
    """
    omega, v = xi[..., :3], xi[..., 3:]
    dR = so3_exp(omega)
    theta = np.linalg.norm(omega, axis=-1)[..., None, None]
    K = skew(omega)
    small = theta < 1e-8
    safe = np.where(small, 1.0, theta)
    b = np.where(small, 0.5, (1.0 - np.cos(safe)) / safe**2)
    c = np.where(small, 1.0 / 6.0, (safe - np.sin(safe)) / safe**3)
    V = np.broadcast_to(np.eye(3), K.shape) + b * K + c * (K @ K)
    dt = (V @ v[..., None])[..., 0]
    return R @ dR, t + (R @ dt[..., None])[..., 0]


def angle_between_rotations(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """Geodesic angle (rad) between rotation matrices Ra and Rb (..., 3, 3)."""
    M = np.swapaxes(Ra, -1, -2) @ Rb
    c = (np.trace(M, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(c, -1.0, 1.0))
