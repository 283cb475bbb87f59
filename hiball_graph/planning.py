"""Calibration-campaign planner: choose bar positions from the predicted LED uncertainty.

The thesis (§4.2.2, §5.1, docs/system.md: calibration) grows its set of bar positions until every LED's depth
uncertainty δz = z²/(f·B)·δd (eq. 5.1), minimized over the pairs of poses that saw it, is below
0.05 mm. Here the same idea uses the tools we have: for a candidate design (a set of bar
placements, 4 stations x 4 orientations each, docs/system.md: calibration) the LEDs each of its poses sees are
predicted on the *nominal* map with the *nominal* head poses (``visibility``), and each LED's 3x3
covariance is predicted from the information matrix of the bundle adjustment restricted to that
LED with the poses fixed:

    I_j = I_prior + Σ_sightings J_pointᵀ Σ_eff⁻¹ J_point,   Σ_j = I_j⁻¹,

with J_point the 2x3 Jacobian of (u, v) with respect to the LED (``head.project``), and
Σ = σ² I₂, σ = ``lepd.reading_sigma(distance, intensity) / sqrt(n_readings)`` (docs/system.md: LEPD). The
poses of a free-pose calibration are not known, so, optionally (default on), each sighting's
noise is inflated by its pose's own uncertainty: Σ_eff = Σ + J_pose C_pose J_poseᵀ, with C_pose
the covariance of a resection of that pose from all its sightings on a known map
((Σ J_poseᵀ Σ⁻¹ J_pose)⁻¹). That is cheap (one 6x6 per pose) and makes the planner prefer poses
that are themselves well determined (not those at the very edge that see a handful of LEDs).

Design cost (lower is better; adding a placement never increases it, since information only
adds): Σ_j w_j [1(σ_j > σ_thr) + α·log(max(σ_j, σ_thr)/σ_thr) + β·1(σ_j > k·σ_thr)], σ_j the
LED's largest per-axis 1-sigma (β makes an LED left far above the threshold, which would corrupt
every later pose that sights it, much dearer than a small excess on many), w_j = ``frame_weight`` for LED 0 and ``axis_weight`` for the LEDs of row 0 and column 0
(they define the ceiling frame, docs/system.md: frames), else 1. Greedy selection adds, one at a time, the
candidate placement that lowers the cost most; then exchange passes try to replace each chosen
placement by the best other candidate, keeping a swap only when it lowers the cost. Candidates: a grid of bar centres over the
ceiling x yaw ∈ {0, 45, 90, 135 deg}, every station inside the LED grid's extent (shrunk by a
margin), every pose seeing enough LEDs for its initial resection.

Frames: W the ceiling frame (z up, the head below at z = -depth, docs/system.md: frames); a placement is the
bar centre (x, y) in W, the yaw of the bar's x axis and the head height z (m, rad). The bar
frame and its station order follow ``simulate/bar.py`` (perfect bar: no defects, no play).
Units: m, rad; σ in m. This module never reads a truth dataset and never imports ``simulate``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from hiball_graph import lepd
from hiball_graph.ceiling import INSTALL_TOLERANCE_M, CeilingLayout, nominal_map
from hiball_graph.head import HeadModel, project
from hiball_graph.visibility import build_index, visible_sightings_batch

__all__ = [
    "CandidateSet",
    "Plan",
    "PlanOptions",
    "build_candidates",
    "candidate_grid",
    "covariance_from_information",
    "design_cost",
    "frame_weights",
    "led_cost_terms",
    "nominal_bar_poses",
    "plan_campaign",
    "predict_design",
    "read_plan_csv",
    "sighting_information",
    "write_plan_csv",
]

N_STATIONS = 4
ORIENTATIONS_RAD = tuple(math.radians(a) for a in (0, 90, 180, 270))
# Nominal LED prior of the bundle adjustment (factors.priors: 12.7 mm taken as 3 sigma).
PRIOR_SIGMA_M = INSTALL_TOLERANCE_M / 3.0
# Poses per chunk when computing sighting information (bounds memory).
_CHUNK_POSES = 4096


@dataclass(frozen=True)
class PlanOptions:
    """Settings of the planner (defaults: docs/system.md: calibration, defaults; threshold: thesis §5.1, 0.05 mm)."""

    n_positions: int = 22
    head_depth_m: float = 1.35  # head below the ceiling (docs/system.md: defaults)
    bar_spacing_m: float = 0.250
    grid_step_m: float = 0.25  # spacing of candidate bar centres
    yaws_deg: tuple[float, ...] = (0.0, 45.0, 90.0, 135.0)
    margin_m: float = 0.15  # every station at least this far inside the LED grid's extent
    sigma_threshold_m: float = 0.05e-3
    log_weight: float = 0.5  # α: weight of the log term (rewards progress above the threshold)
    cap_weight: float = 0.0  # β: extra cost of an LED far above the threshold (σ > k·thr)
    cap_factor: float = 4.0  # k
    frame_weight: float = 20.0  # LED 0 (the ceiling frame's origin)
    axis_weight: float = 3.0  # row 0 and column 0 (the frame's axes)
    pose_uncertainty: bool = True  # inflate each sighting by its pose's resection covariance
    n_readings: int = 100
    intensity: float = 1.0
    prior_sigma_m: float = PRIOR_SIGMA_M
    min_leds_per_pose: int = 15  # distinct LEDs each pose must see (initial resection)
    exchange_passes: int = 0  # after the greedy additions: passes of single swaps (0: none)

    def __post_init__(self) -> None:
        if self.n_positions < 0:
            raise ValueError("PlanOptions.n_positions must be >= 0")
        for name in (
            "head_depth_m",
            "bar_spacing_m",
            "grid_step_m",
            "sigma_threshold_m",
            "prior_sigma_m",
            "intensity",
        ):
            if not getattr(self, name) > 0:
                raise ValueError(f"PlanOptions.{name} must be > 0")
        if self.n_readings < 1 or self.min_leds_per_pose < 0 or self.margin_m < 0:
            raise ValueError("PlanOptions: n_readings >= 1, min_leds_per_pose >= 0, margin >= 0")
        if not self.yaws_deg:
            raise ValueError("PlanOptions.yaws_deg must not be empty")


@dataclass(frozen=True)
class CandidateSet:
    """Candidate placements and the information each adds to each LED it sees.

    placements (C, 4): x, y, yaw_rad, z. Sparse information: entry k adds the symmetric 3x3
    matrix ``info[k]`` (m⁻²) to LED ``led[k]`` when candidate ``candidate[k]`` is selected.
    """

    placements: np.ndarray  # (C, 4)
    candidate: np.ndarray  # (E,) int
    led: np.ndarray  # (E,) int
    info: np.ndarray  # (E, 3, 3)
    leds_per_pose_min: np.ndarray  # (C,) fewest distinct LEDs seen by one of its 16 poses

    def __len__(self) -> int:
        return len(self.placements)


@dataclass(frozen=True)
class Plan:
    """A planned design: placements in selection order and the predicted LED uncertainty."""

    options: PlanOptions
    placements: np.ndarray  # (N, 4) x, y, yaw_rad, z
    n_initial: int  # the first n_initial placements were given (the start design)
    cost_history: np.ndarray  # cost before the first addition, after each addition, each swap
    above_history: np.ndarray  # same length: LEDs with σ above the threshold
    n_swaps: int  # accepted exchanges
    led_cov: np.ndarray  # (n, 3, 3) predicted covariance, m²
    runtime_s: float
    n_candidates: int

    @property
    def led_sigma(self) -> np.ndarray:
        """(n, 3) predicted 1-sigma per axis, m."""
        return np.sqrt(np.maximum(np.einsum("nii->ni", self.led_cov), 0.0))

    @property
    def led_sigma_max(self) -> np.ndarray:
        """(n,) largest per-axis predicted 1-sigma, m."""
        return self.led_sigma.max(axis=1)

    @property
    def n_above(self) -> int:
        return int(np.count_nonzero(self.led_sigma_max > self.options.sigma_threshold_m))


def _rot_z(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    R = np.zeros((*np.shape(a), 3, 3))
    R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1], R[..., 2, 2] = c, -s, s, c, 1.0
    return R


def nominal_bar_poses(
    placements: np.ndarray, spacing_m: float = 0.250
) -> tuple[np.ndarray, np.ndarray]:
    """Nominal world_from_head poses of the 16 mountings of each placement (C, 4) (x, y, yaw,
    z): R (C, 16, 3, 3), t (C, 16, 3), in the order of ``simulate.bar.bar_head_poses``
    (orientation 0 at stations 1-4, then 90, 180, 270), for a perfect bar."""
    p = np.atleast_2d(np.asarray(placements, dtype=float))
    station_x = (np.arange(N_STATIONS) - (N_STATIONS - 1) / 2.0) * spacing_m
    orient = np.repeat(np.array(ORIENTATIONS_RAD), N_STATIONS)  # (16,)
    sx = np.tile(station_x, len(ORIENTATIONS_RAD))  # (16,)
    yaw = p[:, 2:3]
    R = _rot_z(yaw + orient[None, :])  # (C, 16, 3, 3)
    t = np.empty((len(p), len(orient), 3))
    t[..., 0] = p[:, 0:1] + np.cos(yaw) * sx
    t[..., 1] = p[:, 1:2] + np.sin(yaw) * sx
    t[..., 2] = p[:, 3:4]
    return R, t


def candidate_grid(layout: CeilingLayout, options: PlanOptions) -> np.ndarray:
    """Candidate placements (C, 4): bar centres on a grid over the ceiling x the yaws, keeping
    those whose stations all lie ``margin_m`` inside the LED grid's extent."""
    ex, ey = layout.extent_m()
    step = options.grid_step_m
    xs = np.arange(0.0, ex + 1e-9, step)
    ys = np.arange(0.0, ey + 1e-9, step)
    xs = xs + (ex - xs[-1]) / 2.0  # centre the grid on the ceiling
    ys = ys + (ey - ys[-1]) / 2.0
    X, Y, A = np.meshgrid(xs, ys, np.radians(np.asarray(options.yaws_deg, dtype=float)))
    cand = np.stack(
        [X.ravel(), Y.ravel(), A.ravel(), np.full(X.size, -options.head_depth_m)], axis=1
    )
    _, t = nominal_bar_poses(cand, options.bar_spacing_m)
    m = options.margin_m
    inside = np.all(
        (t[..., 0] >= m - 1e-9)
        & (t[..., 0] <= ex - m + 1e-9)
        & (t[..., 1] >= m - 1e-9)
        & (t[..., 1] <= ey - m + 1e-9),
        axis=1,
    )
    return cand[inside]


