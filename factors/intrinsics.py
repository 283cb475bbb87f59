"""Reprojection factors of the intrinsic (goniometer) calibration, thesis §3.1, §5.3 (eq. 5.11-5.12).

Each factor holds a *batch* of sightings of one view (typically one view at one LED distance):
the error is the stacked 2N-vector [u_0 - u~_0, v_0 - v~_0, u_1 - ...] of predicted minus measured
sensor coordinates (normalized LEPD units), with a ``Diagonal.Sigmas`` noise of the 2N standard
errors. Batching is an implementation choice: the goniometer gives ~500k sightings and a Python
``CustomFactor`` per sighting would cost ~12 µs per linearization each; one vectorized factor per
(view, distance) costs the same numpy work once. A batch of one is an ordinary per-sighting factor.

Frames and unknowns
- LED positions are in the head frame H (m): p = p0 + delta g, affine in the goniometer axis offset
  delta (m) when that is an unknown (``hiball_graph.intrinsics.rig`` computes p0, g); else p = p0.
- Camera frame of a view: x_c = R (p - c), R = camera_from_head (Rot3), c the lens centre (Point3).
- Revised model (docs/system.md: head): R = R_s of the view's sensor, c = c_l of its lens, calibration
  Cal3_S2 (fx, fy, s, u0, v0) of the view, fx = alpha, fy = beta / sin(gamma), s = beta cot(gamma):
  u = fx x/z + s y/z + u0, v = fy y/z + v0.
- UNC model (eq. 3.17-3.18): R = Rz(roll) R_s,mech and c = c_l,mech fixed; unknown per view the
  Vector4 (alpha, u0, v0, roll): u = alpha x/z + u0, v = alpha y/z + v0.

Jacobians (analytic, GTSAM tangents): Point3 and Vector are vector spaces; Rot3 is perturbed on the
right, R' = R Exp(omega), so d x_c / d omega = -R [p - c]x; Cal3_S2's tangent is its 5-vector in the
order (fx, fy, s, u0, v0).

Behind the lens (z_c <= 0), the rule of every projection factor (``head.behind_camera_error``,
GTSAM's own; docs/system.md: library notes): that sighting's error is the constant 2 fx per axis
with zero Jacobian rows, so it neither moves the solution nor crashes it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import gtsam
import numpy as np

from hiball_graph.geometry import rot_z, skew
from hiball_graph.head import behind_camera_error, pinhole_jacobian

__all__ = [
    "SightingBatch",
    "batch_noise",
    "project_revised",
    "project_unc",
    "revised_factor",
    "unc_factor",
]


@dataclass(frozen=True)
class SightingBatch:
    """Sightings of one view: LED positions p0 (N, 3) in H (m), optional axis-offset gradient g
    (N, 3) (p = p0 + delta g), measured uv (N, 2) and their standard errors sigma (N, 2)."""

    p0: np.ndarray
    uv: np.ndarray
    sigma: np.ndarray
    g: np.ndarray | None = None

    def __post_init__(self) -> None:
        p0 = np.atleast_2d(np.asarray(self.p0, dtype=float))
        n = p0.shape[0]
        for name, shape in (("uv", (n, 2)), ("sigma", (n, 2))):
            arr = np.atleast_2d(np.asarray(getattr(self, name), dtype=float))
            if arr.shape != shape or not np.all(np.isfinite(arr)):
                raise ValueError(f"SightingBatch.{name}: expected finite {shape}, got {arr.shape}")
            object.__setattr__(self, name, arr)
        if p0.shape != (n, 3) or n == 0:
            raise ValueError(f"SightingBatch.p0: expected (N > 0, 3), got {p0.shape}")
        if np.any(self.sigma <= 0):
            raise ValueError("SightingBatch.sigma must be > 0")
        object.__setattr__(self, "p0", p0)
        if self.g is not None:
            g = np.atleast_2d(np.asarray(self.g, dtype=float))
            if g.shape != (n, 3):
                raise ValueError(f"SightingBatch.g: expected {(n, 3)}, got {g.shape}")
            object.__setattr__(self, "g", g)

    def __len__(self) -> int:
        return self.p0.shape[0]

    def positions(self, delta: float = 0.0) -> np.ndarray:
        """LED positions in H (N, 3) for axis offset delta (m)."""
        return self.p0 if self.g is None or delta == 0.0 else self.p0 + delta * self.g


def batch_noise(sigma: np.ndarray) -> gtsam.noiseModel.Diagonal:
    """Diagonal noise of a batch: sigmas (N, 2) stacked as [su_0, sv_0, su_1, ...]."""
    return gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigma, dtype=float).reshape(-1))


def project_revised(
    p: np.ndarray, c: np.ndarray, R: np.ndarray, cal: np.ndarray, jacobians: bool = False
) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray] | None]:
    """Revised-model projection of points p (N, 3) in H: (uv (N, 2), depth z_c (N,), Jacobians).

    Jacobians (when asked): 'c' (N, 2, 3), 'R' (N, 2, 3) (right perturbation), 'cal' (N, 2, 5)
    in Cal3_S2 order (fx, fy, s, u0, v0), 'p' (N, 2, 3).
    """
    fx, fy, s, u0, v0 = (float(x) for x in cal)
    q = p - c
    xc = q @ R.T
    xn, yn, Jx = pinhole_jacobian(xc, fx, fy, s)
    uv = np.stack([fx * xn + s * yn + u0, fy * yn + v0], axis=1)
    if not jacobians:
        return uv, xc[:, 2], None
    Jp = Jx @ R
    Jcal = np.zeros((len(q), 2, 5))
    Jcal[:, 0, 0] = xn
    Jcal[:, 0, 2] = yn
    Jcal[:, 0, 3] = 1.0
    Jcal[:, 1, 1] = yn
    Jcal[:, 1, 4] = 1.0
    J = {"p": Jp, "c": -Jp, "R": -(Jx @ R) @ skew(q), "cal": Jcal}
    return uv, xc[:, 2], J


def project_unc(
    p: np.ndarray, c: np.ndarray, R_s: np.ndarray, params: np.ndarray, jacobians: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """UNC-model projection (fixed c, R_s; params (alpha, u0, v0, roll)): uv, depth, J (N, 2, 4)."""
    alpha, u0, v0, roll = (float(x) for x in params)
    xc = (p - c) @ (rot_z(roll) @ R_s).T
    xn, yn, Jx = pinhole_jacobian(xc, alpha, alpha, 0.0)
    uv = np.stack([alpha * xn + u0, alpha * yn + v0], axis=1)
    if not jacobians:
        return uv, xc[:, 2], None
    J = np.zeros((len(xc), 2, 4))
    J[:, 0, 0] = xn
    J[:, 1, 0] = yn
    J[:, 0, 1] = 1.0
    J[:, 1, 2] = 1.0
    dxc = np.stack([-xc[:, 1], xc[:, 0], np.zeros(len(xc))], axis=1)  # d x_c / d roll = [z]x x_c
    J[:, :, 3] = np.einsum("nij,nj->ni", Jx, dxc)
    return uv, xc[:, 2], J


def _behind(uv: np.ndarray, depth: np.ndarray, fx: float, meas: np.ndarray, Js: list[np.ndarray]):
    """The behind-the-lens rule (``head.behind_camera_error``): constant 2 fx error, zero
    Jacobian rows."""
    bad = ~(depth > 0)
    if np.any(bad):
        uv[bad] = meas[bad] + behind_camera_error(fx)
        for J in Js:
            J[bad] = 0.0
    return uv


def _stack(J: np.ndarray) -> np.ndarray:
    """(N, 2, d) -> (2N, d), Fortran-ordered for GTSAM."""
    return np.asfortranarray(J.reshape(-1, J.shape[-1]))


def revised_factor(
    lens_key: int,
    sensor_key: int,
    calibration_key: int,
    batch: SightingBatch,
    axis_key: int | None = None,
) -> gtsam.CustomFactor:
    """Revised-model factor on (Point3 c_l, Rot3 R_s, Cal3_S2 K'_v[, Vector1 delta]).

    With ``axis_key`` the LED positions are p0 + delta g (``batch.g`` required).
    """
    if axis_key is not None and batch.g is None:
        raise ValueError("revised_factor: an axis-offset key needs batch.g")
    meas = batch.uv
    keys: Sequence[int] = [lens_key, sensor_key, calibration_key]
    if axis_key is not None:
        keys = [*keys, axis_key]

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list[np.ndarray] | None):
        c = values.atPoint3(this.keys()[0])
        R = values.atRot3(this.keys()[1]).matrix()
        cal = values.atCal3_S2(this.keys()[2]).vector()
        delta = float(values.atVector(this.keys()[3])[0]) if axis_key is not None else 0.0
        p = batch.positions(delta)
        uv, depth, J = project_revised(p, c, R, cal, jacobians=H is not None)
        if H is None:
            uv = _behind(uv, depth, cal[0], meas, [])
            return (uv - meas).reshape(-1)
        Js = [J["c"], J["R"], J["cal"]]
        if axis_key is not None:
            Js.append(np.einsum("nij,nj->ni", J["p"], batch.g)[:, :, None])
        uv = _behind(uv, depth, cal[0], meas, Js)
        for i, Jk in enumerate(Js):
            H[i] = _stack(Jk)
        return (uv - meas).reshape(-1)

    return gtsam.CustomFactor(batch_noise(batch.sigma), list(keys), error)


def unc_factor(
    params_key: int, lens_centre: np.ndarray, sensor_rotation: np.ndarray, batch: SightingBatch
) -> gtsam.CustomFactor:
    """UNC-model factor on the view's Vector4 (alpha, u0, v0, roll); c_l and R_s held fixed."""
    c = np.asarray(lens_centre, dtype=float).reshape(3)
    R_s = np.asarray(sensor_rotation, dtype=float).reshape(3, 3)
    meas = batch.uv
    p = batch.positions()

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list[np.ndarray] | None):
        params = values.atVector(this.keys()[0])
        uv, depth, J = project_unc(p, c, R_s, params, jacobians=H is not None)
        uv = _behind(uv, depth, params[0], meas, [] if J is None else [J])
        if H is not None:
            H[0] = _stack(J)
        return (uv - meas).reshape(-1)

    return gtsam.CustomFactor(batch_noise(batch.sigma), [params_key], error)
