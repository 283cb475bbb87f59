"""The HiBall sensor head: 26 views, physical geometry, pinhole models, projection (docs/system.md: head).

Frames and units
- Head frame H (thesis §3.2): origin at the centre of the dodecahedron, z along the central lens
  axis, x toward lens 1's azimuth. Lengths in metres.
- Camera frame of view v: origin at the lens projection centre c_l, x_c = R_v (p_H - c_l), z_c > 0
  in front of the lens (toward the ceiling for an upright head).
- Sensor coordinates (u, v): the LEPD's normalized centroid, [-1, 1] per axis; only
  |u|, |v| <= 0.8 is linear and usable.

Models
- Physical geometry (``HeadGeometry``): lens centres, sensor centres and sensor axes (the vectors
  from a sensor's centre to its u = +1 and v = +1 edges). A measurement is the intersection of the
  ray LED -> lens centre with the sensor plane, expressed in the sensor axes.
- Pinhole model (``HeadModel``), revised model of thesis §5.3 (eq. 5.10-5.11):
  [u' v' w'] = K'_v Rz(roll_v) R_s (p_H - c_l), (u, v) = (u'/w', v'/w'),
  K' = [[alpha, beta cot(gamma), u0], [0, beta / sin(gamma), v0], [0, 0, 1]].
  The revised model has roll_v = 0 and 166 unknowns (c_l: 6x3, R_s: 6x3, K'_v: 26x5). The
  initial UNC model (eq. 3.17-3.18) is alpha = beta, gamma = 90 deg, c_l and R_s mechanical, and
  one roll per view. ``model_from_geometry`` gives the pinhole model that equals the ray-plane
  intersection exactly.
- Correction tables (thesis §2.3, §3.2): per view and calibration distance, a 25x25 grid of
  (du, dv) over [-1, 1]^2, bilinearly interpolated: ideal = measured + d(measured).

Projection: ``project`` (world points, with Jacobians) and ``project_head`` are the reference
implementation; every other path (GTSAM's C++ projection factor with ``Cal3_S2`` and
``body_P_sensor``, the scalar ``kernels.project_one``, ``factors.intrinsics.project_revised``)
is held to them by one test (tests/test_projection_paths.py).

Behind the camera, one rule for every factor: a sighting whose LED is not in front of its lens
(depth z_c <= 0) has the constant error ``behind_camera_error(fx)`` = 2 fx of its view on both
axes and zero Jacobians. It is GTSAM's own rule for its projection factors (a cheirality
failure with ``throwCheirality`` off), so the C++ calibration factor and our custom factors
agree; such a sighting neither moves the solution nor crashes it, and callers flag it by its
depth. ``project`` itself returns the (meaningless) pinhole values with the depth.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hiball_graph.fileio import atomic_write_text
from hiball_graph.geometry import quat_from_rotation, rot_y, rot_z, rotation_from_quat, skew

N_LENSES = 6
N_SENSORS = 6
N_VIEWS = 26
TILT_RING_RAD = math.atan(2.0)  # 63.43 deg: ring lens axes from +z
LENS_DISTANCE_M = 0.0181  # projection centre from the origin along the lens axis (t_cp)
SENSOR_DISTANCE_M = 0.0181  # sensor plane from the origin on its face
HALF_WIDTH_M = 0.0022  # LEPD half-width: u = +-1 at the edges
USABLE_LIMIT = 0.8  # |u|, |v| <= 0.8 is linear (64 % of the area)
TABLE_SIZE = 25
HEAD_FORMAT = "hiball-head"
HEAD_FORMAT_VERSION = 1


def _build_views() -> tuple[tuple[int, int], ...]:
    """(lens, sensor) of the 26 views: 6 primaries, then lens 0 -> sensors 1..5, then each ring
    lens k -> sensor 0, k-1, k+1 (cyclic in 1..5)."""
    views = [(k, k) for k in range(N_LENSES)]
    views += [(0, s) for s in range(1, 6)]
    for k in range(1, 6):
        prev_s = 5 if k == 1 else k - 1
        next_s = 1 if k == 5 else k + 1
        views += [(k, 0), (k, prev_s), (k, next_s)]
    return tuple(views)


VIEWS: tuple[tuple[int, int], ...] = _build_views()
VIEW_LENS = np.array([lens for lens, _ in VIEWS], dtype=np.int64)
VIEW_SENSOR = np.array([sensor for _, sensor in VIEWS], dtype=np.int64)
PRIMARY_VIEWS = np.array([i for i, (lens, s) in enumerate(VIEWS) if lens == s], dtype=np.int64)


class HeadModelError(ValueError):
    """A head-model file or object is invalid; the message names the file and field."""


def lens_rotation(lens: int) -> np.ndarray:
    """head_from_lens rotation of the mechanical design: Rz(azimuth) Ry(tilt) (thesis fig. 3.3)."""
    if lens == 0:
        return np.eye(3)
    return rot_z(math.radians(72.0 * (lens - 1))) @ rot_y(TILT_RING_RAD)


def lens_axis(lens: int) -> np.ndarray:
    """Unit outward axis of a lens in H."""
    return lens_rotation(lens)[:, 2]


@dataclass(frozen=True)
class HeadGeometry:
    """Physical head: lens centres and sensor planes in H (m).

    sensor_u_axes[s] / sensor_v_axes[s] go from sensor s's centre to its u = +1 / v = +1 edge
    (length = half-width for a perfect LEPD); e_u x e_v points from the sensor toward the lenses.
    """

    lens_centres: np.ndarray  # (6, 3)
    sensor_centres: np.ndarray  # (6, 3)
    sensor_u_axes: np.ndarray  # (6, 3)
    sensor_v_axes: np.ndarray  # (6, 3)
    usable_limit: float = USABLE_LIMIT

    def __post_init__(self) -> None:
        for name in ("lens_centres", "sensor_centres", "sensor_u_axes", "sensor_v_axes"):
            arr = np.asarray(getattr(self, name), dtype=float)
            if arr.shape != (6, 3) or not np.all(np.isfinite(arr)):
                raise HeadModelError(
                    f"HeadGeometry.{name}: expected finite (6, 3), got {arr.shape}"
                )
            object.__setattr__(self, name, arr)

    def sensor_normal(self, sensor: int) -> np.ndarray:
        """Unit normal of a sensor plane, pointing toward the lenses."""
        n = np.cross(self.sensor_u_axes[sensor], self.sensor_v_axes[sensor])
        return n / np.linalg.norm(n)


def nominal_geometry(
    lens_distance_m: float = LENS_DISTANCE_M,
    sensor_distance_m: float = SENSOR_DISTANCE_M,
    half_width_m: float = HALF_WIDTH_M,
) -> HeadGeometry:
    """The mechanical design of docs/system.md: head: sensor k on the face antipodal to lens k."""
    lenses = np.array([lens_distance_m * lens_axis(k) for k in range(N_LENSES)])
    centres, u_axes, v_axes = [], [], []
    for k in range(N_SENSORS):
        R = lens_rotation(k)
        centres.append(-sensor_distance_m * R[:, 2])
        u_axes.append(half_width_m * R[:, 0])
        v_axes.append(half_width_m * R[:, 1])
    return HeadGeometry(lenses, np.array(centres), np.array(u_axes), np.array(v_axes))


def ray_plane_measurement(geometry: HeadGeometry, views: np.ndarray, p_H: np.ndarray) -> np.ndarray:
    """(u, v) where the ray from LED p_H (N, 3) through the view's lens centre meets its sensor.

    The reference for the pinhole model; also the simulator's ideal (distortion-free) sensor.
    Returns NaN for points on the sensor side of the lens.
    """
    views = np.asarray(views, dtype=np.int64)
    p_H = np.atleast_2d(np.asarray(p_H, dtype=float))
    c = geometry.lens_centres[VIEW_LENS[views]]
    s = geometry.sensor_centres[VIEW_SENSOR[views]]
    Eu = geometry.sensor_u_axes[VIEW_SENSOR[views]]
    Ev = geometry.sensor_v_axes[VIEW_SENSOR[views]]
    n = np.cross(Eu, Ev)
    d = p_H - c
    denom = np.einsum("ij,ij->i", d, n)
    lam = np.einsum("ij,ij->i", s - c, n) / denom  # q = c + lam d, lam < 0 for points in front
    q = c + lam[:, None] * d
    w = q - s
    E = np.stack([Eu, Ev], axis=2)  # (N, 3, 2)
    uv = np.linalg.solve(np.swapaxes(E, 1, 2) @ E, np.einsum("nij,ni->nj", E, w)[..., None])[..., 0]
    uv[lam >= 0] = np.nan
    return uv


@dataclass(frozen=True)
class CorrectionTable:
    """Per-view correction grid (thesis §3.2): ideal = measured + bilinear(du, dv)(measured).

    The grid nodes are at linspace(-1, 1, n) in u (second index) and v (first index); outside
    [-1, 1] the edge cells are extended (clamped coordinates).
    """

    view: int
    distance_m: float
    du: np.ndarray  # (n, n), indexed [iv, iu]
    dv: np.ndarray  # (n, n)

    def __post_init__(self) -> None:
        du = np.asarray(self.du, dtype=float)
        dv = np.asarray(self.dv, dtype=float)
        if du.ndim != 2 or du.shape[0] != du.shape[1] or du.shape != dv.shape or du.shape[0] < 2:
            raise HeadModelError(
                f"CorrectionTable view {self.view}: du/dv must be equal n x n grids"
            )
        if not (np.all(np.isfinite(du)) and np.all(np.isfinite(dv))):
            raise HeadModelError(f"CorrectionTable view {self.view}: non-finite entries")
        if not 0 <= self.view < N_VIEWS:
            raise HeadModelError(f"CorrectionTable: view {self.view} out of range 0..25")
        object.__setattr__(self, "du", du)
        object.__setattr__(self, "dv", dv)

    def offset(self, uv: np.ndarray) -> np.ndarray:
        """Bilinear (du, dv) at measured points uv (N, 2)."""
        n = self.du.shape[0]
        g = (np.clip(uv, -1.0, 1.0) + 1.0) * 0.5 * (n - 1)
        i0 = np.clip(np.floor(g).astype(np.int64), 0, n - 2)
        f = g - i0
        iu, iv = i0[:, 0], i0[:, 1]
        fu, fv = f[:, 0], f[:, 1]
        out = np.empty_like(uv, dtype=float)
        for k, grid in enumerate((self.du, self.dv)):
            out[:, k] = (
                grid[iv, iu] * (1 - fu) * (1 - fv)
                + grid[iv, iu + 1] * fu * (1 - fv)
                + grid[iv + 1, iu] * (1 - fu) * fv
                + grid[iv + 1, iu + 1] * fu * fv
            )
        return out

    def to_ideal(self, uv_measured: np.ndarray) -> np.ndarray:
        """Measured -> ideal sensor coordinates (N, 2)."""
        uv = np.atleast_2d(np.asarray(uv_measured, dtype=float))
        return uv + self.offset(uv)

    def to_measured(
        self, uv_ideal: np.ndarray, tol: float = 1e-14, max_iter: int = 100
    ) -> np.ndarray:
        """Ideal -> measured: solves m + d(m) = ideal by fixed-point iteration (contracting when the
        table's slope is below 1, which any physical table satisfies)."""
        target = np.atleast_2d(np.asarray(uv_ideal, dtype=float))
        m = target - self.offset(target)
        for _ in range(max_iter):
            m_new = target - self.offset(m)
            if np.max(np.abs(m_new - m), initial=0.0) < tol:
                return m_new
            m = m_new
        return m


@dataclass(frozen=True)
class HeadModel:
    """Pinhole model of the 26 views (see module docstring). Arrays indexed by lens/sensor/view."""

    lens_centres: np.ndarray  # (6, 3) c_l in H, m
    sensor_rotations: np.ndarray  # (6, 3, 3) R_s: camera_from_head base rotation of each sensor
    alpha: np.ndarray  # (26,)
    beta: np.ndarray  # (26,)
    gamma: np.ndarray  # (26,) rad, angle between the sensor axes (pi/2: perpendicular)
    u0: np.ndarray  # (26,)
    v0: np.ndarray  # (26,)
    roll: np.ndarray  # (26,) rad, per-view roll of the UNC model (0 in the revised model)
    model: str = "revised"
    usable_limit: float = USABLE_LIMIT
    tables: tuple[CorrectionTable, ...] = ()
    description: str = ""
    # Derived (filled in __post_init__): per-view rotations, centres and calibration arrays.
    view_rotations: np.ndarray = field(init=False, repr=False)
    view_centres: np.ndarray = field(init=False, repr=False)
    fx: np.ndarray = field(init=False, repr=False)
    fy: np.ndarray = field(init=False, repr=False)
    skew: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        shapes = {
            "lens_centres": (6, 3),
            "sensor_rotations": (6, 3, 3),
            "alpha": (26,),
            "beta": (26,),
            "gamma": (26,),
            "u0": (26,),
            "v0": (26,),
            "roll": (26,),
        }
        for name, shape in shapes.items():
            arr = np.array(getattr(self, name), dtype=float)
            if arr.shape != shape or not np.all(np.isfinite(arr)):
                raise HeadModelError(f"HeadModel.{name}: expected finite {shape}, got {arr.shape}")
            object.__setattr__(self, name, arr)
        if self.model not in ("unc", "revised"):
            raise HeadModelError(f"HeadModel.model: {self.model!r} is not 'unc' or 'revised'")
        R = self.sensor_rotations
        if np.max(np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3))) > 1e-9 or np.any(
            np.linalg.det(R) < 0
        ):
            raise HeadModelError("HeadModel.sensor_rotations: not proper rotations")
        if np.any(self.gamma <= 0) or np.any(self.gamma >= np.pi):
            raise HeadModelError("HeadModel.gamma: must lie in (0, pi)")
        object.__setattr__(
            self, "tables", tuple(sorted(self.tables, key=lambda t: (t.view, t.distance_m)))
        )
        rolls = np.array([rot_z(r) for r in self.roll])
        object.__setattr__(self, "view_rotations", rolls @ self.sensor_rotations[VIEW_SENSOR])
        object.__setattr__(self, "view_centres", self.lens_centres[VIEW_LENS].copy())
        object.__setattr__(self, "fx", self.alpha.copy())
        object.__setattr__(self, "fy", self.beta / np.sin(self.gamma))
        object.__setattr__(self, "skew", self.beta / np.tan(self.gamma))

    # -- per-view accessors -------------------------------------------------------------------
    def calibration(self, view: int) -> tuple[float, float, float, float, float]:
        """(fx, fy, s, u0, v0) of a view, in the order of ``gtsam.Cal3_S2(fx, fy, s, u0, v0)``."""
        return (
            float(self.fx[view]),
            float(self.fy[view]),
            float(self.skew[view]),
            float(self.u0[view]),
            float(self.v0[view]),
        )

    def head_from_camera(self, view: int) -> tuple[np.ndarray, np.ndarray]:
        """(R, t) of the camera frame of a view in H: the ``body_P_sensor`` of a GTSAM factor."""
        return self.view_rotations[view].T.copy(), self.view_centres[view].copy()

    def K(self, view: int) -> np.ndarray:
        """3x3 K' of a view."""
        return np.array(
            [
                [self.fx[view], self.skew[view], self.u0[view]],
                [0.0, self.fy[view], self.v0[view]],
                [0.0, 0.0, 1.0],
            ]
        )

    def tables_for_view(self, view: int) -> list[CorrectionTable]:
        return [t for t in self.tables if t.view == view]

    def with_tables(self, tables: tuple[CorrectionTable, ...]) -> HeadModel:
        """A copy with other correction tables."""
        return HeadModel(
            self.lens_centres,
            self.sensor_rotations,
            self.alpha,
            self.beta,
            self.gamma,
            self.u0,
            self.v0,
            self.roll,
            self.model,
            self.usable_limit,
            tuple(tables),
            self.description,
        )

    # -- correction tables ------------------------------------------------------------------
    def ideal_from_measured(
        self, views: np.ndarray, uv: np.ndarray, distance_m: np.ndarray | float | None = None
    ) -> np.ndarray:
        """Apply the correction tables: measured -> ideal (N, 2). Views without a table pass through.

        With several tables for a view, the offsets are interpolated linearly in distance
        (clamped to the calibrated range); ``distance_m`` None uses the first table.
        """
        return self._apply_tables(views, uv, distance_m, inverse=False)

    def measured_from_ideal(
        self, views: np.ndarray, uv: np.ndarray, distance_m: np.ndarray | float | None = None
    ) -> np.ndarray:
        """Inverse of ``ideal_from_measured`` (N, 2)."""
        return self._apply_tables(views, uv, distance_m, inverse=True)

    def _apply_tables(self, views, uv, distance_m, inverse: bool) -> np.ndarray:
        views = np.asarray(views, dtype=np.int64)
        uv = np.atleast_2d(np.asarray(uv, dtype=float))
        out = uv.copy()
        if not self.tables:
            return out
        dist = (
            None
            if distance_m is None
            else np.broadcast_to(np.asarray(distance_m, float), views.shape)
        )
        for view in np.unique(views):
            tables = self.tables_for_view(int(view))
            if not tables:
                continue
            idx = np.nonzero(views == view)[0]
            if len(tables) == 1 or dist is None:
                weights = [(tables[0], np.ones(len(idx)))]
            else:
                ds = np.array([t.distance_m for t in tables])
                d = np.clip(dist[idx], ds[0], ds[-1])
                j = np.clip(np.searchsorted(ds, d) - 1, 0, len(ds) - 2)
                w_hi = (d - ds[j]) / (ds[j + 1] - ds[j])
                weights = []
                for k, t in enumerate(tables):
                    w = np.where(j == k, 1.0 - w_hi, 0.0) + np.where(j + 1 == k, w_hi, 0.0)
                    weights.append((t, w))
            pts = uv[idx]
            if not inverse:
                off = sum(w[:, None] * t.offset(pts) for t, w in weights)
                out[idx] = pts + off
            else:
                m = pts.copy()
                for _ in range(100):
                    off = sum(w[:, None] * t.offset(m) for t, w in weights)
                    m_new = pts - off
                    done = np.max(np.abs(m_new - m), initial=0.0) < 1e-14
                    m = m_new
                    if done:
                        break
                out[idx] = m
        return out


