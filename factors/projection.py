"""Projection factor of one averaged sighting (one LED seen through one view of the head).

The factor is GTSAM's C++ ``GenericProjectionFactorCal3_S2`` with ``body_P_sensor``: the pose
variable ``X(i)`` is ``world_from_head`` (Pose3), the LED variable ``L(j)`` is a Point3 in W, and
the view's camera sits at ``head_from_camera(view)`` in the head frame, with the pinhole
calibration ``Cal3_S2(fx, fy, s, u0, v0)`` of that view (docs/system.md: head, revised model of thesis §5.3).

Error (2-vector, normalized LEPD units): predicted (u, v) - measured ideal (u, v), where the
measurement has already been through the view's correction table (``head.ideal_from_measured``).
The noise is ``Diagonal.Sigmas([sigma_u, sigma_v])`` (the sample standard error of the averaged
reading), optionally wrapped in a robust Huber, Cauchy or Geman-McClure kernel whose threshold is in
units of sigma. Jacobians follow GTSAM's Pose3 tangent [omega, v] (right perturbation).

Behind the camera (docs/system.md: library notes): GTSAM's factor returns a constant error of
2·fx per axis and zero Jacobians (``throwCheirality=False``), the rule every projection factor
here follows (``head.behind_camera_error``), so such a sighting neither moves the solution nor
crashes it; the calibration flags sightings whose depth is not positive.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from hiball_graph.head import N_VIEWS, HeadModel

ROBUST_KINDS = ("none", "huber", "cauchy", "geman-mcclure")


@dataclass(frozen=True)
class ViewCameras:
    """Per-view GTSAM calibration and head_from_camera pose, built once from a head model."""

    calibrations: tuple[gtsam.Cal3_S2, ...]
    head_from_camera: tuple[gtsam.Pose3, ...]


def view_cameras(head: HeadModel) -> ViewCameras:
    """GTSAM objects of the 26 views of ``head``."""
    cals, poses = [], []
    for v in range(N_VIEWS):
        cals.append(gtsam.Cal3_S2(*head.calibration(v)))
        R, t = head.head_from_camera(v)
        poses.append(gtsam.Pose3(gtsam.Rot3(R), gtsam.Point3(*t)))
    return ViewCameras(tuple(cals), tuple(poses))


def sighting_noise(
    sigma_uv: np.ndarray, robust: str = "none", threshold: float = 3.0
) -> gtsam.noiseModel.Base:
    """Diagonal noise (sigma_u, sigma_v), optionally wrapped in a Huber, Cauchy or Geman-McClure
    kernel (the last two redescend: a gross outlier's pull vanishes).

    ``threshold`` is the kernel parameter k in units of sigma (the whitened residual).
    """
    sigma_uv = np.asarray(sigma_uv, dtype=float).reshape(2)
    if not np.all(np.isfinite(sigma_uv)) or np.any(sigma_uv <= 0):
        raise ValueError(f"sighting sigma must be finite and > 0, got {sigma_uv}")
    base = gtsam.noiseModel.Diagonal.Sigmas(sigma_uv)
    if robust == "none":
        return base
    if robust == "huber":
        kernel = gtsam.noiseModel.mEstimator.Huber.Create(threshold)
    elif robust == "cauchy":
        kernel = gtsam.noiseModel.mEstimator.Cauchy.Create(threshold)
    elif robust == "geman-mcclure":
        kernel = gtsam.noiseModel.mEstimator.GemanMcClure.Create(threshold)
    else:
        raise ValueError(f"robust kernel {robust!r} is not one of {ROBUST_KINDS}")
    return gtsam.noiseModel.Robust.Create(kernel, base)


def projection_factor(
    cameras: ViewCameras,
    view: int,
    uv: np.ndarray,
    noise: gtsam.noiseModel.Base,
    pose_key: int,
    led_key: int,
) -> gtsam.GenericProjectionFactorCal3_S2:
    """The factor of one sighting: LED ``led_key`` seen through ``view`` from pose ``pose_key``.

    ``uv`` is the ideal (table-corrected) measurement in normalized LEPD units.
    """
    uv = np.asarray(uv, dtype=float).reshape(2)
    return gtsam.GenericProjectionFactorCal3_S2(
        gtsam.Point2(uv[0], uv[1]),
        noise,
        pose_key,
        led_key,
        cameras.calibrations[int(view)],
        cameras.head_from_camera[int(view)],
    )
