"""Comparison of a calibration with ground truth, for reports only (docs/system.md: validation; architecture layer 5).

The estimator never calls this. A report compares against a truth dataset (kind "truth") that
the user names or that sits beside the measurements (``DATASET/../truth``).

Two comparisons, each against its matching covariance:
- in the world frame (docs/system.md: frames, what ``ceiling.csv`` holds): the truth is first
  expressed in the *same* frame definition as the calibration (``frame_of_truth``: the truth's
  own fit onto the nominal map, or its own LED 0, first row and column), so that the comparison
  is apples to apples; error = estimate - truth, against ``led_cov`` (which includes the frame
  definition's own uncertainty; with the thesis frame, set by a few LEDs, these errors are
  strongly correlated: one draw).
- shape: after the best rigid fit of the estimate on the truth over the LEDs that define the
  shape (``CalibrationResult.shape_members``, ``solve.shape_members``: the well-determined
  seen LEDs; unweighted least squares, no scale), against ``led_cov_shape`` (same fit, propagated).
Fractions "inside 3 sigma": per axis |e| < 3 sigma (Gaussian: 99.73 %), on all three axes at
once (99.2 %), and Mahalanobis eᵀΣ⁻¹e < 14.16 (chi-square 3 dof, 99.73 %).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hiball_graph.calibration.problem import CampaignData
from hiball_graph.calibration.solve import CalibrationResult
from hiball_graph.ceiling import ceiling_frame, nominal_fit_frame
from hiball_graph.geometry import angle_between_rotations

CHI2_3DOF_9973 = 14.156


def load_truth(path: str | Path, measurement) -> dict:
    """Truth arrays {'leds': (n, 3), 'pose_ids', 'R', 't'} of a truth dataset (checked against
    the measurement dataset when ``measurement`` is a loaded Dataset)."""
    from hiball_graph.dataset import load_dataset, truth_ceiling, truth_dataset, truth_poses

    if measurement is None:
        truth = load_dataset(path, expected_kind="truth")
    else:
        truth = truth_dataset(path, measurement)
    out: dict = {}
    if truth.has_table("truth_ceiling"):
        ids, xyz = truth_ceiling(truth)
        leds = np.full((int(ids.max()) + 1, 3), np.nan)
        leds[ids] = xyz
        out["leds"] = leds
    if truth.has_table("truth_poses"):
        out["pose_ids"] = truth.table("truth_poses")["pose_id"]
        out["R"], out["t"] = truth_poses(truth, out["pose_ids"])
    return out


def rigid_fit(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) minimizing Σ ||R a + t - b||² (Kabsch/Umeyama without scale)."""
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    U, _, Vt = np.linalg.svd((b - cb).T @ (a - ca))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    return R, cb - R @ ca


def consistency(err: np.ndarray, cov: np.ndarray) -> dict:
    """How many errors (K, 3) fall inside 3 sigma of their covariances (K, 3, 3): per axis
    (|e| < 3 sigma, 99.73 % for a right Gaussian) and Mahalanobis (e^T S^-1 e < 14.156), and
    the mean Mahalanobis square (3 for a right covariance)."""
    if not np.all(np.isfinite(cov)):  # no covariances (--covariance none)
        return {
            "fraction_inside_3sigma_per_axis": None,
            "fraction_inside_3sigma_per_axis_xyz": None,
            "fraction_inside_3sigma_all_axes": None,
            "fraction_inside_3sigma_mahalanobis": None,
            "mean_mahalanobis_sq": None,
        }
    sig = np.sqrt(np.maximum(np.einsum("nii->ni", cov), 0.0))
    inside_axis = np.abs(err) < 3 * np.where(sig > 0, sig, np.inf)
    inside_axis |= (sig == 0) & (np.abs(err) < 1e-12)
    m2 = np.einsum("ni,nij,nj->n", err, np.linalg.pinv(cov, hermitian=True), err)
    return {
        "fraction_inside_3sigma_per_axis": float(np.mean(inside_axis)),
        "fraction_inside_3sigma_per_axis_xyz": [float(x) for x in np.mean(inside_axis, axis=0)],
        "fraction_inside_3sigma_all_axes": float(np.mean(np.all(inside_axis, axis=1))),
        "fraction_inside_3sigma_mahalanobis": float(np.mean(m2 < CHI2_3DOF_9973)),
        "mean_mahalanobis_sq": float(np.mean(m2)),  # 3 when the covariance is right
    }


