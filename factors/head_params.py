"""The head's revised-model parameters as graph variables, for a ceiling campaign (thesis §5.3).

The same parametrisation as the goniometer calibration (``factors.intrinsics``, keys of
``hiball_graph.keys``): lens centre c_l (``Point3``, H, m) per lens, ``lens_centre(l)``; sensor
rotation R_s (``Rot3``, camera_from_head, right perturbation R' = R Exp(phi)) per sensor,
``sensor_rotation(s)``; pinhole calibration K'_v (``Cal3_S2`` (fx, fy, s, u0, v0), normalized
sensor units; its tangent is that 5-vector) per view, ``view_calibration(v)``. View v = (lens l,
sensor s) projects a head-frame point q as x_c = R_s (q - c_l), u = fx x/z + s y/z + u0,
v = fy y/z + v0: the revised model of ``head.HeadModel`` (roll = 0). The correction tables are
not variables: they are held as they are.

- ``project_rows``: that projection for N points each through its own (c, R, K') (vectorized),
  with its Jacobians; ``factors.intrinsics.project_revised`` is the same for one view (a test
  holds them together).
- ``insert_head_values`` / ``head_from_values``: a ``HeadModel`` to and from ``gtsam.Values``.
- ``head_from_parameters``: (c, R, K') arrays to a revised ``HeadModel`` (the goniometer
  calibration builds its result with it too).
- ``head_prior_factors``: GTSAM's C++ priors (``PriorFactorPoint3``, ``PriorFactorRot3``,
  ``PriorFactorCal3_S2``) that hold a head at a reference model with given sigmas.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from hiball_graph import keys
from hiball_graph.geometry import skew
from hiball_graph.head import (
    N_LENSES,
    N_SENSORS,
    N_VIEWS,
    HeadModel,
    HeadModelError,
    pinhole_jacobian,
)

__all__ = [
    "HeadPriorSigmas",
    "head_from_parameters",
    "head_from_values",
    "head_keys",
    "head_prior_factors",
    "insert_head_values",
    "project_rows",
]


def project_rows(
    q: np.ndarray, c: np.ndarray, R: np.ndarray, cal: np.ndarray, jacobians: bool = False
) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray] | None]:
    """Revised-model projection of head-frame points q (N, 3), row n through lens centre c[n]
    (N, 3), camera_from_head R[n] (N, 3, 3) and calibration cal[n] (N, 5) = (fx, fy, s, u0, v0).

    Returns (uv (N, 2), depth z_c (N,), Jacobians or None): 'q' (N, 2, 3), 'c' (N, 2, 3),
    'R' (N, 2, 3) (right perturbation of R), 'cal' (N, 2, 5).
    """
    d = q - c
    xc = np.einsum("nij,nj->ni", R, d)
    fx, fy, s, u0, v0 = (cal[:, i] for i in range(5))
    xn, yn, Jx = pinhole_jacobian(xc, fx, fy, s)
    uv = np.stack([fx * xn + s * yn + u0, fy * yn + v0], axis=1)
    if not jacobians:
        return uv, xc[:, 2], None
    Jq = Jx @ R
    Jcal = np.zeros((len(q), 2, 5))
    Jcal[:, 0, 0] = xn
    Jcal[:, 0, 2] = yn
    Jcal[:, 0, 3] = 1.0
    Jcal[:, 1, 1] = yn
    Jcal[:, 1, 4] = 1.0
    return uv, xc[:, 2], {"q": Jq, "c": -Jq, "R": -Jq @ skew(d), "cal": Jcal}


def head_keys() -> list[int]:
    """The 38 keys of a head: 6 lens centres, 6 sensor rotations, 26 view calibrations."""
    return (
        [keys.lens_centre(k) for k in range(N_LENSES)]
        + [keys.sensor_rotation(s) for s in range(N_SENSORS)]
        + [keys.view_calibration(v) for v in range(N_VIEWS)]
    )


def _require_revised(model: HeadModel) -> None:
    if model.model != "revised" or np.any(model.roll != 0.0):
        raise HeadModelError(
            "the head's parameters as variables need a revised-model head (no per-view roll); "
            f"this one is {model.model!r}"
        )


def insert_head_values(values: gtsam.Values, model: HeadModel) -> gtsam.Values:
    """Insert the head's 38 variables (module docstring) into ``values``; returns it."""
    _require_revised(model)
    for k in range(N_LENSES):
        values.insert(keys.lens_centre(k), np.asarray(model.lens_centres[k], dtype=float))
    for s in range(N_SENSORS):
        values.insert(keys.sensor_rotation(s), gtsam.Rot3(model.sensor_rotations[s]))
    for v in range(N_VIEWS):
        values.insert(keys.view_calibration(v), gtsam.Cal3_S2(*model.calibration(v)))
    return values


