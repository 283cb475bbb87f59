"""Direct linear transform of one view (thesis §3.1.1, eq. 3.3-3.15).

Given LED positions p (N, 3) in H (m) and sensor coordinates uv (N, 2), solve B m = 0 (eq. 3.9)
for the 3x4 matrix M (u' = M [p; 1], eq. 3.3) by SVD (eq. 3.11: the right singular vector of the
smallest singular value, |m| = 1), rescale it by lambda = 1 / |m_3| (eq. 3.12) and fix the sign
(eq. 3.13-3.14), then decompose it (eq. 3.4) and replace the rotation by the nearest one (eq. 3.15).

Two choices differ from the thesis, both documented here:
- Conditioning: the points and measurements are first normalized (Hartley: centroid at 0, mean
  distance sqrt(3) resp. sqrt(2)); M is de-normalized afterwards. The goniometer LEDs are ~1 m away
  and the views see < 6 deg, so the raw B is badly conditioned.
- Sign (eq. 3.13): the thesis takes t_z > 0 because its world origin is in front of the camera.
  Here the head origin is *behind* every lens, so the sign is chosen to give the observed LEDs a
  positive depth (m_3 . p + m_34 > 0), which is what eq. 3.13 expresses.
- Decomposition: eq. 3.4 assumes zero skew. The version below is its exact generalization to
  K' = [[fx, s, u0], [0, fy, v0], [0, 0, 1]] (an RQ decomposition written row by row): u0 = m1.m3,
  v0 = m2.m3, fy = |m2 x m3|, r2 = (m2 - v0 m3) / fy, s = m1.r2, r1 = (m1 - u0 m3 - s r2) / fx with
  fx = |m1 - u0 m3 - s r2|; it equals eq. 3.4 when s = 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["DltCamera", "decompose", "dlt", "dlt_matrix", "nearest_rotation"]


@dataclass(frozen=True)
class DltCamera:
    """A view from the DLT: calibration (fx, fy, s, u0, v0), rotation R = camera_from_head, t
    (x_c = R p + t), lens centre c = -R^T t (m), the scaled M, and the RMS reprojection residual
    (sensor units, per axis) of the decomposed camera."""

    fx: float
    fy: float
    skew: float
    u0: float
    v0: float
    R: np.ndarray
    t: np.ndarray
    M: np.ndarray
    rms: float

    @property
    def centre(self) -> np.ndarray:
        return -self.R.T @ self.t

    @property
    def calibration(self) -> np.ndarray:
        """(fx, fy, s, u0, v0): the order of ``gtsam.Cal3_S2``."""
        return np.array([self.fx, self.fy, self.skew, self.u0, self.v0])

    def project(self, p: np.ndarray) -> np.ndarray:
        """uv (N, 2) of points p (N, 3) with the decomposed (orthonormalized) camera."""
        xc = np.atleast_2d(p) @ self.R.T + self.t
        xn, yn = xc[:, 0] / xc[:, 2], xc[:, 1] / xc[:, 2]
        return np.stack([self.fx * xn + self.skew * yn + self.u0, self.fy * yn + self.v0], axis=1)


def _normalizer(x: np.ndarray) -> np.ndarray:
    """Similarity T (d+1, d+1) moving the centroid to 0 and the mean distance to sqrt(d)."""
    d = x.shape[1]
    mean = x.mean(axis=0)
    scale = np.sqrt(d) / max(np.mean(np.linalg.norm(x - mean, axis=1)), 1e-300)
    T = np.eye(d + 1)
    T[:d, :d] *= scale
    T[:d, d] = -scale * mean
    return T


def dlt_matrix(p: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """M (3, 4) up to scale from N >= 6 correspondences (eq. 3.9-3.11), |M| = 1."""
    p = np.atleast_2d(np.asarray(p, dtype=float))
    uv = np.atleast_2d(np.asarray(uv, dtype=float))
    if len(p) < 6 or p.shape != (len(uv), 3) or uv.shape[1] != 2:
        raise ValueError(f"dlt: need N >= 6 points (N, 3) and uv (N, 2), got {p.shape}, {uv.shape}")
    Tp, Tu = _normalizer(p), _normalizer(uv)
    ph = np.c_[p, np.ones(len(p))] @ Tp.T
    uh = np.c_[uv, np.ones(len(uv))] @ Tu.T
    n = len(p)
    B = np.zeros((2 * n, 12))
    B[0::2, 0:4] = ph
    B[0::2, 8:12] = -uh[:, 0:1] * ph
    B[1::2, 4:8] = ph
    B[1::2, 8:12] = -uh[:, 1:2] * ph
    _, _, Vt = np.linalg.svd(B, full_matrices=False)
    Mn = Vt[-1].reshape(3, 4)
    M = np.linalg.inv(Tu) @ Mn @ Tp
    return M / np.linalg.norm(M)


def nearest_rotation(R: np.ndarray) -> np.ndarray:
    """Closest rotation matrix to R in the Frobenius norm (eq. 3.15)."""
    U, _, Vt = np.linalg.svd(R)
    D = np.diag([1.0, 1.0, np.linalg.det(U @ Vt)])
    return U @ D @ Vt


def decompose(M: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(cal (5,), R (3, 3) not yet orthonormalized, t (3,)) from M, after scaling (eq. 3.12-3.14)."""
    M = np.asarray(M, dtype=float)
    lam = 1.0 / np.linalg.norm(M[2, :3])
    depth = np.atleast_2d(p) @ M[2, :3] + M[2, 3]
    if np.median(depth) < 0:
        lam = -lam
    M = lam * M
    m1, m2, m3 = M[0, :3], M[1, :3], M[2, :3]
    u0, v0 = m1 @ m3, m2 @ m3
    fy = np.linalg.norm(np.cross(m2, m3))
    r2 = (m2 - v0 * m3) / fy
    s = m1 @ r2
    r1_raw = m1 - u0 * m3 - s * r2
    fx = np.linalg.norm(r1_raw)
    r1 = r1_raw / fx
    R = np.stack([r1, r2, m3])
    tz = M[2, 3]
    ty = (M[1, 3] - v0 * tz) / fy
    tx = (M[0, 3] - s * ty - u0 * tz) / fx
    return np.array([fx, fy, s, u0, v0]), R, np.array([tx, ty, tz])


def dlt(p: np.ndarray, uv: np.ndarray) -> DltCamera:
    """The full DLT of one view: solve, scale, decompose, orthonormalize (eq. 3.9-3.15).

    The translation is recomputed with the orthonormalized rotation so that the lens centre
    c = -R^T t of M (the null vector of M) is kept.
    """
    p = np.atleast_2d(np.asarray(p, dtype=float))
    uv = np.atleast_2d(np.asarray(uv, dtype=float))
    M = dlt_matrix(p, uv)
    cal, R_raw, t = decompose(M, p)
    R = nearest_rotation(R_raw)
    centre = -np.linalg.solve(R_raw, t)
    t = -R @ centre
    lam = 1.0 / np.linalg.norm(M[2, :3])
    M = M * lam * np.sign(np.median(p @ M[2, :3] + M[2, 3]))
    cam = DltCamera(*(float(x) for x in cal), R, t, M, 0.0)
    res = cam.project(p) - uv
    rms = float(np.sqrt(np.mean(res**2)))
    return DltCamera(*(float(x) for x in cal), R, t, M, rms)