def model_from_geometry(
    geometry: HeadGeometry, description: str = "pinhole model of a physical geometry"
) -> HeadModel:
    """The revised pinhole model that reproduces ``ray_plane_measurement`` exactly.

    Per sensor, QR of E = [e_u e_v] = A U gives the orthonormal in-plane axes A = [a1 a2] and the
    upper-triangular U; R_s has rows (-a1, -a2, n). Per view, with f = (c - s) . n the distance of
    the lens centre to the plane, the 2x2 part of K' is f U^-1 and the principal point is
    E^+ ((c - s) - f n).
    """
    R_s = np.empty((6, 3, 3))
    U_inv = np.empty((6, 2, 2))
    pinv = np.empty((6, 2, 3))
    for s in range(N_SENSORS):
        E = np.stack([geometry.sensor_u_axes[s], geometry.sensor_v_axes[s]], axis=1)
        A, U = np.linalg.qr(E)
        sign = np.sign(np.diag(U))
        A, U = A * sign, (U.T * sign).T
        n = np.cross(A[:, 0], A[:, 1])
        R_s[s] = np.stack([-A[:, 0], -A[:, 1], n])
        U_inv[s] = np.linalg.inv(U)
        pinv[s] = np.linalg.pinv(E)
    alpha, beta, gamma, u0, v0 = (np.empty(N_VIEWS) for _ in range(5))
    for v, (lens, s) in enumerate(VIEWS):
        n = R_s[s][2]
        cs = geometry.lens_centres[lens] - geometry.sensor_centres[s]
        f = float(cs @ n)
        if f <= 0:
            raise HeadModelError(f"view {v}: lens {lens} is not in front of sensor {s}")
        K2 = f * U_inv[s]
        pp = pinv[s] @ (cs - f * n)
        alpha[v] = K2[0, 0]
        fy, sk = K2[1, 1], K2[0, 1]
        gamma[v] = math.acos(np.clip(sk / fy, -1.0, 1.0))  # beta cot(g) = s, beta / sin(g) = fy
        beta[v] = fy * math.sin(gamma[v])
        u0[v], v0[v] = pp
    return HeadModel(
        geometry.lens_centres.copy(),
        R_s,
        alpha,
        beta,
        gamma,
        u0,
        v0,
        np.zeros(N_VIEWS),
        model="revised",
        usable_limit=geometry.usable_limit,
        description=description,
    )


