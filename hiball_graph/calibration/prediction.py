"""What the map's uncertainty can do to a pose solved on it: the grade's predicted pose error (docs/calibration_report.md: grade).

The calibrated map is uncertain as a whole: its LEDs' errors are correlated (through the poses
that saw them), and the world frame and the bar scale are estimates too. ``map_error_draws``
draws that whole error to first order from the solver's information, exactly:

- the solver's variables (poses, then LEDs given the poses) from N(0, H⁻¹)
  (``LedInformation.sample``); LEDs without a sighting from their prior, one draw per strip
  (a strip's unseen LEDs move together, as ``frame.ScaledErrors`` models them);
- the scale: eta's propagated part follows the drawn poses (its gradient), the rest (the bar's
  play, what the bar's distances show) is drawn independently;
- each drawn map is scaled and expressed in the world frame by the *same rule* as the estimate
  (``solve.express_in_world_frame``: the fit onto the nominal map, or LED 0, first row and
  column), so the frame's own uncertainty is in every draw.

``predict_pose_errors`` then solves, to first order, synthetic validation poses on each drawn
map: poses over the working volume (1 m inside the LED grid's edges, 1.5 m below the LEDs,
tilted up to 30°, any heading; a fixed seed), the LEDs each view sees (``visibility``), each
sighting weighted as ``hiball validate`` does (its reading σ, growing with distance², plus its
LED's shape covariance projected through the view), the pose change δξ = -A⁻¹ Jᵀ W J_L δL for
the drawn LED errors δL, plus a draw of the pose's own noise (its Cramér-Rao bound). The result:
for each draw, the largest position and rotation error over the poses, i.e. what a validation
set of that many poses would show. It is the calibration's own statement, not a measurement:
a map whose covariance is honest meets it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hiball_graph.bar import REQUIREMENT_ORIENTATION_RAD, REQUIREMENT_POSITION_M
from hiball_graph.calibration.frame import pose_translation_functional
from hiball_graph.ceiling import ceiling_frame, nominal_fit_frame
from hiball_graph.geometry import rot_z, so3_exp
from hiball_graph.head import project
from hiball_graph.resection import whitener
from hiball_graph.visibility import visible_sightings_batch

__all__ = ["PosePrediction", "map_error_draws", "predict_pose_errors", "working_volume_poses"]

READING_SIGMA = 1.5e-4  # averaged reading at 1.5 m (docs/system.md: LEPD)
PREDICT_SEED = 20100  # fixed: the same synthetic poses for every calibration
CHUNK = 16  # draws per vectorized block


@dataclass(frozen=True)
class PosePrediction:
    """Per draw (D,): the largest position error (m, W) and rotation error (rad) over the
    synthetic poses; the RMS position error over poses and draws (m); how many poses and
    draws. Quantiles over the draws: ``position_max(q)``, ``rotation_max(q)``."""

    position_max_m: np.ndarray
    rotation_max_rad: np.ndarray
    position_rms_m: float
    rotation_rms_rad: float
    n_poses: int
    n_draws: int

    def position_max(self, q: float) -> float:
        return float(np.quantile(self.position_max_m, q))

    def rotation_max(self, q: float) -> float:
        return float(np.quantile(self.rotation_max_rad, q))

    @property
    def meets_requirement(self) -> bool:
        """95 % of the draws keep every pose within the requirement (thesis table 1.1)."""
        return (
            self.position_max(0.95) <= REQUIREMENT_POSITION_M
            and self.rotation_max(0.95) <= REQUIREMENT_ORIENTATION_RAD
        )

    def to_dict(self) -> dict:
        return {
            "n_poses": self.n_poses,
            "n_draws": self.n_draws,
            "position_max_mm": {
                "median": 1e3 * self.position_max(0.5),
                "p95": 1e3 * self.position_max(0.95),
            },
            "rotation_max_deg": {
                "median": math.degrees(self.rotation_max(0.5)),
                "p95": math.degrees(self.rotation_max(0.95)),
            },
            "position_rms_mm": 1e3 * self.position_rms_m,
            "rotation_rms_deg": math.degrees(self.rotation_rms_rad),
            "meets_requirement": self.meets_requirement,
        }


def working_volume_poses(
    nominal: np.ndarray,
    n: int,
    depth_m: float = 1.5,
    margin_m: float = 1.0,
    seed: int = PREDICT_SEED,
) -> tuple[np.ndarray, np.ndarray]:
    """n head poses (R (n, 3, 3), t (n, 3)) over the working volume of a map (module docstring):
    x, y uniform 1 m inside the nominal LEDs' extent, depth_m ± 0.1 m below their mean height,
    tilt uniform on the 30° cap, any heading. Deterministic (``seed``)."""
    rng = np.random.default_rng(seed)
    lo, hi = nominal[:, :2].min(axis=0) + margin_m, nominal[:, :2].max(axis=0) - margin_m
    hi = np.maximum(hi, lo)
    xy = rng.uniform(lo, hi, (n, 2))
    z = nominal[:, 2].mean() - depth_m + rng.uniform(-0.1, 0.1, n)
    yaw = rng.uniform(0, 2 * np.pi, n)
    tilt = np.arccos(rng.uniform(np.cos(np.radians(30.0)), 1.0, n))
    azim = rng.uniform(0, 2 * np.pi, n)
    axis = np.stack([np.cos(azim), np.sin(azim), np.zeros(n)], axis=1)
    R = so3_exp(axis * tilt[:, None]) @ np.array([rot_z(a) for a in yaw])
    return R, np.column_stack([xy, z])


def map_error_draws(data, options, ba, covs, final, rng: np.random.Generator, k: int) -> np.ndarray:
    """(k, n, 3) draws of the world-frame error of the map ``final`` (module docstring)."""
    info = covs.info
    n = data.n_leds
    xp, el = info.sample(rng, k)
    e = np.zeros((k, n, 3))
    e[:, info.seen] = el
    unseen = np.setdiff1d(np.arange(n), info.seen)
    if len(unseen):  # one draw per strip: its unseen LEDs move together (frame.ScaledErrors)
        lc = np.linalg.cholesky(covs.cov[unseen])
        _, strip = np.unique(data.layout.strip_of(unseen), return_inverse=True)
        z = rng.standard_normal((k, strip.max() + 1, 3))[:, strip]
        e[:, unseen] = np.einsum("uij,kuj->kui", lc, z)
    d_eta = np.zeros(k)
    sc = final.scale
    if sc.applied:
        from hiball_graph.calibration.solve import _bar_metric

        metric = _bar_metric(data, ba.R, ba.t)
        g = pose_translation_functional(info, ba.R, metric.scale_factor_gradient(ba.t))
        d_eta = xp @ g
        if sc.sigma is not None:
            rest = max(sc.sigma**2 - sc.var_parts.get("poses", 0.0), 0.0)
            d_eta = d_eta + math.sqrt(rest) * rng.standard_normal(k)
    eta, c = final.scale_applied, final.scale_centre
    out = np.empty_like(e)
    for i in range(k):
        q = (eta + d_eta[i]) * (ba.leds + e[i] - c) + c
        if options.frame == "nominal":
            Rf, tf = nominal_fit_frame(q, data.nominal_leds)
            out[i] = q @ Rf.T + tf
        else:
            Rc, o = ceiling_frame(q, data.layout)
            out[i] = (q - o) @ Rc
    return out - final.leds


def predict_pose_errors(data, options, ba, covs, final) -> PosePrediction | None:
    """The ``PosePrediction`` of the calibration (module docstring); None when no synthetic
    pose sees enough LEDs."""
    rng = np.random.default_rng(PREDICT_SEED + 1)
    R, t = working_volume_poses(data.nominal_leds, options.predict_poses)
    leds = final.leds
    sights = visible_sightings_batch(data.head, R, t, leds, data.layout)
    pi, lj, vv = sights.pose_index, sights.led_ids, sights.views
    count = np.bincount(pi, minlength=len(t))
    ok_pose = count >= 8
    keep = ok_pose[pi]
    pi, lj, vv = pi[keep], lj[keep], vv[keep]
    if not len(pi):
        return None
    pr = project(data.head, vv, R[pi], t[pi], leds[lj], jacobians=True)
    d = np.linalg.norm(leds[lj] - t[pi], axis=1)
    sig = READING_SIGMA * (d / 1.5) ** 2
    shape = np.where(np.isfinite(final.led_cov_shape), final.led_cov_shape, final.led_cov)
    S = np.einsum("nak,nkl,nbl->nab", pr.J_point, shape[lj], pr.J_point)
    S[:, 0, 0] += sig**2
    S[:, 1, 1] += sig**2
    Wh = whitener(S)
    Jp = np.einsum("nab,nbk->nak", Wh, pr.J_pose)  # (N, 2, 6)
    Jl = np.einsum("nab,nbk->nak", Wh, pr.J_point)  # (N, 2, 3)
    poses = np.flatnonzero(ok_pose)
    local = np.searchsorted(poses, pi)
    P = len(poses)
    A = np.zeros((P, 6, 6))
    np.add.at(A, local, np.einsum("nai,naj->nij", Jp, Jp))
    A_inv = np.linalg.inv(A)
    M = np.einsum("nai,naj->nij", Jp, Jl)  # (N, 6, 3): Jᵀ W J_L
    # the pose's own noise: its Cramér-Rao bound with the reading sigma alone
    J0 = pr.J_pose / sig[:, None, None]
    A0 = np.zeros((P, 6, 6))
    np.add.at(A0, local, np.einsum("nai,naj->nij", J0, J0))
    L0 = np.linalg.cholesky(np.linalg.inv(A0))
    Rp = R[poses]
    k_all = options.predict_draws
    pos_max = np.empty(k_all)
    rot_max = np.empty(k_all)
    ss_pos = ss_rot = 0.0
    starts = np.r_[0, np.flatnonzero(np.diff(local)) + 1]
    for s in range(0, k_all, CHUNK):
        k = min(CHUNK, k_all - s)
        E = map_error_draws(data, options, ba, covs, final, rng, k)  # (k, n, 3)
        rhs = np.einsum("nij,knj->kni", M, E[:, lj])  # (k, N, 6)
        b = np.add.reduceat(rhs, starts, axis=1)  # (k, P, 6)
        xi = -np.einsum("pij,kpj->kpi", A_inv, b)
        xi += np.einsum("pij,kpj->kpi", L0, rng.standard_normal((k, P, 6)))
        dpos = np.einsum("pij,kpj->kpi", Rp, xi[:, :, 3:])  # W
        en = np.linalg.norm(dpos, axis=2)
        an = np.linalg.norm(xi[:, :, :3], axis=2)
        pos_max[s : s + k] = en.max(axis=1)
        rot_max[s : s + k] = an.max(axis=1)
        ss_pos += float(np.sum(en**2))
        ss_rot += float(np.sum(an**2))
    tot = k_all * P
    return PosePrediction(
        pos_max, rot_max, math.sqrt(ss_pos / tot), math.sqrt(ss_rot / tot), P, k_all
    )
