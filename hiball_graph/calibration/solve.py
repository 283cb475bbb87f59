"""Ceiling calibration by bundle adjustment (docs/system.md: calibration, thesis §4.1-4.2, §5.2).

``calibrate(data, options)`` estimates every LED position (and every head pose) of a static
campaign, in stages that each take and return typed values:

1. ``build_graph`` (factor pieces in ``graph``): one projection factor per used sighting, a
   prior per LED at its nominal position (σ = 12.7 mm / 3 by default), rotation and translation
   priors at each initial pose, and with ``bar="constrained"`` the thesis's eq. 4.26 (station
   poses tied by shared pure translations T(o, s), plus the known station distances).
   ``bar="free"`` (default, thesis §5.2): every pose is free and the bar only sets the final
   scale η and validates; ``bar="off"``: the bar is not used at all (its metric is still
   reported). Gauge: ``"led-priors"`` (default): the LED priors define position, orientation
   and scale; ``"first-pose"``: the thesis's choice, the first pose held at its initial guess.
2. ``optimize.solve_pass``: Powell's Dog-Leg (Δ0 = 1, thesis §4.1.1) or Levenberg-Marquardt,
   one iteration at a time; an indeterminate variable gets a prior and is flagged.
3. ``reject_outliers``: sightings whose whitened residual exceeds ``reject_sigma`` on either axis
   (or behind the camera) are removed and the problem is solved again (warm start, one more
   pass); every removal is listed. When the whitened residuals are wider than N(0, 1) (robust
   spread 1.4826·median|w| > 1) the threshold is ``reject_sigma`` times that spread, so a model
   that does not fit is reported, not gutted. (``bundle_adjust`` runs 1-3.)
4. ``led_covariances``: 3x3 marginal per LED (``covariance``) in the solver's gauge; LEDs without
   a sighting keep the prior σ. ``flag_leds``: unseen, seen from one pose, σ above the limit.
5. ``express_in_ceiling_frame``: the map and poses in the map's own ceiling frame (docs/system.md: frames), the
   covariance *with* the frame definition's own uncertainty (LED 0, first row and column;
   ``frame``), ``led_cov_shape`` after the best rigid fit (the map's shape) and ``frame_cov``.
6. ``apply_bar_scale``: with ``bar="free"`` the map and pose translations are multiplied by
   η = mean(known / estimated station distance) (``bar.BarMetric.scale_factor``) about the frame
   origin (LED 0), the covariances scaled by η with η's own uncertainty propagated (η is an
   estimate from the pose distances, correlated with the map).
7. ``summarize``: usable or not, and why (``usability``).

The estimator reads only ``CampaignData``: never the simulator, never truth.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import gtsam
import numpy as np

from hiball_graph import keys
from hiball_graph.bar import BarMetric, bar_metric
from hiball_graph.calibration import graph as G
from hiball_graph.calibration import sighting_model as SM
from hiball_graph.calibration.covariance import (
    LedInformation,
    led_covariances_gtsam,
    led_information,
)
from hiball_graph.calibration.frame import (
    ceiling_frame_covariance,
    ceiling_frame_cross,
    frame_relative_covariance,
    pose_translation_functional,
    rigid_aligned_covariance,
    rigid_aligned_cross,
    scaled_covariance,
)
from hiball_graph.calibration.head_refinement import head_change, head_covariance
from hiball_graph.calibration.led_model import likelihood_ratio, nonpoint_residuals, score_test
from hiball_graph.calibration.optimize import PassResult, Recovery, solve_pass
from hiball_graph.calibration.problem import CampaignData
from hiball_graph.calibration.result import (
    BAR_MODES,
    GAUGES,
    OPTIMIZERS,
    CalibrationOptions,
    CalibrationResult,
    CalibrationSummary,
    IterationRecord,
    Progress,
    RemovedSighting,
)
from hiball_graph.ceiling import ceiling_frame
from hiball_graph.factors.projection import ViewCameras, view_cameras
from hiball_graph.keys import E

__all__ = [
    "BAR_MODES",
    "GAUGES",
    "OPTIMIZERS",
    "BundleAdjustment",
    "CalibrationOptions",
    "CalibrationResult",
    "CalibrationSummary",
    "Covariances",
    "FramedSolution",
    "Rejection",
    "ScaledSolution",
    "apply_bar_scale",
    "build_graph",
    "bundle_adjust",
    "calibrate",
    "express_in_ceiling_frame",
    "flag_leds",
    "led_covariances",
    "reject_outliers",
    "summarize",
    "usability",
]

WHITENED_RMS_LIMIT = 2.0  # above: the model or the sigmas do not fit the data (not usable)
REJECTED_FRACTION_LIMIT = 0.05  # more rejected sightings: not usable


# -- 1. graph -------------------------------------------------------------------------------------
def build_graph(
    data: CampaignData,
    options: CalibrationOptions,
    cameras: ViewCameras,
    used: np.ndarray,
    recovery: Recovery,
    model: SM.SightingModel | None = None,
    state: SM.ModelState | None = None,
) -> tuple[gtsam.NonlinearFactorGraph, np.ndarray]:
    """(graph, LED ids with a used sighting) of the sightings ``used`` (N,) (module docstring),
    with the priors ``recovery`` added to indeterminate variables in earlier passes. ``model``
    (default: from ``options``) and ``state``: how sightings are modelled
    (``sighting_model``: point LEDs through the fixed head unless asked otherwise)."""
    seen = np.unique(data.led_id[used])
    model = model or SM.SightingModel.from_options(options)
    state = state or SM.initial_state(data, model)
    g = SM.sighting_factors(
        data, model, state, cameras, used, options.robust, options.robust_threshold
    )
    g.push_back(SM.model_factors(data, model, state, seen))
    g.push_back(G.led_prior_factors(data, seen, options.led_prior_sigma_m))
    g.push_back(
        G.pose_prior_factors(
            data, options.pose_prior_sigma_rot_rad, options.pose_prior_sigma_trans_m
        )
    )
    if options.gauge == "first-pose":
        g.push_back(G.first_pose_gauge(data))
    if options.bar == "constrained":
        g.push_back(
            G.constrained_bar_factors(
                data,
                options.bar_sigma_rot_rad,
                options.bar_sigma_trans_m,
                options.bar_range_sigma_m,
            )
        )
    g.push_back(recovery.factors_for(set(seen.tolist())))
    return g, seen


# -- 2.-3. solve, reject, solve again --------------------------------------------------------------
@dataclass(frozen=True)
class Rejection:
    """Sightings to remove after a pass: ``bad`` (N,) bool, their records, the threshold used
    (in sigma) and the robust spread of the whitened residuals it came from."""

    bad: np.ndarray
    removed: tuple[RemovedSighting, ...]
    threshold: float
    spread: float


def reject_outliers(
    data: CampaignData,
    residuals: np.ndarray,
    depth: np.ndarray,
    used: np.ndarray,
    reject_sigma: float,
) -> Rejection:
    """The used sightings whose whitened |residual| exceeds ``reject_sigma`` times
    max(1, 1.4826 median |w|) on either axis, or whose LED is behind the camera."""
    w = np.abs(residuals / data.sigma)
    # the threshold is reject_sigma sigmas, or as many robust standard deviations of the
    # whitened residuals when they are wider than N(0, 1) (a model that does not fit, e.g.
    # the constrained bar on a real bar, must not lose most of its sightings)
    spread = 1.4826 * float(np.median(w[used])) if np.any(used) else 1.0
    threshold = reject_sigma * max(1.0, spread)
    bad = used & ((np.max(w, axis=1) > threshold) | (depth <= 0))
    removed = []
    for n in np.flatnonzero(bad):
        reason = (
            "behind the camera"
            if depth[n] <= 0
            else f"whitened residual {np.max(w[n]):.1f} > {threshold:.3g} sigma"
        )
        removed.append(
            RemovedSighting(
                int(data.sighting_ids[n]),
                int(data.pose_ids[data.pose_index[n]]),
                int(data.led_id[n]),
                int(data.view[n]),
                (
                    float(residuals[n, 0] / data.sigma[n, 0]),
                    float(residuals[n, 1] / data.sigma[n, 1]),
                ),
                reason,
                int(n),
            )
        )
    return Rejection(bad, tuple(removed), threshold, spread)


@dataclass(frozen=True)
class BundleAdjustment:
    """The solution in the solver's gauge after the last pass: the graph (with any added
    priors) and values it was solved with, poses R (P, 3, 3), t (P, 3), LEDs (n, 3) (nominal
    where unseen), the LEDs seen, bar translations {(o, s): T}, per-sighting residuals (N, 2)
    and depths (N,) at the solution, the used mask, the removals, every pass's record, the
    sighting model's state (coefficients, head) and the priors added to indeterminate
    variables."""

    graph: gtsam.NonlinearFactorGraph
    values: gtsam.Values
    R: np.ndarray
    t: np.ndarray
    leds: np.ndarray
    seen: np.ndarray
    bar_translations: dict[tuple[int, int], np.ndarray]
    residuals: np.ndarray
    depth: np.ndarray
    used: np.ndarray
    removed: tuple[RemovedSighting, ...]
    passes: tuple[PassResult, ...]
    flags: dict[int, str]
    state: SM.ModelState | None = None
    recovery: Recovery | None = None

    @property
    def history(self) -> tuple[IterationRecord, ...]:
        return tuple(r for p in self.passes for r in p.records)


def _extract(values: gtsam.Values, data: CampaignData, seen, R, t, leds):
    """Poses and seen LEDs read from ``values`` into copies of (R, t, leds)."""
    R, t, leds = R.copy(), t.copy(), leds.copy()
    for i in range(data.n_poses):
        p = values.atPose3(keys.X(i))
        R[i] = p.rotation().matrix()
        t[i] = p.translation()
    for j in seen:
        leds[int(j)] = values.atPoint3(keys.L(int(j)))
    return R, t, leds


def bundle_adjust(
    data: CampaignData,
    options: CalibrationOptions,
    progress: Progress | None,
    t_start: float,
    runtime: dict[str, float],
) -> BundleAdjustment:
    """Stages 1-3: build, solve, reject, solve again (timings into ``runtime``)."""
    cameras = view_cameras(data.head)
    model = SM.SightingModel.from_options(options)
    state = SM.initial_state(data, model)
    used = np.ones(data.n_sightings, dtype=bool)
    recovery = Recovery()
    R, t, leds = data.initial_R.copy(), data.initial_t.copy(), data.nominal_leds.copy()
    T_est = G.initial_bar_translations(data) if options.bar == "constrained" else {}
    passes: list[PassResult] = []
    removed: list[RemovedSighting] = []
    if not model.is_default:  # a model beyond point LEDs starts from the point-LED solution
        t0 = time.perf_counter()
        warm = _point_pass(data, options, cameras, recovery, R, t, leds, T_est, t_start, progress)
        passes.append(warm)
        R, t, leds = _extract(warm.values, data, np.unique(data.led_id), R, t, leds)
        T_est = {k: warm.values.atPoint3(keys.T(*k)) for k in T_est}
        runtime["warm_start_point_leds"] = time.perf_counter() - t0
    for n_pass in range(2):  # the first solve, then at most one after rejection
        t0 = time.perf_counter()
        graph, seen = build_graph(data, options, cameras, used, recovery, model, state)
        values = G.initial_values(data, seen, R, t, leds, T_est)
        SM.insert_model_values(values, model, state, seen)
        runtime[f"build_{n_pass}"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        index = len(passes)
        result = solve_pass(graph, values, data, options, index, t_start, progress, recovery)
        runtime[f"optimize_{n_pass}"] = time.perf_counter() - t0
        passes.append(result)
        values = result.values
        R, t, leds = _extract(values, data, seen, R, t, leds)
        T_est = {k: values.atPoint3(keys.T(*k)) for k in T_est}
        state = SM.read_model_state(values, model, state, seen, data.head)
        res, depth = SM.state_residuals(data, state, R, t, leds)
        if not options.reject_sigma or n_pass >= 1:
            break
        rejection = reject_outliers(data, res, depth, used, options.reject_sigma)
        if not np.any(rejection.bad):
            break
        removed.extend(rejection.removed)
        used = used & ~rejection.bad
    return BundleAdjustment(
        graph,
        values,
        R,
        t,
        leds,
        seen,
        {k: np.asarray(v) for k, v in T_est.items()},
        res,
        depth,
        used,
        tuple(removed),
        tuple(passes),
        recovery.flags,
        state,
        recovery,
    )


def _point_pass(data, options, cameras, recovery, R, t, leds, T_est, t_start, progress):
    """One solve of every sighting with point LEDs through the fixed head (C++ factors), from
    (R, t, leds, T_est): the warm start of the models beyond it."""
    point = SM.SightingModel()
    used = np.ones(data.n_sightings, dtype=bool)
    graph, seen = build_graph(data, options, cameras, used, recovery, point)
    values = G.initial_values(data, seen, R, t, leds, T_est)
    return solve_pass(graph, values, data, options, 0, t_start, progress, recovery)


def refit_point_leds(
    data: CampaignData,
    options: CalibrationOptions,
    ba: BundleAdjustment,
    t_start: float,
    progress: Progress | None,
) -> PassResult:
    """The same used sightings solved again with point LEDs (the head refined or held as in
    ``ba``), warm-started at ``ba``'s solution: the null model of the likelihood-ratio test
    (``led_model``)."""
    point = dataclasses.replace(SM.SightingModel.from_options(options), led_model="point")
    recovery = ba.recovery or Recovery()
    graph, seen = build_graph(
        data, options, view_cameras(data.head), ba.used, recovery, point, ba.state
    )
    values = G.initial_values(data, seen, ba.R, ba.t, ba.leds, ba.bar_translations)
    SM.insert_model_values(values, point, ba.state, seen)
    return solve_pass(graph, values, data, options, len(ba.passes), t_start, progress, recovery)


def led_tests(
    data: CampaignData,
    options: CalibrationOptions,
    ba: BundleAdjustment,
    info: LedInformation | None,
    t_start: float,
    progress: Progress | None,
) -> dict:
    """The non-point LED tests (``led_model``): the residuals along the non-point direction
    (for the figure); with point LEDs the score test of a shared coefficient (needs the Schur
    information and a held head); with a non-point model the likelihood ratio against point
    LEDs on the same sightings."""
    state = ba.state
    res = nonpoint_residuals(data, state.head, ba.R, ba.t, ba.leds, ba.used, state.led_k)
    out = {"residuals": res, "score": None, "likelihood_ratio": None}
    if not np.any(ba.used):
        return out
    if options.led_model == "point":
        if info is not None and not options.refine_head and options.robust == "none":
            out["score"] = score_test(data, res, info, options.led_test_alpha)
        return out
    null = refit_point_leds(data, options, ba, t_start, progress)
    w = ba.residuals[ba.used] / data.sigma[ba.used]
    q = len(np.unique(state.groups[ba.seen][state.groups[ba.seen] >= 0]))
    n_par = 3 * len(ba.seen) + 6 * data.n_poses + q + (166 if options.refine_head else 0)
    out["likelihood_ratio"] = likelihood_ratio(
        options.led_model,
        float(null.records[-1].error),
        float(ba.passes[-1].records[-1].error),
        q,
        float(np.sum(w**2)),
        int(w.size),
        n_par,
        options.led_test_alpha,
    )
    return out


def _coefficient_sigmas(state: SM.ModelState, info) -> np.ndarray | None:
    """(n_groups,) 1-sigma of each group's coefficient from the Schur information (NaN for a
    group without a seen LED; None without information or coefficients)."""
    if info is None or len(state.coefficients) == 0:
        return None
    out = np.full(len(state.coefficients), np.nan)
    for g in range(len(out)):
        hit = info.offsets.get(E(g))
        if hit is not None:
            out[g] = math.sqrt(max(info.Sigma_pp[hit[0], hit[0]], 0.0))
    return out


# -- 4. covariances and flags ---------------------------------------------------------------------
@dataclass(frozen=True)
class Covariances:
    """(n, 3, 3) LED covariances in the solver's gauge (m²; the prior's where unseen) and the
    Schur information they came from (None with ``covariance='gtsam'`` or ``'none'``)."""

    cov: np.ndarray
    info: LedInformation | None


def led_covariances(
    ba: BundleAdjustment, data: CampaignData, options: CalibrationOptions
) -> Covariances:
    """Stage 4: marginal covariance of every seen LED (``options.covariance``)."""
    cov = np.tile(np.eye(3) * options.led_prior_sigma_m**2, (data.n_leds, 1, 1))
    info = None
    if options.covariance == "schur" and len(ba.seen):
        info = led_information(ba.graph, ba.values)
        cov[info.seen] = info.marginals()
    elif options.covariance == "gtsam" and len(ba.seen):
        cov[ba.seen] = led_covariances_gtsam(ba.graph, ba.values, ba.seen)
    return Covariances(cov, info)


def flag_leds(
    data: CampaignData,
    used: np.ndarray,
    led_seen: np.ndarray,
    cov: np.ndarray,
    options: CalibrationOptions,
    flags: dict[int, str],
) -> dict[int, str]:
    """{LED id: why} of the LEDs to distrust (sorted), added to ``flags`` (the solver's): unseen,
    seen from fewer than ``min_poses_per_led`` poses, or 1-sigma above ``flag_sigma_m``."""
    flags = dict(flags)
    pairs = np.unique(np.stack([data.led_id[used], data.pose_index[used]], axis=1), axis=0)
    n_poses_per_led = (
        np.bincount(pairs[:, 0], minlength=data.n_leds)
        if len(pairs)
        else np.zeros(data.n_leds, dtype=np.int64)
    )
    for j in range(data.n_leds):
        if j in flags:
            continue
        if not led_seen[j]:
            flags[j] = "unseen: nominal position and prior sigma"
        elif n_poses_per_led[j] < options.min_poses_per_led:
            flags[j] = f"seen from {n_poses_per_led[j]} pose(s) only: depth held by the prior"
        elif np.sqrt(np.max(np.diag(cov[j]))) > options.flag_sigma_m:
            flags[j] = (
                f"1-sigma {1e3 * np.sqrt(np.max(np.diag(cov[j]))):.2f} mm above the flag limit"
            )
    return dict(sorted(flags.items()))


# -- 5. ceiling frame -----------------------------------------------------------------------------
@dataclass(frozen=True)
class FramedSolution:
    """The solution in the map's ceiling frame: LEDs (n, 3), poses R (P, 3, 3), t (P, 3); the
    frame (p_c = frame_R^T (p - frame_o)); LED covariances with the frame definition's
    uncertainty (n, 3, 3), after the best rigid fit (NaN: unseen or no Schur information), and
    the frame's own (6, 6) (None without Schur information). m, m²."""

    leds: np.ndarray
    R: np.ndarray
    t: np.ndarray
    frame_R: np.ndarray
    frame_o: np.ndarray
    led_cov: np.ndarray
    led_cov_shape: np.ndarray
    frame_cov: np.ndarray | None


def express_in_ceiling_frame(
    ba: BundleAdjustment, covs: Covariances, data: CampaignData
) -> FramedSolution:
    """Stage 5 (module docstring)."""
    Rc, o = ceiling_frame(ba.leds, data.layout)
    leds_c = (ba.leds - o) @ Rc
    R_c = np.einsum("ji,njk->nik", Rc, ba.R)
    t_c = (ba.t - o) @ Rc
    cov_c = ceiling_frame_covariance(ba.leds, data.layout, covs.cov, covs.info)
    frame_cov = None
    cov_shape = np.full((data.n_leds, 3, 3), np.nan)
    if covs.info is not None:
        frame_cov = frame_relative_covariance(ba.leds, data.layout, covs.cov, covs.info)
        cov_shape[covs.info.seen] = rigid_aligned_covariance(ba.leds, covs.cov, covs.info, Rc)
    return FramedSolution(leds_c, R_c, t_c, Rc, o, cov_c, cov_shape, frame_cov)


# -- 6. bar scale ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class ScaledSolution:
    """The framed solution after the bar scale (``framed`` unchanged when not applied): the
    metric before scaling, eta applied (1 if none), its 1-sigma (free bar with Schur
    information; None otherwise)."""

    framed: FramedSolution
    bar_before: BarMetric
    scale: float
    scale_sigma: float | None


def _bar_metric(data: CampaignData, R: np.ndarray, t: np.ndarray) -> BarMetric:
    return bar_metric(R, t, data.bar_position, data.station, data.orientation_deg, data.bar_lengths)


def apply_bar_scale(
    framed: FramedSolution,
    ba: BundleAdjustment,
    covs: Covariances,
    data: CampaignData,
    options: CalibrationOptions,
) -> ScaledSolution:
    """Stage 6 (module docstring): free bar only, and only with bar pairs."""
    bar_before = _bar_metric(data, framed.R, framed.t)
    eta = bar_before.scale_factor()
    if options.bar != "free" or eta is None:
        return ScaledSolution(framed, bar_before, 1.0, None)
    info, scale, scale_sigma = covs.info, eta, None
    cov_c, cov_shape, frame_cov = framed.led_cov, framed.led_cov_shape, framed.frame_cov
    if info is not None:  # eta is an estimate too: propagate it (frame.py)
        g = pose_translation_functional(info, ba.R, bar_before.scale_factor_gradient(ba.t))
        c_seen, var_eta = info.led_cross_pose_functional(g)
        scale_sigma = math.sqrt(max(var_eta, 0.0))
        c = np.zeros((data.n_leds, 3))
        c[info.seen] = c_seen
        cov_c = scaled_covariance(
            cov_c, framed.leds, ceiling_frame_cross(ba.leds, data.layout, c), var_eta, scale
        )
        d_s, q_s = rigid_aligned_cross(ba.leds, info, c_seen, framed.frame_R)
        cov_shape = cov_shape.copy()
        cov_shape[info.seen] = scaled_covariance(cov_shape[info.seen], q_s, d_s, var_eta, scale)
        frame_cov = frame_relative_covariance(
            ba.leds, data.layout, covs.cov, info, (scale, c_seen, var_eta)
        )
    else:
        cov_c = cov_c * scale**2
        cov_shape = cov_shape * scale**2
    scaled = FramedSolution(
        framed.leds * scale,
        framed.R,
        framed.t * scale,
        framed.frame_R,
        framed.frame_o,
        cov_c,
        cov_shape,
        frame_cov,
    )
    return ScaledSolution(scaled, bar_before, scale, scale_sigma)


# -- 7. summary -----------------------------------------------------------------------------------
def usability(
    termination: str,
    whitened_rms: float,
    n_removed: int,
    n_sightings: int,
    finite: bool,
) -> tuple[bool, tuple[str, ...]]:
    """(usable, reasons): the last pass converged, the whitened residual RMS is at most
    ``WHITENED_RMS_LIMIT`` (the sigmas fit), at most ``REJECTED_FRACTION_LIMIT`` of the
    sightings were rejected, and every estimate is finite."""
    reasons = []
    if not termination.startswith("converged"):
        reasons.append(f"optimizer did not converge: {termination}")
    if not np.isfinite(whitened_rms):
        reasons.append("no sighting used")
    elif whitened_rms > WHITENED_RMS_LIMIT:
        reasons.append(
            f"whitened residual RMS {whitened_rms:.2f} > {WHITENED_RMS_LIMIT:g}: the model or "
            "the sigmas do not fit the data"
        )
    if n_sightings and n_removed > REJECTED_FRACTION_LIMIT * n_sightings:
        reasons.append(f"{n_removed} sightings rejected (> {100 * REJECTED_FRACTION_LIMIT:g} %)")
    if not finite:
        reasons.append("non-finite estimate")
    usable = not reasons
    if usable:
        reasons.append("converged; residuals consistent with the sigmas")
    return usable, tuple(reasons)


def summarize(
    data: CampaignData,
    options: CalibrationOptions,
    ba: BundleAdjustment,
    residuals: np.ndarray,
    final: FramedSolution,
    led_seen: np.ndarray,
    n_flagged: int,
    bar_initial: BarMetric,
    bar_final: BarMetric,
    eta: float | None,
    runtime: dict[str, float],
) -> CalibrationSummary:
    """Stage 7: what happened and whether the result can be used."""
    used = ba.used
    whitened = residuals[used] / data.sigma[used] if np.any(used) else np.zeros((0, 2))
    w_rms = float(np.sqrt(np.mean(whitened**2))) if whitened.size else float("nan")
    finite = bool(np.all(np.isfinite(final.leds)) and np.all(np.isfinite(final.led_cov)))
    terminations = [p.termination for p in ba.passes]
    usable, reasons = usability(terminations[-1], w_rms, len(ba.removed), data.n_sightings, finite)
    history = ba.history
    return CalibrationSummary(
        usable=usable,
        reasons=reasons,
        bar=options.bar,
        optimizer=options.optimizer,
        gauge=options.gauge,
        initial_error=float(history[0].error),
        final_error=float(history[-1].error),
        iterations=sum(1 for r in history if r.iteration > 0),
        termination="; ".join(terminations),
        n_sightings=data.n_sightings,
        n_used=int(used.sum()),
        n_removed=len(ba.removed),
        n_leds=data.n_leds,
        n_leds_seen=int(led_seen.sum()),
        n_flagged=n_flagged,
        whitened_rms=w_rms,
        bar_scale=eta,
        bar_scale_applied=options.bar == "free" and eta is not None,
        bar_max_m=bar_final.max_m(),
        bar_rms_m=bar_final.rms_m(),
        bar_max_initial_m=bar_initial.max_m(),
        runtime_s=runtime,
    )


# -- all stages -----------------------------------------------------------------------------------
def calibrate(
    data: CampaignData,
    options: CalibrationOptions | None = None,
    progress: Progress | None = None,
) -> CalibrationResult:
    """Calibrate the ceiling of ``data`` (see module docstring). ``progress(stage, it, cost)``
    is called after every iteration."""
    options = options or CalibrationOptions()
    t_start = time.perf_counter()
    runtime: dict[str, float] = {}
    ba = bundle_adjust(data, options, progress, t_start, runtime)
    residuals = (
        np.where(ba.used[:, None], ba.residuals, np.nan) if data.n_sightings else ba.residuals
    )

    t0 = time.perf_counter()
    covs = led_covariances(ba, data, options)
    runtime["covariance"] = time.perf_counter() - t0
    led_seen = np.zeros(data.n_leds, dtype=bool)
    led_seen[ba.seen] = True
    flags = flag_leds(data, ba.used, led_seen, covs.cov, options, ba.flags)

    bar_initial = _bar_metric(data, data.initial_R, data.initial_t)
    t0 = time.perf_counter()
    framed = express_in_ceiling_frame(ba, covs, data)
    scaled = apply_bar_scale(framed, ba, covs, data, options)
    runtime["frame_covariance"] = time.perf_counter() - t0
    final = scaled.framed
    bar_final = _bar_metric(data, final.R, final.t)
    t0 = time.perf_counter()
    tests = led_tests(data, options, ba, covs.info, t_start, progress)
    runtime["led_tests"] = time.perf_counter() - t0
    state = ba.state.scaled(scaled.scale)
    k_sigma = _coefficient_sigmas(ba.state, covs.info)
    change = None
    if options.refine_head:
        prior = SM.SightingModel.from_options(options).head_prior
        change = head_change(
            data.head, state.head, head_covariance(covs.info), prior, options.head_test_alpha
        )
    runtime["total"] = time.perf_counter() - t_start

    eta = scaled.bar_before.scale_factor()
    summary = summarize(
        data,
        options,
        ba,
        residuals,
        final,
        led_seen,
        len(flags),
        bar_initial,
        bar_final,
        eta,
        runtime,
    )
    return CalibrationResult(
        options=options,
        summary=summary,
        leds=final.leds,
        led_cov=final.led_cov,
        led_cov_shape=final.led_cov_shape,
        led_seen=led_seen,
        led_flags=flags,
        R=final.R,
        t=final.t,
        bar_translations=ba.bar_translations,
        residuals=residuals,
        used=ba.used,
        removed=ba.removed,
        history=ba.history,
        bar_initial=bar_initial,
        bar_final=bar_final,
        frame_R=final.frame_R,
        frame_o=final.frame_o,
        scale=scaled.scale,
        scale_sigma=scaled.scale_sigma,
        frame_cov=final.frame_cov,
        residuals_all=ba.residuals,
        depth=ba.depth,
        led_k=state.led_k,
        led_k_sigma=None
        if k_sigma is None
        else np.where(state.groups >= 0, k_sigma[np.maximum(state.groups, 0)], np.nan)
        * scaled.scale,
        led_groups=state.groups if options.led_model != "point" else None,
        led_tests=tests,
        head=state.head if options.refine_head else None,
        head_change=change,
    )
