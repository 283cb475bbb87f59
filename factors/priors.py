"""Priors of the ceiling calibration: LEDs at the nominal map, head poses at their initial guess.

- LED prior: ``PriorFactorPoint3`` at the vendor's nominal position, isotropic sigma (m). The
  default sigma treats the installation tolerance of 1/2 in (12.7 mm, thesis §2.2.2) as a 3-sigma
  bound: 4.23 mm per axis. (The simulated installation error of docs/system.md: ceiling, uniform in a 10 mm
  sphere per strip end plus 1 mm per LED, has a standard deviation of about 4.5 mm per axis, so
  this prior is honest, not optimistic.)
- Pose prior: two C++ factors, ``PoseRotationPrior3D`` (error Log(R0^T R), rad) and
  ``PoseTranslationPrior3D`` (error t - t0 in W, m), rather than ``PriorFactorPose3``: with
  isotropic sigmas they say the same thing, and their errors are simple enough to reproduce
  exactly outside GTSAM (the scipy benchmark does).
"""

from __future__ import annotations

import gtsam
import numpy as np

from hiball_graph.ceiling import INSTALL_TOLERANCE_M

LED_PRIOR_SIGMA_M = INSTALL_TOLERANCE_M / 3.0


def led_prior(
    key: int, nominal: np.ndarray, sigma_m: float | np.ndarray
) -> gtsam.PriorFactorPoint3:
    """Prior on an LED at its nominal position (3,) in W: isotropic (``sigma_m`` a number, m)
    or per axis (``sigma_m`` (3,), m, diagonal)."""
    p = np.asarray(nominal, dtype=float).reshape(3)
    sig = np.asarray(sigma_m, dtype=float)
    if sig.ndim == 0:
        noise = gtsam.noiseModel.Isotropic.Sigma(3, float(sig))
    else:
        noise = gtsam.noiseModel.Diagonal.Sigmas(sig.reshape(3))
    return gtsam.PriorFactorPoint3(key, gtsam.Point3(*p), noise)


def pose_prior(
    key: int, pose: gtsam.Pose3, sigma_rot_rad: float, sigma_trans_m: float
) -> list[gtsam.NonlinearFactor]:
    """Rotation and translation priors on a head pose (world_from_head) at ``pose``."""
    return [
        gtsam.PoseRotationPrior3D(key, pose, gtsam.noiseModel.Isotropic.Sigma(3, sigma_rot_rad)),
        gtsam.PoseTranslationPrior3D(key, pose, gtsam.noiseModel.Isotropic.Sigma(3, sigma_trans_m)),
    ]