def head_from_parameters(
    centres: np.ndarray,
    rotations: np.ndarray,
    cals: np.ndarray,
    template: HeadModel,
    description: str,
    tables: tuple = (),
) -> HeadModel:
    """A revised ``HeadModel`` from lens centres (6, 3), sensor rotations (6, 3, 3) and view
    calibrations (26, 5) (fx, fy, s, u0, v0): alpha = fx, gamma = atan2(fy, s),
    beta = fy sin(gamma); ``template`` gives the usable limit."""
    fx, fy, s, u0, v0 = np.asarray(cals, dtype=float).T
    gamma = np.arctan2(fy, s)
    beta = fy * np.sin(gamma)
    return HeadModel(
        np.asarray(centres, dtype=float),
        np.asarray(rotations, dtype=float),
        fx,
        beta,
        gamma,
        u0,
        v0,
        np.zeros(N_VIEWS),
        model="revised",
        usable_limit=template.usable_limit,
        tables=tuple(tables),
        description=description,
    )


def head_from_values(values: gtsam.Values, template: HeadModel, description: str) -> HeadModel:
    """The head held in ``values``, with the correction tables of ``template`` (held)."""
    centres = np.array([values.atPoint3(keys.lens_centre(k)) for k in range(N_LENSES)])
    rotations = np.array(
        [values.atRot3(keys.sensor_rotation(s)).matrix() for s in range(N_SENSORS)]
    )
    cals = np.array([values.atCal3_S2(keys.view_calibration(v)).vector() for v in range(N_VIEWS)])
    return head_from_parameters(centres, rotations, cals, template, description, template.tables)


@dataclass(frozen=True)
class HeadPriorSigmas:
    """1-sigma of a head prior: lens centres (m, per axis), sensor rotations (rad, per axis),
    focal terms fx, fy (relative), skew s and principal point u0, v0 (normalized sensor units)."""

    lens_m: float = 1e-4
    rotation_rad: float = 1e-3
    focal_rel: float = 1e-4
    skew: float = 1e-4
    principal: float = 1e-4

    def __post_init__(self) -> None:
        for name in ("lens_m", "rotation_rad", "focal_rel", "skew", "principal"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"HeadPriorSigmas.{name} must be finite and > 0, got {value}")

    def calibration_sigmas(self, model: HeadModel, view: int) -> np.ndarray:
        """(5,) sigmas of view ``view``'s (fx, fy, s, u0, v0)."""
        fx, fy, _, _, _ = model.calibration(view)
        return np.array(
            [
                self.focal_rel * fx,
                self.focal_rel * fy,
                self.skew,
                self.principal,
                self.principal,
            ]
        )

    def diagonal(self, model: HeadModel) -> np.ndarray:
        """(166,) prior sigmas in the order of ``head_keys`` (each key's tangent)."""
        parts = [np.full(3 * N_LENSES, self.lens_m), np.full(3 * N_SENSORS, self.rotation_rad)]
        parts += [self.calibration_sigmas(model, v) for v in range(N_VIEWS)]
        return np.concatenate(parts)


def head_prior_factors(model: HeadModel, sigmas: HeadPriorSigmas) -> gtsam.NonlinearFactorGraph:
    """C++ priors holding the 38 head variables at ``model`` with ``sigmas``."""
    _require_revised(model)
    graph = gtsam.NonlinearFactorGraph()
    lens_noise = gtsam.noiseModel.Isotropic.Sigma(3, sigmas.lens_m)
    rot_noise = gtsam.noiseModel.Isotropic.Sigma(3, sigmas.rotation_rad)
    for k in range(N_LENSES):
        graph.add(
            gtsam.PriorFactorPoint3(
                keys.lens_centre(k), np.asarray(model.lens_centres[k], dtype=float), lens_noise
            )
        )
    for s in range(N_SENSORS):
        graph.add(
            gtsam.PriorFactorRot3(
                keys.sensor_rotation(s), gtsam.Rot3(model.sensor_rotations[s]), rot_noise
            )
        )
    for v in range(N_VIEWS):
        graph.add(
            gtsam.PriorFactorCal3_S2(
                keys.view_calibration(v),
                gtsam.Cal3_S2(*model.calibration(v)),
                gtsam.noiseModel.Diagonal.Sigmas(sigmas.calibration_sigmas(model, v)),
            )
        )
    return graph