def frame_of_truth(
    frame: str, true_leds: np.ndarray, data: CampaignData
) -> tuple[np.ndarray, np.ndarray]:
    """(A, b) that express the truth (given in any frame) in the calibration's frame definition
    ``frame`` applied to the true map itself: p = A p_truth + b."""
    if frame == "thesis":
        Rc, o = ceiling_frame(true_leds, data.layout)
        return Rc.T, -Rc.T @ o
    return nominal_fit_frame(true_leds, data.nominal_leds)


def compare_to_truth(result: CalibrationResult, data: CampaignData, truth: dict) -> dict:
    """Errors of the calibrated map (and poses) against truth, in mm and degrees (see module)."""
    out: dict = {}
    if "leds" in truth and len(truth["leds"]) == data.n_leds and np.all(np.isfinite(truth["leds"])):
        A, b = frame_of_truth(result.options.frame, truth["leds"], data)
        truth = dict(truth)
        truth["leds"] = truth["leds"] @ A.T + b
        if "t" in truth:
            truth["t"] = truth["t"] @ A.T + b
            truth["R"] = A @ truth["R"]
    if "leds" in truth and len(truth["leds"]) == data.n_leds:
        true = truth["leds"]
        seen = result.led_seen & np.all(np.isfinite(true), axis=1)
        err = result.leds - true
        nominal_err = np.linalg.norm(data.nominal_leds - true, axis=1)
        e = np.linalg.norm(err[seen], axis=1)
        ceiling = {
            "n_leds": int(seen.sum()),
            "rms_mm": float(1e3 * np.sqrt(np.mean(e**2))),
            "max_mm": float(1e3 * e.max()),
            "nominal_rms_mm": float(1e3 * np.sqrt(np.mean(nominal_err[seen] ** 2))),
            **consistency(err[seen], result.led_cov[seen]),
        }
        members = seen.copy()
        if result.shape_members is not None:
            members = seen & result.shape_members
        R, t = rigid_fit(result.leds[members], true[members])
        aligned = result.leds @ R.T + t - true
        ea = np.linalg.norm(aligned[seen], axis=1)
        shape = {
            "n_leds": int(seen.sum()),
            "rms_mm": float(1e3 * np.sqrt(np.mean(ea**2))),
            "max_mm": float(1e3 * ea.max()),
            "fit_rotation_deg": float(np.degrees(angle_between_rotations(np.eye(3), R))),
            "fit_translation_mm": [float(x) for x in 1e3 * t],
            **consistency(aligned[seen], result.led_cov_shape[seen]),
        }
        unflagged = seen & ~np.isin(np.arange(data.n_leds), list(result.led_flags))
        if unflagged.any():
            shape["unflagged"] = {
                "n_leds": int(unflagged.sum()),
                "rms_mm": float(1e3 * np.sqrt(np.mean(np.sum(aligned[unflagged] ** 2, axis=1)))),
                "max_mm": float(1e3 * np.max(np.linalg.norm(aligned[unflagged], axis=1))),
                **consistency(aligned[unflagged], result.led_cov_shape[unflagged]),
            }
        out["leds_ceiling_frame"] = ceiling
        out["leds_shape"] = shape
        out["_aligned_errors_m"] = aligned  # for plots; dropped from the JSON
    if "pose_ids" in truth:
        pos = {int(p): k for k, p in enumerate(truth["pose_ids"])}
        idx = [pos.get(int(p), -1) for p in data.pose_ids]
        ok = np.array([k >= 0 for k in idx])
        if ok.any():
            k = np.array(idx)[ok]
            dt = np.linalg.norm(result.t[ok] - truth["t"][k], axis=1)
            dr = np.degrees(angle_between_rotations(result.R[ok], truth["R"][k]))
            out["poses"] = {
                "n_poses": int(ok.sum()),
                "translation_rms_mm": float(1e3 * np.sqrt(np.mean(dt**2))),
                "translation_max_mm": float(1e3 * dt.max()),
                "rotation_rms_deg": float(np.sqrt(np.mean(dr**2))),
                "rotation_max_deg": float(dr.max()),
            }
    return out
