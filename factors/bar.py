"""Calibration-bar factors (thesis §4.2.1, docs/system.md: calibration).

The bar has 4 stations (0..3 here; the thesis's 1..4); the HiBall plate mounts at each station in
4 orientations. Two factor families:

- ``bar_range_factor``: GTSAM's C++ ``RangeFactorPose3``: the distance between the translations
  of two head poses (world_from_head, m) equals the bar's known station distance. Error
  ||t_a - t_b|| - length (m).
- ``station_translation_factor`` (constrained bar, thesis eq. 4.26): for one bar position and one
  orientation, the pose at station i is the pose at station 0 moved by a pure translation T (a
  Point3 variable ``T(orientation, station)``, expressed in the station-0 head frame, shared by all bar positions):
  ``X_i = X_0 ∘ Pose3(I, T)``. A ``CustomFactor`` on (X_0, X_i, T) with error in the Pose3 tangent
  [omega (rad), v (m)] (GTSAM convention, right perturbation):

      e = Log( Pose3(I, T)^-1 · X_0^-1 · X_i )

  It is zero when the constraint holds. Analytic Jacobians, with E = Pose3(I, T)^-1 X_0^-1 X_i,
  D = X_0^-1 X_i and Jl = Pose3.LogmapDerivative(E) (the inverse right Jacobian of SE(3)):
      de/dX_i = Jl,   de/dX_0 = -Jl · Ad(D^-1),   de/dT = -Jl · Ad(E^-1) · [0; I3].
  (Perturbing T by dT is Pose3(I, T) · Exp([0, dT]) exactly, since the rotation is I.)
  A small sigma makes the factor a hard constraint (the thesis's formulation); a sigma at the
  bar's real play (thesis §5.2: ~0.2 deg, ~0.03 mm) makes it a soft one.
"""

from __future__ import annotations

import gtsam
import numpy as np


def bar_range_factor(
    key_a: int, key_b: int, length_m: float, sigma_m: float
) -> gtsam.RangeFactorPose3:
    """Known distance (m) between the head poses at two stations of one bar placement."""
    return gtsam.RangeFactorPose3(
        key_a, key_b, float(length_m), gtsam.noiseModel.Isotropic.Sigma(1, float(sigma_m))
    )


def station_translation_error(
    X0: gtsam.Pose3, Xi: gtsam.Pose3, T: np.ndarray, jacobians: bool = False
) -> tuple[np.ndarray, list[np.ndarray] | None]:
    """Error (6,) of X_i = X_0 ∘ Pose3(I, T) and, on request, the Jacobians [dX0 (6x6), dXi (6x6),
    dT (6x3)]."""
    M = gtsam.Pose3(gtsam.Rot3(), gtsam.Point3(*np.asarray(T, dtype=float).reshape(3)))
    D = X0.between(Xi)
    E = M.between(D)
    e = gtsam.Pose3.Logmap(E)
    if not jacobians:
        return e, None
    Jl = gtsam.Pose3.LogmapDerivative(E)
    J_i = Jl
    J_0 = -Jl @ D.inverse().AdjointMap()
    J_T = -(Jl @ E.inverse().AdjointMap())[:, 3:]
    return e, [J_0, J_i, J_T]


def _error_callback(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
    k0, ki, kt = this.keys()
    e, J = station_translation_error(
        values.atPose3(k0), values.atPose3(ki), values.atPoint3(kt), jacobians is not None
    )
    if jacobians is not None:
        for n in range(3):
            jacobians[n] = np.asfortranarray(J[n])
    return e


def station_translation_factor(
    key_station0: int,
    key_station_i: int,
    key_translation: int,
    sigma_rot_rad: float,
    sigma_trans_m: float,
) -> gtsam.CustomFactor:
    """Constrained-bar factor X_i = X_0 ∘ Pose3(I, T) (see module docstring)."""
    sigmas = np.array([sigma_rot_rad] * 3 + [sigma_trans_m] * 3, dtype=float)
    noise = gtsam.noiseModel.Diagonal.Sigmas(sigmas)
    return gtsam.CustomFactor(
        noise, [key_station0, key_station_i, key_translation], _error_callback
    )