def nominal_head() -> HeadModel:
    """The revised model of the nominal mechanical design (alpha = beta, gamma = 90 deg)."""
    return model_from_geometry(nominal_geometry(), description="nominal mechanical design")


# -- projection --------------------------------------------------------------------------------
@dataclass(frozen=True)
class Projection:
    """Result of projecting N points: uv (N, 2), depth z_c (N,) (> 0 in front of the lens), and
    when requested the Jacobians of uv w.r.t. the head pose (N, 2, 6) in GTSAM's Pose3 tangent
    [omega, v] (right perturbation), w.r.t. the world point (N, 2, 3) and w.r.t. p_H (N, 2, 3)."""

    uv: np.ndarray
    depth: np.ndarray
    J_pose: np.ndarray | None = None
    J_point: np.ndarray | None = None
    J_head_point: np.ndarray | None = None


def behind_camera_error(fx: float | np.ndarray) -> float | np.ndarray:
    """Error per axis (normalized units) of a sighting behind its lens: 2 fx of its view (module
    docstring: GTSAM's rule, with zero Jacobians)."""
    return 2.0 * fx


def pinhole_jacobian(
    xc: np.ndarray, fx: np.ndarray | float, fy: np.ndarray | float, skew: np.ndarray | float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(xn, yn, J (N, 2, 3)): the normalized coordinates of camera points x_c (N, 3) and the
    Jacobian of u = fx xn + skew yn + u0, v = fy yn + v0 with respect to x_c."""
    z = xc[:, 2]
    xn, yn = xc[:, 0] / z, xc[:, 1] / z
    J = np.zeros((len(z), 2, 3))
    J[:, 0, 0] = fx / z
    J[:, 0, 1] = skew / z
    J[:, 0, 2] = -(fx * xn + skew * yn) / z
    J[:, 1, 1] = fy / z
    J[:, 1, 2] = -fy * yn / z
    return xn, yn, J


def project_head(
    model: HeadModel, views: np.ndarray, p_H: np.ndarray, jacobians: bool = False
) -> Projection:
    """Project head-frame points p_H (N, 3) through views (N,) (pinhole model, no tables)."""
    views = np.asarray(views, dtype=np.int64)
    p_H = np.atleast_2d(np.asarray(p_H, dtype=float))
    Rv = model.view_rotations[views]
    xc = np.einsum("nij,nj->ni", Rv, p_H - model.view_centres[views])
    z = xc[:, 2]
    xn, yn = xc[:, 0] / z, xc[:, 1] / z
    fx, fy, sk = model.fx[views], model.fy[views], model.skew[views]
    uv = np.stack([fx * xn + sk * yn + model.u0[views], fy * yn + model.v0[views]], axis=1)
    if not jacobians:
        return Projection(uv, z)
    _, _, J_xc = pinhole_jacobian(xc, fx, fy, sk)
    return Projection(uv, z, J_head_point=J_xc @ Rv)


def project(
    model: HeadModel,
    views: np.ndarray,
    R_wh: np.ndarray,
    t_wh: np.ndarray,
    p_W: np.ndarray,
    jacobians: bool = False,
) -> Projection:
    """Project world points p_W (N, 3) for head poses world_from_head (R (N|1, 3, 3), t (N|1, 3)).

    Pose Jacobian convention: GTSAM Pose3 tangent xi = [omega, v], T' = T Exp(xi); then
    d p_H / d omega = [p_H]x, d p_H / d v = -I, d p_H / d p_W = R^T.
    """
    R_wh = np.asarray(R_wh, dtype=float).reshape(-1, 3, 3)
    t_wh = np.asarray(t_wh, dtype=float).reshape(-1, 3)
    p_W = np.atleast_2d(np.asarray(p_W, dtype=float))
    Rt = np.swapaxes(R_wh, 1, 2)
    p_H = np.einsum("nij,nj->ni", Rt, p_W - t_wh)
    proj = project_head(model, views, p_H, jacobians)
    if not jacobians:
        return proj
    J_pH = proj.J_head_point
    J_pose = np.empty((len(p_H), 2, 6))
    J_pose[:, :, :3] = J_pH @ skew(p_H)
    J_pose[:, :, 3:] = -J_pH
    J_point = J_pH @ Rt
    return Projection(
        proj.uv, proj.depth, J_pose, np.broadcast_to(J_point, J_pose[:, :, :3].shape), J_pH
    )


def backproject(
    model: HeadModel, views: np.ndarray, uv: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Rays in H for ideal sensor points: origins (N, 3) at the lens centres and unit directions
    (N, 3) pointing out of the lens (toward the LED)."""
    views = np.asarray(views, dtype=np.int64)
    uv = np.atleast_2d(np.asarray(uv, dtype=float))
    fx, fy, sk = model.fx[views], model.fy[views], model.skew[views]
    yn = (uv[:, 1] - model.v0[views]) / fy
    xn = (uv[:, 0] - model.u0[views] - sk * yn) / fx
    d_c = np.stack([xn, yn, np.ones_like(xn)], axis=1)
    d_H = np.einsum("nji,nj->ni", model.view_rotations[views], d_c)
    d_H /= np.linalg.norm(d_H, axis=1, keepdims=True)
    return model.view_centres[views].copy(), d_H


def sensor_corners(limit: float = USABLE_LIMIT) -> np.ndarray:
    """The four corners of the usable square, in order (a convex polygon): (4, 2)."""
    return np.array([[-limit, -limit], [limit, -limit], [limit, limit], [-limit, limit]])


# -- file format ---------------------------------------------------------------------------------
def head_to_dict(model: HeadModel) -> dict:
    """JSON-ready dict of a head model (format ``hiball-head`` v1, documented in docs/head_model.md)."""
    return {
        "format": HEAD_FORMAT,
        "version": HEAD_FORMAT_VERSION,
        "model": model.model,
        "description": model.description,
        "units": {"length": "m", "angle": "rad", "sensor": "normalized LEPD centroid [-1, 1]"},
        "usable_limit": model.usable_limit,
        "lenses": [
            {"id": k, "centre_m": [float(x) for x in model.lens_centres[k]]}
            for k in range(N_LENSES)
        ],
        "sensors": [
            {
                "id": s,
                "camera_from_head_wxyz": [
                    float(x) for x in quat_from_rotation(model.sensor_rotations[s])
                ],
            }
            for s in range(N_SENSORS)
        ],
        "views": [
            {
                "id": v,
                "lens": int(VIEW_LENS[v]),
                "sensor": int(VIEW_SENSOR[v]),
                "alpha": float(model.alpha[v]),
                "beta": float(model.beta[v]),
                "gamma_rad": float(model.gamma[v]),
                "u0": float(model.u0[v]),
                "v0": float(model.v0[v]),
                "roll_rad": float(model.roll[v]),
            }
            for v in range(N_VIEWS)
        ],
        "correction_tables": [
            {
                "view": t.view,
                "distance_m": float(t.distance_m),
                "size": int(t.du.shape[0]),
                "du": t.du.tolist(),
                "dv": t.dv.tolist(),
            }
            for t in model.tables
        ],
    }


def _field(obj: dict, key: str, where: str):
    if not isinstance(obj, dict) or key not in obj:
        raise HeadModelError(f"{where}: missing field '{key}'")
    return obj[key]


def _number_list(value, n: int, where: str) -> list[float]:
    if not isinstance(value, list) or len(value) != n:
        raise HeadModelError(f"{where}: expected a list of {n} numbers")
    out = []
    for x in value:
        if not isinstance(x, int | float) or isinstance(x, bool) or not math.isfinite(x):
            raise HeadModelError(f"{where}: {x!r} is not a finite number")
        out.append(float(x))
    return out


def _number(obj: dict, key: str, where: str) -> float:
    return _number_list([_field(obj, key, where)], 1, f"{where}, field '{key}'")[0]


def head_from_dict(data: dict, source: str = "<head>") -> HeadModel:
    """Parse and validate a head-model dict; errors name the source and the field."""
    if _field(data, "format", source) != HEAD_FORMAT:
        raise HeadModelError(f"{source}: field 'format' must be '{HEAD_FORMAT}'")
    version = _field(data, "version", source)
    if version != HEAD_FORMAT_VERSION:
        raise HeadModelError(
            f"{source}: field 'version' is {version!r}; this program reads version {HEAD_FORMAT_VERSION}"
        )
    lenses = _field(data, "lenses", source)
    sensors = _field(data, "sensors", source)
    views = _field(data, "views", source)
    for name, items, n in (("lenses", lenses, 6), ("sensors", sensors, 6), ("views", views, 26)):
        if not isinstance(items, list) or len(items) != n:
            raise HeadModelError(f"{source}: field '{name}' must list {n} entries")
    centres = []
    for k, item in enumerate(lenses):
        where = f"{source}: lenses[{k}]"
        if _field(item, "id", where) != k:
            raise HeadModelError(f"{where}, field 'id': expected {k}")
        centres.append(
            _number_list(_field(item, "centre_m", where), 3, f"{where}, field 'centre_m'")
        )
    rotations = []
    for s, item in enumerate(sensors):
        where = f"{source}: sensors[{s}]"
        if _field(item, "id", where) != s:
            raise HeadModelError(f"{where}, field 'id': expected {s}")
        q = _number_list(
            _field(item, "camera_from_head_wxyz", where),
            4,
            f"{where}, field 'camera_from_head_wxyz'",
        )
        if abs(np.linalg.norm(q) - 1.0) > 1e-6:
            raise HeadModelError(f"{where}, field 'camera_from_head_wxyz': not a unit quaternion")
        rotations.append(rotation_from_quat(np.array(q)))
    params = {k: [] for k in ("alpha", "beta", "gamma_rad", "u0", "v0", "roll_rad")}
    for v, item in enumerate(views):
        where = f"{source}: views[{v}]"
        if _field(item, "id", where) != v:
            raise HeadModelError(f"{where}, field 'id': expected {v}")
        if (
            _field(item, "lens", where) != VIEW_LENS[v]
            or _field(item, "sensor", where) != VIEW_SENSOR[v]
        ):
            raise HeadModelError(
                f"{where}: view {v} is lens {VIEW_LENS[v]} -> sensor {VIEW_SENSOR[v]} in this program"
            )
        for key in params:
            params[key].append(_number(item, key, where))
    tables = []
    items = data.get("correction_tables", [])
    if not isinstance(items, list):
        raise HeadModelError(f"{source}: field 'correction_tables' must be a list")
    for i, item in enumerate(items):
        where = f"{source}: correction_tables[{i}]"
        view = _field(item, "view", where)
        if not isinstance(view, int) or not 0 <= view < N_VIEWS:
            raise HeadModelError(f"{where}, field 'view': {view!r} is not a view 0..25")
        size = _field(item, "size", where)
        if not isinstance(size, int) or isinstance(size, bool) or not 2 <= size <= 1000:
            raise HeadModelError(f"{where}, field 'size': {size!r} is not a grid size 2..1000")
        grids = []
        for key in ("du", "dv"):
            rows = _field(item, key, where)
            if not isinstance(rows, list) or len(rows) != size:
                raise HeadModelError(f"{where}, field '{key}': expected {size} rows")
            grids.append([_number_list(r, size, f"{where}, field '{key}'") for r in rows])
        dist = _number(item, "distance_m", where)
        if dist <= 0:
            raise HeadModelError(f"{where}, field 'distance_m': must be > 0")
        tables.append(CorrectionTable(view, dist, np.array(grids[0]), np.array(grids[1])))
    try:
        return HeadModel(
            np.array(centres),
            np.array(rotations),
            np.array(params["alpha"]),
            np.array(params["beta"]),
            np.array(params["gamma_rad"]),
            np.array(params["u0"]),
            np.array(params["v0"]),
            np.array(params["roll_rad"]),
            model=str(_field(data, "model", source)),
            usable_limit=_number(data, "usable_limit", source)
            if "usable_limit" in data
            else USABLE_LIMIT,
            tables=tuple(tables),
            description=str(data.get("description", "")),
        )
    except HeadModelError as exc:
        raise HeadModelError(f"{source}: {exc}") from None


def save_head(model: HeadModel, path: str | Path) -> None:
    """Write a head-model JSON file atomically."""
    atomic_write_text(Path(path), json.dumps(head_to_dict(model), indent=1) + "\n")


def head_from_bytes(data: bytes, source: str = "<head>") -> HeadModel:
    """Parse and validate head-model JSON bytes; errors name ``source``, the line or the field."""
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise HeadModelError(f"{source}: not UTF-8 text ({exc.reason})") from None
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as exc:
        raise HeadModelError(f"{source}, line {exc.lineno}: not valid JSON ({exc.msg})") from None
    except RecursionError:
        raise HeadModelError(f"{source}: JSON nested too deeply") from None
    if not isinstance(obj, dict):
        raise HeadModelError(f"{source}: a head model is a JSON object, not {type(obj).__name__}")
    return head_from_dict(obj, source)


def load_head(path: str | Path) -> HeadModel:
    """Read and validate a head-model JSON file (a regular file; errors name it)."""
    from hiball_graph.fileio import InputFileError, read_regular_file

    path = Path(path)
    try:
        data = read_regular_file(path, "head model")
    except InputFileError as exc:
        raise HeadModelError(str(exc)) from None
    return head_from_bytes(data, str(path))
