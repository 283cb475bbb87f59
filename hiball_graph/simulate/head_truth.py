"""The simulated *true* head: machined geometry plus lens distortion and LEPD non-linearity.

Only simulators use this module (it is the truth). A ``TrueHead`` measures an LED at p_H (head
frame H, m) through a view as

    uv_measured = Distortion.apply(view, ray_plane_measurement(geometry, view, p_H)),

i.e. the exact ray-plane intersection of the machined geometry (docs/system.md: head; a pinhole camera per view,
``head.model_from_geometry``), then the per-view lens distortion, then the per-sensor LEPD
non-linearity. Neither distortion is representable by a pinhole model; they are what the
correction tables of thesis §2.3/§3.2 absorb.

Distortion model (all in normalized sensor units, dimensionless):
- Lens (per view v): radial about the view's principal point pp_v (the foot of the perpendicular
  from the lens centre on the sensor plane, the point (u0, v0) of the true pinhole model), with the
  field tangent rho = |uv - pp_v| / alpha_v:  uv1 = pp_v + (uv - pp_v)(1 + k1 rho^2 + k2 rho^4).
  Secondary views have pp far off the sensor (rho ~ 0.6): their distortion is large but mostly
  affine over the 6 deg window (absorbed by K'); its curvature is what remains.
- LEPD (per sensor s), a cubic growing toward the edges (thesis §2.2.1: only |u|, |v| <= 0.8 is
  "linear"): u_m = u1 + a_u u1^3 + b_u u1 v1^2, v_m = v1 + a_v v1^3 + b_v v1 u1^2.

Magnitudes (``distortion_level=1``): k1 ~ N(0, 5e-3), k2 ~ N(0, 2e-3), a ~ N(0, 3e-3),
b ~ N(0, 1.5e-3). After the best pinhole fit this leaves ~1-4e-4 RMS per axis (primary views mostly
the LEPD cubic, secondary views the radial curvature), i.e. a few times the noise floor of a
100-reading goniometer average (~9e-5 RMS over 0.6/1.0/1.4 m), as in thesis table 5.7 where the
tables divide the pinhole residual by 2.5-3. Machining defaults (``perturbed_head``): lens and sensor
centres N(0, 0.2 mm) per axis, sensor tilt N(0, 2 mrad) about each in-plane axis, sensor roll
N(0, 5 mrad), LEPD scale N(0, 1 %) per axis, skew (v axis rotated in the plane) N(0, 2 mrad). The
initial UNC model, which keeps the mechanical lens centres, sees these as ~1e-3 residuals
(parallax between the three LED distances); the revised model of §5.3 absorbs them exactly.

``load_goniometer_truth(dir)`` reads back the true head of a goniometer simulation (its truth
dataset: head_truth.json, and the geometry and distortion in the metadata), so that a ceiling
campaign can be simulated with the very head a goniometer campaign calibrated
(``hiball simulate campaign --head-truth-from``).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hiball_graph.geometry import so3_exp
from hiball_graph.head import (
    N_SENSORS,
    N_VIEWS,
    VIEW_SENSOR,
    HeadGeometry,
    HeadModel,
    load_head,
    model_from_geometry,
    nominal_geometry,
    project_head,
    ray_plane_measurement,
)

__all__ = [
    "Distortion",
    "GoniometerTruthHead",
    "TrueHead",
    "geometry_from_dict",
    "geometry_to_dict",
    "load_goniometer_truth",
    "nominal_true_head",
    "perturbed_head",
    "true_head_from_metadata",
    "true_head_metadata",
]

K1_SIGMA = 5e-3
K2_SIGMA = 2e-3
LEPD_CUBIC_SIGMA = 3e-3
LEPD_CROSS_SIGMA = 1.5e-3


@dataclass(frozen=True)
class Distortion:
    """Per-view radial lens distortion and per-sensor LEPD cubic (see module docstring).

    centre: (26, 2) radial centre pp_v (sensor units); radius_scale: (26,) alpha_v (sensor units per
    unit field tangent); k1, k2: (26,); lepd_cubic: (6, 2) (a_u, a_v); lepd_cross: (6, 2) (b_u, b_v).
    """

    centre: np.ndarray
    radius_scale: np.ndarray
    k1: np.ndarray
    k2: np.ndarray
    lepd_cubic: np.ndarray
    lepd_cross: np.ndarray

    def __post_init__(self) -> None:
        shapes = {
            "centre": (N_VIEWS, 2),
            "radius_scale": (N_VIEWS,),
            "k1": (N_VIEWS,),
            "k2": (N_VIEWS,),
            "lepd_cubic": (N_SENSORS, 2),
            "lepd_cross": (N_SENSORS, 2),
        }
        for name, shape in shapes.items():
            arr = np.array(getattr(self, name), dtype=float)
            if arr.shape != shape or not np.all(np.isfinite(arr)):
                raise ValueError(f"Distortion.{name}: expected finite {shape}, got {arr.shape}")
            object.__setattr__(self, name, arr)
        if np.any(self.radius_scale <= 0):
            raise ValueError("Distortion.radius_scale must be > 0")

    @staticmethod
    def none() -> Distortion:
        """The identity (no distortion)."""
        return Distortion(
            np.zeros((N_VIEWS, 2)),
            np.ones(N_VIEWS),
            np.zeros(N_VIEWS),
            np.zeros(N_VIEWS),
            np.zeros((N_SENSORS, 2)),
            np.zeros((N_SENSORS, 2)),
        )

    @property
    def is_identity(self) -> bool:
        return not (
            np.any(self.k1) or np.any(self.k2) or np.any(self.lepd_cubic) or np.any(self.lepd_cross)
        )

    def apply(self, views: np.ndarray, uv_ideal: np.ndarray) -> np.ndarray:
        """Ideal (ray-plane) sensor coordinates (N, 2) -> measured (N, 2); NaN stays NaN."""
        views = np.asarray(views, dtype=np.int64)
        uv = np.atleast_2d(np.asarray(uv_ideal, dtype=float))
        views = np.broadcast_to(views, uv.shape[:1])
        c = self.centre[views]
        r = uv - c
        rho2 = np.einsum("ij,ij->i", r, r) / self.radius_scale[views] ** 2
        radial = 1.0 + self.k1[views] * rho2 + self.k2[views] * rho2**2
        uv1 = c + r * radial[:, None]
        s = VIEW_SENSOR[views]
        u1, v1 = uv1[:, 0], uv1[:, 1]
        a, b = self.lepd_cubic[s], self.lepd_cross[s]
        um = u1 + a[:, 0] * u1**3 + b[:, 0] * u1 * v1**2
        vm = v1 + a[:, 1] * v1**3 + b[:, 1] * v1 * u1**2
        return np.stack([um, vm], axis=1)

    def to_dict(self) -> dict:
        """JSON-ready parameters (for a truth dataset's metadata)."""
        return {
            "model": (
                "uv1 = pp + (uv - pp)(1 + k1 rho^2 + k2 rho^4), rho = |uv - pp| / alpha (per view); "
                "u_m = u1 + a_u u1^3 + b_u u1 v1^2, v_m = v1 + a_v v1^3 + b_v v1 u1^2 (per sensor)"
            ),
            "centre": self.centre.tolist(),
            "radius_scale": self.radius_scale.tolist(),
            "k1": self.k1.tolist(),
            "k2": self.k2.tolist(),
            "lepd_cubic": self.lepd_cubic.tolist(),
            "lepd_cross": self.lepd_cross.tolist(),
        }

    @staticmethod
    def from_dict(data: dict) -> Distortion:
        return Distortion(
            np.array(data["centre"]),
            np.array(data["radius_scale"]),
            np.array(data["k1"]),
            np.array(data["k2"]),
            np.array(data["lepd_cubic"]),
            np.array(data["lepd_cross"]),
        )


@dataclass(frozen=True)
class TrueHead:
    """A true (simulated) head: physical geometry + distortion."""

    geometry: HeadGeometry
    distortion: Distortion

    def ideal(self, views: np.ndarray, p_H: np.ndarray) -> np.ndarray:
        """Undistorted ray-plane measurement (N, 2) of LEDs p_H (N, 3)."""
        return ray_plane_measurement(self.geometry, views, p_H)

    def measure(self, views: np.ndarray, p_H: np.ndarray) -> np.ndarray:
        """Noise-free measured (u, v) (N, 2) of LEDs p_H (N, 3) seen through views (N,)."""
        views = np.asarray(views, dtype=np.int64)
        uv = self.ideal(views, p_H)
        if self.distortion.is_identity:
            return uv
        return self.distortion.apply(views, uv)


def geometry_to_dict(g: HeadGeometry) -> dict:
    """JSON-ready physical geometry (m, head frame H), as truth datasets store it."""
    return {
        "lens_centres_m": g.lens_centres.tolist(),
        "sensor_centres_m": g.sensor_centres.tolist(),
        "sensor_u_axes_m": g.sensor_u_axes.tolist(),
        "sensor_v_axes_m": g.sensor_v_axes.tolist(),
        "usable_limit": g.usable_limit,
    }


def geometry_from_dict(data: dict, usable_limit: float | None = None) -> HeadGeometry:
    """Inverse of ``geometry_to_dict`` (``usable_limit`` overrides the stored one)."""
    limit = usable_limit if usable_limit is not None else data.get("usable_limit")
    extra = {} if limit is None else {"usable_limit": float(limit)}
    return HeadGeometry(
        np.array(data["lens_centres_m"], float),
        np.array(data["sensor_centres_m"], float),
        np.array(data["sensor_u_axes_m"], float),
        np.array(data["sensor_v_axes_m"], float),
        **extra,
    )


def true_head_metadata(head: TrueHead) -> dict:
    """What a truth dataset's metadata records of its true head (``true_head_from_metadata``)."""
    return {
        "true_geometry": geometry_to_dict(head.geometry),
        "distortion": head.distortion.to_dict(),
    }


def true_head_from_metadata(meta: dict, source: str) -> TrueHead:
    """The true head recorded in a truth dataset's metadata; ``ValueError`` naming ``source``
    when it is not there (truths written before heads were recorded)."""
    missing = [k for k in ("true_geometry", "distortion") if k not in meta]
    if missing:
        raise ValueError(
            f"{source}: the truth records no true head (no metadata.{missing[0]}): simulate it "
            "again with this version"
        )
    try:
        return TrueHead(
            geometry_from_dict(meta["true_geometry"]), Distortion.from_dict(meta["distortion"])
        )
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{source}: metadata.true_geometry / distortion: {e}") from None


def nominal_true_head() -> TrueHead:
    """The nominal mechanical design without distortion."""
    return TrueHead(nominal_geometry(), Distortion.none())


def _random_distortion(
    rng: np.random.Generator, geometry: HeadGeometry, level: float
) -> Distortion:
    model = model_from_geometry(geometry)
    return Distortion(
        centre=np.stack([model.u0, model.v0], axis=1),
        radius_scale=model.alpha.copy(),
        k1=level * K1_SIGMA * rng.standard_normal(N_VIEWS),
        k2=level * K2_SIGMA * rng.standard_normal(N_VIEWS),
        lepd_cubic=level * LEPD_CUBIC_SIGMA * rng.standard_normal((N_SENSORS, 2)),
        lepd_cross=level * LEPD_CROSS_SIGMA * rng.standard_normal((N_SENSORS, 2)),
    )


def perturbed_head(
    rng: np.random.Generator,
    machining_sigma_m: float = 2e-4,
    sensor_tilt_sigma_rad: float = 2e-3,
    sensor_roll_sigma_rad: float = 5e-3,
    scale_sigma: float = 0.01,
    skew_sigma_rad: float = 2e-3,
    distortion_level: float = 1.0,
) -> TrueHead:
    """A head with machining errors and distortion drawn from ``rng`` (magnitudes: module doc).

    Lens centres and sensor centres move by N(0, machining_sigma_m) per axis; each sensor's axes
    rotate by a small rotation (tilt about its u and v axes, roll about its normal); the u/v axis
    lengths (LEPD scale) change by N(0, scale_sigma) each and the v axis turns in the sensor plane
    by the skew angle. ``distortion_level`` scales every distortion coefficient (0: none).
    """
    nom = nominal_geometry()
    lenses = nom.lens_centres + machining_sigma_m * rng.standard_normal((6, 3))
    centres = nom.sensor_centres + machining_sigma_m * rng.standard_normal((6, 3))
    u_axes = np.empty((6, 3))
    v_axes = np.empty((6, 3))
    for s in range(N_SENSORS):
        eu, ev = nom.sensor_u_axes[s], nom.sensor_v_axes[s]
        hu, hv = np.linalg.norm(eu), np.linalg.norm(ev)
        a1, a2 = eu / hu, ev / hv
        n = np.cross(a1, a2)
        tilt = sensor_tilt_sigma_rad * rng.standard_normal(2)
        roll = sensor_roll_sigma_rad * rng.standard_normal()
        R = so3_exp(tilt[0] * a1 + tilt[1] * a2 + roll * n)
        skew = skew_sigma_rad * rng.standard_normal()
        scale = 1.0 + scale_sigma * rng.standard_normal(2)
        a2_skewed = np.cos(skew) * a2 - np.sin(skew) * a1
        u_axes[s] = R @ (hu * scale[0] * a1)
        v_axes[s] = R @ (hv * scale[1] * a2_skewed)
    geometry = HeadGeometry(lenses, centres, u_axes, v_axes, nom.usable_limit)
    return TrueHead(geometry, _random_distortion(rng, geometry, distortion_level))


@dataclass(frozen=True)
class GoniometerTruthHead:
    """The true head of a goniometer simulation, read back from its truth dataset.

    pinhole: head_truth.json (``model_from_geometry`` of the true geometry, no tables);
    geometry: the true physical geometry (metadata ``true_geometry``); distortion: the true
    distortion (metadata ``distortion``); source: the truth dataset directory; dataset_id: its id.
    """

    pinhole: HeadModel
    geometry: HeadGeometry
    distortion: Distortion
    source: str
    dataset_id: str

    def measure(self, views: np.ndarray, p_H: np.ndarray) -> np.ndarray:
        """Noise-free measured (u, v) (N, 2): distortion.apply(views, project_head(pinhole).uv).

        ``project_head`` of ``model_from_geometry(g)`` equals ``ray_plane_measurement(g)``, so this
        is what the goniometer simulation measured (``TrueHead.measure``), to rounding.
        """
        views = np.asarray(views, dtype=np.int64)
        uv = project_head(self.pinhole, views, p_H).uv
        if self.distortion.is_identity:
            return uv
        return self.distortion.apply(views, uv)


def load_goniometer_truth(path: str | os.PathLike[str]) -> GoniometerTruthHead:
    """Read the true head of a goniometer simulation: ``path`` is its truth dataset (``OUT/truth``)
    or the simulation's ``OUT``. Raises ``ValueError`` when it is not one."""
    from hiball_graph.dataset import load_dataset

    root = Path(path)
    if not (root / "manifest.json").exists() and (root / "truth" / "manifest.json").exists():
        root = root / "truth"
    ds = load_dataset(root, expected_kind="truth")
    meta = ds.metadata
    missing = [k for k in ("goniometer_truth", "true_geometry", "distortion") if k not in meta]
    if missing or not ds.has_file("head_truth"):
        what = ", ".join(
            [f"metadata.{k}" for k in missing]
            + ([] if ds.has_file("head_truth") else ["head_truth.json"])
        )
        raise ValueError(f"{root}: not the truth of a goniometer simulation (no {what})")
    pinhole = load_head(ds.file_path("head_truth"))
    geometry = geometry_from_dict(meta["true_geometry"], pinhole.usable_limit)
    if pinhole.tables:
        raise ValueError(f"{root}: head_truth.json must be a pinhole model without tables")
    geometric = model_from_geometry(geometry)
    worst = max(
        float(np.max(np.abs(getattr(pinhole, k) - getattr(geometric, k))))
        for k in ("lens_centres", "view_rotations", "fx", "fy", "skew", "u0", "v0")
    )
    if worst > 1e-9:
        raise ValueError(
            f"{root}: head_truth.json disagrees with metadata.true_geometry (by {worst:.3g})"
        )
    return GoniometerTruthHead(
        pinhole, geometry, Distortion.from_dict(meta["distortion"]), str(root), ds.dataset_id
    )
