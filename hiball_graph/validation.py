"""Validation of a ceiling map: poses from sightings, the bar metric, pose errors (docs/system.md: validation).

Thesis §4.2.4 and §4.3.1. With a calibrated (or any given) map, every static pose is solved from
its own sightings (``solve_poses``: measured (u, v) through the head's correction tables, then
``resection.resect``: ceiling-sensor homography for the initial guess, then non-linear
refinement on the map). Two measures of quality follow:

- the *bar metric* (``bar.bar_metric``, §4.2.4) of a bar dataset's solved poses
  (``bar_metric_of_dataset``);
- *pose errors against truth* (``pose_errors``, §4.3.1): position error t_est − t_true in W
  (m) and rotation error log(R_true^T R_est) in H (rad; the body-frame tangent of GTSAM's Pose3,
  T_est = T_true Exp([ω, ·])). ``align_poses`` gives the rigid motion of W that best maps the
  estimated head positions onto the true ones, to separate a gauge (frame) difference between
  a calibrated map and the truth from the errors proper.

The requirement of thesis table 1.1 is max ≤ 0.5 mm in position and ≤ 0.1° in orientation.
SI units (m, rad) in the data types; ``format_*`` helpers print mm and degrees.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from hiball_graph import head as head_mod
from hiball_graph.bar import (
    REQUIREMENT_ORIENTATION_RAD,
    REQUIREMENT_POSITION_M,
    BarMetric,
    bar_lengths_from_table,
    bar_metric,
    stats,
    verdict,
)
from hiball_graph.compare import align_maps
from hiball_graph.geometry import so3_log
from hiball_graph.resection import resect

MIN_LED_POSES = 3  # default of hiball validate: LEDs seen from fewer campaign poses left out

__all__ = [
    "MIN_LED_POSES",
    "REQUIREMENT_ORIENTATION_RAD",
    "REQUIREMENT_POSITION_M",
    "PoseErrors",
    "Sightings",
    "SolvedPoses",
    "align_poses",
    "apply_alignment",
    "bar_metric_of_dataset",
    "dataset_bar_metric",
    "format_pose_errors",
    "pose_errors",
    "sightings_from_dataset",
    "solve_poses",
]


# -- poses from sightings ------------------------------------------------------------------------
@dataclass(frozen=True)
class Sightings:
    """Averaged sightings of static poses: pose id, LED id, view (N,), *measured* (u, v) and their
    σ (N, 2), normalized sensor units (the columns of a dataset's ``sightings`` table)."""

    pose_id: np.ndarray
    led_id: np.ndarray
    view: np.ndarray
    uv: np.ndarray
    sigma: np.ndarray

    def __post_init__(self) -> None:
        n = len(np.asarray(self.pose_id))
        for name, shape, dtype in (
            ("pose_id", (n,), np.int64),
            ("led_id", (n,), np.int64),
            ("view", (n,), np.int64),
            ("uv", (n, 2), float),
            ("sigma", (n, 2), float),
        ):
            arr = np.asarray(getattr(self, name), dtype=dtype)
            if arr.shape != shape:
                raise ValueError(f"Sightings.{name}: expected shape {shape}, got {arr.shape}")
            object.__setattr__(self, name, arr)


def sightings_from_dataset(dataset) -> Sightings:
    """The ``sightings`` table of a loaded campaign or validation ``dataset.Dataset``."""
    s = dataset.table("sightings")
    return Sightings(
        s["pose_id"],
        s["led_id"],
        s["view"],
        np.column_stack([s["u"], s["v"]]),
        np.column_stack([s["sigma_u"], s["sigma_v"]]),
    )


@dataclass(frozen=True)
class SolvedPoses:
    """world_from_head of each pose solved on a map.

    pose_ids (P,); R (P, 3, 3), t (P, 3) in W (m), NaN where the resection failed; converged (P,);
    n_sightings (P,) sightings of the pose on the map, n_used (P,) kept by the refinement;
    rms (P,) RMS of the normalized residuals (≈ 1 when map, head and σ are right);
    sigmas (P, 6) 1-σ of [ω (rad), v (m)] from the covariance; messages (P,) why a pose failed.
    n_unmapped: sightings dropped because their LED is not in the map; n_left_out: sightings of
    LEDs seen from too few campaign poses (``solve_poses``'s ``min_led_poses``).
    """

    pose_ids: np.ndarray
    R: np.ndarray
    t: np.ndarray
    converged: np.ndarray
    n_sightings: np.ndarray
    n_used: np.ndarray
    rms: np.ndarray
    sigmas: np.ndarray
    messages: tuple[str, ...]
    n_unmapped: int = 0
    n_left_out: int = 0  # sightings of LEDs seen from too few campaign poses, left out

    @property
    def failed(self) -> list[tuple[int, str]]:
        """(pose id, reason) of every pose without a usable pose."""
        return [
            (int(p), m) for p, m, ok in zip(self.pose_ids, self.messages, self.converged) if not ok
        ]


def _lookup(map_ids: np.ndarray, map_xyz: np.ndarray, led_id: np.ndarray):
    """(rows (N, k) of ``map_xyz`` (M, k) with NaN rows for LEDs absent from the map, found
    mask (N,))."""
    order = np.argsort(map_ids)
    sorted_ids = map_ids[order]
    pos = np.clip(np.searchsorted(sorted_ids, led_id), 0, len(sorted_ids) - 1)
    found = sorted_ids[pos] == led_id
    xyz = np.full((len(led_id), np.shape(map_xyz)[1]), np.nan)
    xyz[found] = map_xyz[order[pos[found]]]
    return xyz, found


def _view_distances(model, views, leds_W, R, t) -> np.ndarray:
    """Distance (m) from each view's lens centre to its LED, for the correction tables."""
    p_H = (leds_W - t) @ R
    return np.linalg.norm(p_H - model.view_centres[views], axis=1)


def _apparent(model, views, leds_W, k, R, t) -> np.ndarray:
    """Apparent points (N, 3) of LEDs with coefficients k (N,) seen from pose (R, t)."""
    from hiball_graph.emission import apparent_points

    lens = model.view_centres[views] @ R.T + t
    return apparent_points(leds_W, k, lens).a


def solve_poses(
    model: head_mod.HeadModel,
    sightings: Sightings,
    map_ids: np.ndarray,
    map_xyz: np.ndarray,
    pose_ids: Iterable[int] | None = None,
    huber_k: float | None = None,
    reject_k: float | None = None,
    map_sigma: np.ndarray | None = None,
    map_cov: np.ndarray | None = None,
    led_n_poses: np.ndarray | None = None,
    min_led_poses: int = 0,
    map_k: np.ndarray | None = None,
) -> SolvedPoses:
    """Solve every pose from its own sightings on the map (map_ids (M,), map_xyz (M, 3) m, in W).

    ``map_cov`` (M, 3, 3) or ``map_sigma`` (M, 3), optional: each LED's uncertainty (m², m).
    Each sighting's covariance is then widened by its LED's projected through the view at a
    first solution, S = diag(σ²) + J_L Σ_L J_Lᵀ (full 2 x 2; Σ_L = diag(σ_L²) from
    ``map_sigma``), and the pose solved again, so that weakly surveyed LEDs weigh little. Use
    the map's *shape* uncertainty (``ceiling_covariance.csv``'s shape columns, or
    ``ceiling_shape_sigma.csv``), not the world-frame one: the frame's own uncertainty moves
    every LED together and is not independent per sighting. ``led_n_poses`` (M,) with
    ``min_led_poses`` K > 0: sightings of LEDs that fewer than K campaign poses saw are left
    out (a pose keeps them when fewer than 8 sightings would remain).

    ``map_k`` (M,), optional: the LEDs' non-point coefficients (m, ``hiball_graph.emission``).
    Each sighting then sees its LED's apparent point from the lens centre at a first solution,
    and the pose is solved again, twice (a fixed point: the apparent point moves by ~k / range
    per radian of the pose, so its dependence on the pose is left out of the Jacobian).

    Measured (u, v) go through ``model.ideal_from_measured`` first; with correction tables at
    several distances, a first solution uses the tables at the middle of their distances, then
    the distance of each LED comes from the solution and the pose is solved again (twice). ``pose_ids`` (default: every pose with sightings) fixes the order of the
    result; poses without sightings fail with a message. ``huber_k``/``reject_k`` are passed to
    ``resection.resect`` (in σ). A failed resection is reported, never raised.
    """
    if isinstance(sightings, Mapping) or hasattr(sightings, "table"):
        sightings = sightings_from_dataset(sightings)
    map_ids = np.asarray(map_ids, dtype=np.int64)
    map_xyz = np.asarray(map_xyz, dtype=float)
    if map_xyz.shape != (len(map_ids), 3):
        raise ValueError(f"map: ids {map_ids.shape} and xyz {map_xyz.shape} do not match")
    leds_all, found = _lookup(map_ids, map_xyz, sightings.led_id)
    led_cov_all = None
    if map_sigma is not None and map_cov is None:
        map_sigma = np.asarray(map_sigma, dtype=float)
        if map_sigma.shape != map_xyz.shape or not np.all(np.isfinite(map_sigma)):
            raise ValueError(f"map sigma: expected finite {map_xyz.shape}, got {map_sigma.shape}")
        map_cov = np.einsum("ni,ij->nij", map_sigma**2, np.eye(3))
    if map_cov is not None:
        map_cov = np.asarray(map_cov, dtype=float)
        if map_cov.shape != (len(map_ids), 3, 3) or not np.all(np.isfinite(map_cov)):
            raise ValueError(
                f"map covariance: expected finite ({len(map_ids)}, 3, 3), got {map_cov.shape}"
            )
        led_cov_all = _lookup(map_ids, map_cov.reshape(-1, 9), sightings.led_id)[0].reshape(
            -1, 3, 3
        )
    few = np.zeros(len(sightings.led_id), dtype=bool)
    if led_n_poses is not None and min_led_poses > 0:
        n_poses = np.asarray(led_n_poses, dtype=float)
        if n_poses.shape != (len(map_ids),):
            raise ValueError(f"LED pose counts: expected ({len(map_ids)},), got {n_poses.shape}")
        counts = _lookup(map_ids, n_poses[:, None], sightings.led_id)[0][:, 0]
        few = found & (counts < min_led_poses)
    k_all = None
    if map_k is not None:
        map_k = np.asarray(map_k, dtype=float)
        if map_k.shape != map_ids.shape or not np.all(np.isfinite(map_k)):
            raise ValueError(f"map k: expected finite {map_ids.shape}, got {map_k.shape}")
        k_all = _lookup(map_ids, np.column_stack([map_k] * 3), sightings.led_id)[0][:, 0]
    ids = (
        np.unique(sightings.pose_id)
        if pose_ids is None
        else np.asarray(list(pose_ids), dtype=np.int64)
    )
    table_distances = sorted({tb.distance_m for tb in model.tables})
    multi_distance = len(table_distances) > 1
    # first pass (no pose yet): the tables at the middle of their calibrated distances
    mid_distance = float(np.median(table_distances)) if multi_distance else None
    P = len(ids)
    R = np.full((P, 3, 3), np.nan)
    t = np.full((P, 3), np.nan)
    converged = np.zeros(P, dtype=bool)
    n_sight = np.zeros(P, dtype=np.int64)
    n_used = np.zeros(P, dtype=np.int64)
    rms = np.full(P, np.nan)
    sigmas = np.full((P, 6), np.nan)
    messages: list[str] = []
    keep = np.flatnonzero(found)
    order = keep[np.argsort(sightings.pose_id[keep], kind="stable")]
    sorted_pose = sightings.pose_id[order]
    n_left_out = 0
    for i, pid in enumerate(ids):
        lo, hi = np.searchsorted(sorted_pose, [pid, pid + 1])
        idx = order[lo:hi]
        if few[idx].any() and np.count_nonzero(~few[idx]) >= 8:
            n_left_out += int(np.count_nonzero(few[idx]))
            idx = idx[~few[idx]]
        n_sight[i] = len(idx)
        if len(idx) == 0:
            messages.append("no sightings of LEDs in the map")
            continue
        views = sightings.view[idx]
        leds = leds_all[idx]
        sig = sightings.sigma[idx]
        uv = model.ideal_from_measured(views, sightings.uv[idx], mid_distance)
        res = resect(model, views, uv, sig, leds, huber_k=huber_k, reject_k=reject_k)
        physical = leds
        # the tables at each LED's distance; on a non-point map the apparent points
        for _ in range(2 if multi_distance or k_all is not None else 0):
            if not res.converged:
                break
            if k_all is not None:
                leds = _apparent(model, views, physical, k_all[idx], res.R, res.t)
            if multi_distance:
                dist = _view_distances(model, views, leds, res.R, res.t)
                uv = model.ideal_from_measured(views, sightings.uv[idx], dist)
            res = resect(model, views, uv, sig, leds, (res.R, res.t), huber_k, reject_k)
        if res.converged and led_cov_all is not None:
            J = head_mod.project(model, views, res.R, res.t, leds, jacobians=True).J_point
            S = np.einsum("nak,nkl,nbl->nab", J, led_cov_all[idx], J)
            S[:, 0, 0] += sig[:, 0] ** 2
            S[:, 1, 1] += sig[:, 1] ** 2
            res = resect(model, views, uv, S, leds, (res.R, res.t), huber_k, reject_k)
        messages.append(res.message if not res.converged else "")
        if res.converged:
            R[i], t[i] = res.R, res.t
            converged[i] = True
            n_used[i] = res.n_used
            rms[i] = res.rms
            sigmas[i] = res.sigmas
    return SolvedPoses(
        ids,
        R,
        t,
        converged,
        n_sight,
        n_used,
        rms,
        sigmas,
        tuple(messages),
        int(np.count_nonzero(~found)),
        n_left_out,
    )


def dataset_bar_metric(dataset, solved: SolvedPoses) -> BarMetric:
    """The bar metric (``bar.bar_metric``) of a bar dataset's poses solved in the order of its
    ``poses`` table (their labels, its ``bar`` table of known lengths; failed poses left out)."""
    poses = dataset.table("poses")
    return bar_metric(
        solved.R,
        solved.t,
        poses["bar_position"],
        poses["station"],
        poses["orientation_deg"],
        bar_lengths_from_table(dataset.table("bar")),
        valid=solved.converged,
        pose_ids=poses["pose_id"],
    )


def bar_metric_of_dataset(
    model: head_mod.HeadModel,
    dataset,
    map_ids: np.ndarray,
    map_xyz: np.ndarray,
    map_sigma: np.ndarray | None = None,
    reject_k: float | None = None,
    map_cov: np.ndarray | None = None,
    led_n_poses: np.ndarray | None = None,
    min_led_poses: int = 0,
) -> tuple[BarMetric, SolvedPoses]:
    """Solve every pose of a bar ``dataset`` (campaign or validation with a ``bar`` table) on the
    map and return its bar metric with the solved poses (see ``solve_poses``, ``bar_metric``)."""
    if not dataset.has_table("bar"):
        raise ValueError(f"{dataset.path}: no 'bar' table of known station lengths")
    solved = solve_poses(
        model,
        sightings_from_dataset(dataset),
        map_ids,
        map_xyz,
        dataset.table("poses")["pose_id"],
        reject_k=reject_k,
        map_sigma=map_sigma,
        map_cov=map_cov,
        led_n_poses=led_n_poses,
        min_led_poses=min_led_poses,
    )
    return dataset_bar_metric(dataset, solved), solved


# -- pose errors against truth --------------------------------------------------------------------
@dataclass(frozen=True)
class PoseErrors:
    """Errors of estimated poses against the truth.

    position_m (P, 3): t_est − t_true in W, m. rotation_rad (P, 3): log(R_true^T R_est), the
    body-frame (H) rotation error, rad. pose_ids (P,).
    """

    pose_ids: np.ndarray
    position_m: np.ndarray
    rotation_rad: np.ndarray

    @property
    def position_norm_m(self) -> np.ndarray:
        return np.linalg.norm(self.position_m, axis=1)

    @property
    def angle_rad(self) -> np.ndarray:
        return np.linalg.norm(self.rotation_rad, axis=1)

    @property
    def position(self) -> dict[str, float]:
        """max, rms, median, p95 of |position error|, m."""
        return stats(self.position_norm_m)

    @property
    def orientation(self) -> dict[str, float]:
        """max, rms, median, p95 of the rotation error angle, rad."""
        return stats(self.angle_rad)

    @property
    def position_rms_axes_m(self) -> np.ndarray:
        if len(self.pose_ids) == 0:
            return np.full(3, np.nan)
        return np.sqrt(np.mean(self.position_m**2, axis=0))

    @property
    def rotation_rms_axes_rad(self) -> np.ndarray:
        if len(self.pose_ids) == 0:
            return np.full(3, np.nan)
        return np.sqrt(np.mean(self.rotation_rad**2, axis=0))

    def summary_dict(self) -> dict:
        return {
            "n_poses": len(self.pose_ids),
            "position_error_m": self.position,
            "position_rms_axes_m": self.position_rms_axes_m.tolist(),
            "orientation_error_rad": self.orientation,
            "orientation_rms_axes_rad": self.rotation_rms_axes_rad.tolist(),
        }


def pose_errors(
    R_est: np.ndarray,
    t_est: np.ndarray,
    R_true: np.ndarray,
    t_true: np.ndarray,
    pose_ids: np.ndarray | None = None,
) -> PoseErrors:
    """Position (W, m) and body-frame rotation (rad) errors of R_est, t_est against the truth.

    Arrays (P, 3, 3) and (P, 3); rows with non-finite estimates raise ValueError (filter failed
    poses first).
    """
    R_est = np.asarray(R_est, dtype=float).reshape(-1, 3, 3)
    t_est = np.asarray(t_est, dtype=float).reshape(-1, 3)
    R_true = np.asarray(R_true, dtype=float).reshape(-1, 3, 3)
    t_true = np.asarray(t_true, dtype=float).reshape(-1, 3)
    P = len(t_est)
    if not (R_est.shape == R_true.shape == (P, 3, 3) and t_true.shape == (P, 3)):
        raise ValueError("pose_errors: estimated and true poses differ in number")
    if not (np.all(np.isfinite(R_est)) and np.all(np.isfinite(t_est))):
        raise ValueError("pose_errors: non-finite estimated poses (drop the failed ones)")
    ids = np.arange(P) if pose_ids is None else np.asarray(pose_ids, dtype=np.int64)
    rot = so3_log(np.swapaxes(R_true, 1, 2) @ R_est) if P else np.zeros((0, 3))
    return PoseErrors(ids, t_est - t_true, rot.reshape(-1, 3))


def align_poses(
    t_est: np.ndarray, t_true: np.ndarray, with_scale: bool = False
) -> tuple[np.ndarray, np.ndarray, float]:
    """(R, t, s) of the frame change that best maps the estimated head positions onto the true
    ones (Umeyama, ``compare.align_maps``); apply it with ``apply_alignment``."""
    return align_maps(t_est, t_true, with_scale=with_scale)


def apply_alignment(
    R: np.ndarray, t: np.ndarray, alignment: tuple[np.ndarray, np.ndarray, float]
) -> tuple[np.ndarray, np.ndarray]:
    """Poses (R (P, 3, 3), t (P, 3)) expressed in the aligned frame: R' = A R, t' = s A t + b."""
    A, b, s = alignment
    return A @ R, s * np.asarray(t) @ A.T + b


# -- text --------------------------------------------------------------------------------------
def format_pose_errors(e: PoseErrors, label: str = "pose errors vs truth") -> list[str]:
    """Human summary lines (mm, degrees) of pose errors, with the requirement of table 1.1."""
    if len(e.pose_ids) == 0:
        return [f"{label}: no pose"]
    p, o = e.position, e.orientation
    ok = p["max"] <= REQUIREMENT_POSITION_M and o["max"] <= REQUIREMENT_ORIENTATION_RAD
    pa = e.position_rms_axes_m * 1e3
    return [
        f"{label} ({len(e.pose_ids)} poses):",
        f"  position: max {p['max'] * 1e3:.4f} mm, RMS {p['rms'] * 1e3:.4f} mm, 95% "
        f"{p['p95'] * 1e3:.4f} mm (RMS x/y/z {pa[0]:.4f} / {pa[1]:.4f} / {pa[2]:.4f} mm)",
        f"  orientation: max {math.degrees(o['max']):.5f} deg, RMS {math.degrees(o['rms']):.5f} "
        f"deg, 95% {math.degrees(o['p95']):.5f} deg",
        f"  requirement (thesis table 1.1, max <= 0.5 mm and <= 0.1 deg): {verdict(ok)}",
    ]