def _sym6(M: np.ndarray) -> np.ndarray:
    """(..., 3, 3) symmetric -> (..., 6): xx, xy, xz, yy, yz, zz."""
    return np.stack(
        [M[..., 0, 0], M[..., 0, 1], M[..., 0, 2], M[..., 1, 1], M[..., 1, 2], M[..., 2, 2]],
        axis=-1,
    )


def _full33(v: np.ndarray) -> np.ndarray:
    """(..., 6) -> (..., 3, 3) symmetric."""
    M = np.empty((*v.shape[:-1], 3, 3))
    M[..., 0, 0], M[..., 1, 1], M[..., 2, 2] = v[..., 0], v[..., 3], v[..., 5]
    M[..., 0, 1] = M[..., 1, 0] = v[..., 1]
    M[..., 0, 2] = M[..., 2, 0] = v[..., 2]
    M[..., 1, 2] = M[..., 2, 1] = v[..., 4]
    return M


def sighting_information(
    model: HeadModel,
    layout: CeilingLayout,
    R_wh: np.ndarray,
    t_wh: np.ndarray,
    leds_W: np.ndarray | None = None,
    options: PlanOptions | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Predicted sightings of poses R (P, 3, 3), t (P, 3) on a map (default: the nominal map).

    Returns (pose_index (N,), led_ids (N,), info (N, 3, 3)): each sighting's information on its
    LED's position with the pose fixed, J_pointᵀ Σ_eff⁻¹ J_point (m⁻²), Σ_eff as in the module
    docstring (with the pose's resection covariance if ``options.pose_uncertainty``).
    """
    opts = options or PlanOptions()
    leds = nominal_map(layout) if leds_W is None else np.asarray(leds_W, dtype=float)
    index = build_index(leds, layout)
    R_wh = np.asarray(R_wh, dtype=float).reshape(-1, 3, 3)
    t_wh = np.asarray(t_wh, dtype=float).reshape(-1, 3)
    poses, ids, infos = [], [], []
    for start in range(0, len(R_wh), _CHUNK_POSES):
        R, t = R_wh[start : start + _CHUNK_POSES], t_wh[start : start + _CHUNK_POSES]
        seen = visible_sightings_batch(model, R, t, leds, layout, index=index)
        i = seen.pose_index
        proj = project(model, seen.views, R[i], t[i], leds[seen.led_ids], jacobians=True)
        lens_W = np.einsum("nij,nj->ni", R[i], model.view_centres[seen.views]) + t[i]
        dist = np.linalg.norm(leds[seen.led_ids] - lens_W, axis=1)
        sigma = lepd.reading_sigma(dist, opts.intensity) / math.sqrt(opts.n_readings)
        w = 1.0 / sigma**2
        Jl, Jp = proj.J_point, proj.J_pose
        if opts.pose_uncertainty:
            A = (w[:, None, None] * np.swapaxes(Jp, 1, 2)) @ Jp
            pose_info = np.stack(
                [np.bincount(i, weights=A[:, c // 6, c % 6], minlength=len(R)) for c in range(36)],
                axis=1,
            )
            pose_info = pose_info.reshape(-1, 6, 6) + 1e-6 * np.eye(6)  # tiny ridge: no NaN
            C_pose = np.linalg.inv(pose_info)
            S = (Jp @ C_pose[i]) @ np.swapaxes(Jp, 1, 2)
            S[:, 0, 0] += sigma**2
            S[:, 1, 1] += sigma**2
            det = S[:, 0, 0] * S[:, 1, 1] - S[:, 0, 1] * S[:, 1, 0]
            W = np.empty_like(S)
            W[:, 0, 0], W[:, 1, 1] = S[:, 1, 1] / det, S[:, 0, 0] / det
            W[:, 0, 1], W[:, 1, 0] = -S[:, 0, 1] / det, -S[:, 1, 0] / det
            info = (np.swapaxes(Jl, 1, 2) @ W) @ Jl
        else:
            info = (w[:, None, None] * np.swapaxes(Jl, 1, 2)) @ Jl
        poses.append(i + start)
        ids.append(seen.led_ids)
        infos.append(info)
    if not poses:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3, 3))
    return np.concatenate(poses), np.concatenate(ids), np.concatenate(infos)


def build_candidates(
    model: HeadModel,
    layout: CeilingLayout,
    placements: np.ndarray,
    options: PlanOptions | None = None,
) -> CandidateSet:
    """The sparse information of each candidate placement (C, 4) on the nominal map."""
    opts = options or PlanOptions()
    placements = np.atleast_2d(np.asarray(placements, dtype=float)).reshape(-1, 4)
    C = len(placements)
    R, t = nominal_bar_poses(placements, opts.bar_spacing_m)
    n_pose = R.shape[1]
    R, t = R.reshape(-1, 3, 3), t.reshape(-1, 3)
    # neighbouring placements share stations: predict each distinct pose once (µm, µrad keys)
    key = np.round(np.column_stack([t, R[:, 0, 0], R[:, 1, 0]]) * 1e6).astype(np.int64)
    _, first, pose_of = np.unique(key, axis=0, return_index=True, return_inverse=True)
    pose_of = pose_of.ravel()
    u_pose, u_led, u_info = sighting_information(model, layout, R[first], t[first], options=opts)
    n = layout.n_leds
    # per distinct pose: its sightings, aggregated per LED (CSR by pose)
    ukey, inv = np.unique(u_pose * n + u_led, return_inverse=True)
    v6 = _sym6(u_info)
    pl_info = np.stack(
        [np.bincount(inv, weights=v6[:, c], minlength=len(ukey)) for c in range(6)], 1
    )
    pl_pose, pl_led = ukey // n, ukey % n
    counts = np.bincount(pl_pose, minlength=len(first))
    offsets = np.cumsum(counts) - counts
    per_pose = counts[pose_of].reshape(C, n_pose)  # distinct LEDs seen by each mounting
    # expand to every (candidate, mounting), then aggregate per (candidate, LED)
    rep = counts[pose_of]
    src = np.repeat(offsets[pose_of] - np.cumsum(rep) + rep, rep) + np.arange(int(rep.sum()))
    cand = np.repeat(np.arange(C * n_pose) // n_pose, rep)
    key = cand * n + pl_led[src]
    ukey, inv = np.unique(key, return_inverse=True)
    agg = np.stack(
        [np.bincount(inv, weights=pl_info[src, c], minlength=len(ukey)) for c in range(6)], 1
    )
    return CandidateSet(
        placements,
        (ukey // n).astype(np.int64),
        (ukey % n).astype(np.int64),
        _full33(agg),
        per_pose.min(axis=1),
    )


def covariance_from_information(info: np.ndarray) -> np.ndarray:
    """Inverse of symmetric positive-definite 3x3 matrices (..., 3, 3) (closed-form adjugate)."""
    a, b, c = info[..., 0, 0], info[..., 0, 1], info[..., 0, 2]
    d, e, f = info[..., 1, 1], info[..., 1, 2], info[..., 2, 2]
    A = d * f - e * e
    B = c * e - b * f
    Cc = b * e - c * d
    D = a * f - c * c
    E = b * c - a * e
    F = a * d - b * b
    det = a * A + b * B + c * Cc
    v = np.stack([A, B, Cc, D, E, F], axis=-1) / det[..., None]
    return _full33(v)


def _sigma_max_from_info(info: np.ndarray) -> np.ndarray:
    """Largest per-axis 1-sigma of the inverse of information matrices (..., 3, 3)."""
    a, b, c = info[..., 0, 0], info[..., 0, 1], info[..., 0, 2]
    d, e, f = info[..., 1, 1], info[..., 1, 2], info[..., 2, 2]
    A, D, F = d * f - e * e, a * f - c * c, a * d - b * b
    det = a * A + b * (c * e - b * f) + c * (b * e - c * d)
    return np.sqrt(np.maximum(np.maximum(np.maximum(A, D), F) / det, 0.0))


def frame_weights(layout: CeilingLayout, options: PlanOptions) -> np.ndarray:
    """(n,) cost weight of each LED: LED 0, then row 0 and column 0 (docs/system.md: frames), then the rest."""
    row, col = layout.row_col(np.arange(layout.n_leds))
    w = np.ones(layout.n_leds)
    w[(row == 0) | (col == 0)] = options.axis_weight
    w[0] = options.frame_weight
    return w


def led_cost_terms(sigma_max: np.ndarray, weights: np.ndarray, options: PlanOptions) -> np.ndarray:
    """Per-LED cost w·[1(σ > thr) + α log(max(σ, thr)/thr) + β 1(σ > k·thr)] for σ (..., n) or
    matched arrays (α ``log_weight``, β ``cap_weight``, k ``cap_factor``)."""
    thr = options.sigma_threshold_m
    s = np.maximum(sigma_max, thr)
    return weights * (
        (sigma_max > thr)
        + options.log_weight * np.log(s / thr)
        + options.cap_weight * (sigma_max > options.cap_factor * thr)
    )


def design_cost(led_cov: np.ndarray, layout: CeilingLayout, options: PlanOptions) -> float:
    """The design cost of predicted LED covariances (n, 3, 3) (module docstring)."""
    sigma = np.sqrt(np.maximum(np.einsum("nii->ni", led_cov).max(axis=1), 0.0))
    return float(led_cost_terms(sigma, frame_weights(layout, options), options).sum())


def _prior_information(n: int, options: PlanOptions) -> np.ndarray:
    return np.tile(np.eye(3) / options.prior_sigma_m**2, (n, 1, 1))


def _accumulate(cands: CandidateSet, selected: Sequence[int], base: np.ndarray) -> np.ndarray:
    info = base.copy()
    sel = np.zeros(len(cands), dtype=bool)
    sel[list(selected)] = True
    m = sel[cands.candidate]
    np.add.at(info, cands.led[m], cands.info[m])
    return info


def predict_design(
    model: HeadModel,
    layout: CeilingLayout,
    placements: np.ndarray,
    options: PlanOptions | None = None,
) -> np.ndarray:
    """Predicted LED covariances (n, 3, 3), m², of a design (placements (N, 4)) on the nominal
    map, the nominal LED prior included."""
    opts = options or PlanOptions()
    placements = np.asarray(placements, dtype=float).reshape(-1, 4)
    info = _prior_information(layout.n_leds, opts)
    if len(placements):
        cands = build_candidates(model, layout, placements, opts)
        info = _accumulate(cands, range(len(placements)), info)
    return covariance_from_information(info)


def plan_campaign(
    model: HeadModel,
    layout: CeilingLayout,
    options: PlanOptions | None = None,
    initial: np.ndarray | Sequence[Sequence[float]] = (),
    candidates: np.ndarray | None = None,
    progress: Callable[[str], None] | None = None,
) -> Plan:
    """Greedy design: start from ``initial`` placements (N0, 4) (x, y, yaw, z; e.g. the thesis
    cross), then add the candidate (default: ``candidate_grid``) that lowers the design cost
    most, until ``options.n_positions`` placements in all (or nothing lowers the cost); then
    ``options.exchange_passes`` passes of single swaps (initial placements are kept).
    ``progress(message)`` is called at each stage. Raises ``ValueError`` when no candidate
    sees enough LEDs (a ceiling too small for the head at that depth)."""
    opts = options or PlanOptions()
    say = progress or (lambda msg: None)
    t0 = time.perf_counter()
    initial = np.asarray(initial, dtype=float).reshape(-1, 4)
    grid = candidate_grid(layout, opts) if candidates is None else np.asarray(candidates, float)
    grid = grid.reshape(-1, 4)
    all_p = np.concatenate([initial, grid])
    say(f"predicting the information of {len(all_p)} candidate bar positions")
    cands = build_candidates(model, layout, all_p, opts)
    n0 = len(initial)
    usable = cands.leds_per_pose_min >= opts.min_leds_per_pose
    usable[:n0] = True
    if len(all_p) == n0 or not usable[n0:].any():
        raise ValueError(
            f"no candidate bar position sees at least {opts.min_leds_per_pose} LEDs from every "
            f"pose on a {layout.n_rows} x {layout.strips_per_row}-strip ceiling at "
            f"{opts.head_depth_m:g} m: the ceiling is too small to plan on"
        )
    weights = frame_weights(layout, opts)
    info = _accumulate(cands, range(n0), _prior_information(layout.n_leds, opts))
    # entries of usable grid candidates only
    ent = usable[cands.candidate]
    ent[np.isin(cands.candidate, np.arange(n0))] = False
    e_cand, e_led, e_info = cands.candidate[ent], cands.led[ent], cands.info[ent]
    chosen = list(range(n0))
    taken = np.zeros(len(cands), dtype=bool)
    taken[:n0] = True
    sigma = _sigma_max_from_info(info)
    terms = led_cost_terms(sigma, weights, opts)
    thr = opts.sigma_threshold_m
    costs = [float(terms.sum())]
    above = [int(np.count_nonzero(sigma > thr))]

    def best_addition(base_info, base_terms):
        new_terms = led_cost_terms(
            _sigma_max_from_info(base_info[e_led] + e_info), weights[e_led], opts
        )
        gain = np.bincount(e_cand, weights=base_terms[e_led] - new_terms, minlength=len(cands))
        gain = gain.astype(float)  # bincount of an empty selection is integer
        gain[taken | ~usable] = -np.inf
        best = int(np.argmax(gain))
        return best, float(gain[best])

    bounds = np.searchsorted(e_cand, np.arange(len(cands) + 1))  # entries sorted by candidate

    def add(base_info, c):
        sl = slice(bounds[c], bounds[c + 1])
        base_info[e_led[sl]] += e_info[sl]  # one entry per (candidate, LED): no repeats

    def record(new_info):
        sigma = _sigma_max_from_info(new_info)
        new_terms = led_cost_terms(sigma, weights, opts)
        costs.append(float(new_terms.sum()))
        above.append(int(np.count_nonzero(sigma > thr)))
        return new_terms

    while len(chosen) < opts.n_positions:
        best, gain = best_addition(info, terms)
        if not gain > 0:
            break
        add(info, best)
        chosen.append(best)
        taken[best] = True
        terms = record(info)
        say(f"position {len(chosen)} of {opts.n_positions}: design cost {costs[-1]:.6g}")
    # exchange passes: replace a chosen placement by the best other one when that lowers the cost
    base = _accumulate(cands, range(n0), _prior_information(layout.n_leds, opts))
    n_swaps = 0
    for k_pass in range(opts.exchange_passes):
        say(f"exchange pass {k_pass + 1} of at most {opts.exchange_passes}")
        swapped = False
        for k in range(n0, len(chosen)):
            r = chosen[k]
            without = base.copy()
            for c in chosen:
                if c != r:
                    add(without, c)
            w_terms = led_cost_terms(_sigma_max_from_info(without), weights, opts)
            taken[r] = False
            best, _gain = best_addition(without, w_terms)
            trial = without.copy()
            add(trial, best)
            trial_cost = float(led_cost_terms(_sigma_max_from_info(trial), weights, opts).sum())
            if best != r and trial_cost < costs[-1] - 1e-9 * max(1.0, abs(costs[-1])):
                chosen[k] = best
                taken[best] = True
                info = trial
                terms = record(info)
                n_swaps += 1
                swapped = True
            else:
                taken[r] = True
        if not swapped:
            break
    return Plan(
        options=opts,
        placements=all_p[chosen],
        n_initial=n0,
        cost_history=np.array(costs),
        above_history=np.array(above),
        n_swaps=n_swaps,
        led_cov=covariance_from_information(info),
        runtime_s=time.perf_counter() - t0,
        n_candidates=int(np.count_nonzero(usable[n0:])),
    )


PLAN_COLUMNS = ("bar_position", "x", "y", "yaw_rad", "z")


def write_plan_csv(path, placements: np.ndarray) -> None:
    """Write placements (N, 4) (x, y, yaw_rad, z; m, rad) as CSV with the header
    ``bar_position,x,y,yaw_rad,z`` (atomic)."""
    from hiball_graph.fileio import atomic_write_text

    p = np.asarray(placements, dtype=float).reshape(-1, 4)
    lines = [",".join(PLAN_COLUMNS)]
    lines += [f"{k},{x:.9f},{y:.9f},{a:.12f},{z:.9f}" for k, (x, y, a, z) in enumerate(p)]
    atomic_write_text(path, "\n".join(lines) + "\n")


def read_plan_csv(path) -> np.ndarray:
    """Read a plan file written by ``write_plan_csv``: placements (N, 4) in bar_position order.
    Raises ValueError naming the file, line and field on bad input."""
    from hiball_graph.fileio import read_regular_file

    try:
        text = read_regular_file(path, "plan file").decode("utf-8")
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not UTF-8 text (a plan file)") from None
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    if not lines:
        raise ValueError(f"{path}: empty plan file")
    header = [h.strip() for h in lines[0].split(",")]
    missing = [c for c in PLAN_COLUMNS if c not in header]
    if missing:
        raise ValueError(f"{path}:1: missing column(s) {', '.join(missing)}")
    col = {c: header.index(c) for c in PLAN_COLUMNS}
    rows, order = [], []
    for n, line in enumerate(lines[1:], start=2):
        cells = line.split(",")
        if len(cells) != len(header):
            raise ValueError(f"{path}:{n}: expected {len(header)} fields, got {len(cells)}")
        vals = []
        for c in PLAN_COLUMNS:
            try:
                v = float(cells[col[c]])
            except ValueError:
                raise ValueError(
                    f"{path}:{n}: field {c}: not a number: {cells[col[c]]!r}"
                ) from None
            if not math.isfinite(v):
                raise ValueError(f"{path}:{n}: field {c}: not finite")
            vals.append(v)
        if vals[0] != int(vals[0]):
            raise ValueError(f"{path}:{n}: field bar_position: not an integer")
        if not vals[4] < 0:
            raise ValueError(f"{path}:{n}: field z: the head must hang below the ceiling (z < 0)")
        order.append(int(vals[0]))
        rows.append(vals[1:])
    if not rows:
        raise ValueError(f"{path}: no placements")
    if len(set(order)) != len(order):
        raise ValueError(f"{path}: duplicate bar_position")
    return np.array(rows)[np.argsort(order, kind="stable")]
