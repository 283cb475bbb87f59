"""Ceiling calibration by bundle adjustment (docs/system.md: calibration, thesis §4.1-4.2, §5.2).

``calibrate(data, options)`` estimates every LED position (and every head pose) of a static
campaign, in stages that each take and return typed values:

1. ``gate.initial_gate``: each pose re-fitted robustly on the nominal map, then every sighting
   compared with its prediction at the initial guess; those more than ``gate_sigma``
   installation sigmas off (or whose LED is behind or at its camera) are held out of the first
   solve.
2. ``build_graph`` (factor pieces in ``graph``): one projection factor per used sighting, a
   prior per LED at its nominal position (σ = 12.7 mm / 3 by default), rotation and translation
   priors at each initial pose, and with ``bar="constrained"`` the thesis's eq. 4.26 (station
   poses tied by shared pure translations T(o, s), plus the known station distances).
   ``bar="free"`` (default, thesis §5.2): every pose is free and the bar only sets the final
   scale η and validates; ``bar="off"``: the bar is not used at all (its metric is still
   reported). Gauge: ``"led-priors"`` (default): the LED priors define position, orientation
   and scale; ``"first-pose"``: the thesis's choice, the first pose held at its initial guess.
3. ``solve_pass``: Powell's Dog-Leg (Δ0 = 1, thesis §4.1.1) or Levenberg-Marquardt, one
   iteration at a time (``optimize``). The first pass uses a robust kernel (default Cauchy at
   3 σ, which redescends: a gross outlier's pull vanishes); the later ones plain least squares.
   With ``refine_head`` the point-LED warm start is short and, when the head does not fit it,
   the first joint pass uses a widened Huber kernel instead (``_head_first_kernel``,
   docs/head_refinement.md); its passes use ``optimize.PythonDogleg``.
   An indeterminate system is recovered by *removing* the sightings that made it so (those
   putting the named LED, or pose, within ``MIN_DEPTH_M`` of a camera plane; else every
   sighting of that LED) and solving again; a non-finite cost stops the calibration
   (``CalibrationFailed``, with the reason).
4. ``review_sightings``: after each pass, the used set becomes every sighting (except those
   removed by a recovery) whose whitened residual is within ``reject_sigma`` (times the robust
   spread of the whitened residuals when they are wider than N(0, 1)) and whose LED is in
   front of its camera: outliers leave, and held-out sightings that fit again are re-admitted.
   Passes repeat until the set no longer changes after a plain pass (``max_passes`` at most).
5. ``led_covariances``: 3x3 marginal per LED (``covariance``) in the solver's gauge; LEDs without
   a sighting keep the prior σ. ``flag_leds``: unseen, seen from one pose, σ above the limit.
6. ``express_in_world_frame``: the bar scale (``scale.decide_scale``: applied only when
   plausible, its σ from the poses, the bar's play and what the bar's distances show), then the
   map and poses in the world frame (``options.frame``: ``"nominal"``, the rigid fit onto the
   nominal map over every LED, the default; or ``"thesis"``, LED 0, first row and column), the
   covariances *with* the frame's and the scale's own uncertainty (``frame``), ``led_cov_shape``
   after the best rigid fit over the seen LEDs (the map's shape) and ``frame_cov``.
7. ``prediction.predict_pose_errors``: the pose error the map's uncertainty (frame included)
   can cause on synthetic validation poses over the working volume, for the grade.
8. ``summarize``: usable or not, and why (``usability``).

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
    ScaledErrors,
    aligned_covariance,
    ceiling_frame_covariance,
    ceiling_frame_cross,
    fit_motion_covariance,
    frame_relative_covariance,
    pose_translation_functional,
    scaled_covariance,
)
from hiball_graph.calibration.gate import MIN_DEPTH_M, Gate, initial_gate
from hiball_graph.calibration.head_refinement import (
    head_change,
    head_covariance,
    head_frame_fix,
    rotate_head_frame,
)
from hiball_graph.calibration.led_model import (
    LedModelSelection,
    likelihood_ratio,
    nonpoint_residuals,
    score_test,
)
from hiball_graph.calibration.optimize import CalibrationFailed, Indeterminate, PassResult, iterate
from hiball_graph.calibration.problem import CampaignData
from hiball_graph.calibration.result import (
    BAR_MODES,
    FRAMES,
    GAUGES,
    OPTIMIZERS,
    CalibrationOptions,
    CalibrationResult,
    CalibrationSummary,
    IterationRecord,
    Progress,
    RemovedSighting,
)
from hiball_graph.calibration.scale import ScaleDecision, bar_evidence, decide_scale
from hiball_graph.ceiling import ceiling_frame, nominal_fit_frame
from hiball_graph.factors.projection import ViewCameras, view_cameras
from hiball_graph.head import project
from hiball_graph.keys import E

__all__ = [
    "BAR_MODES",
    "FRAMES",
    "GAUGES",
    "OPTIMIZERS",
    "BundleAdjustment",
    "CalibrationFailed",
    "CalibrationOptions",
    "CalibrationResult",
    "CalibrationSummary",
    "Covariances",
    "FramedSolution",
    "SightingReview",
    "build_graph",
    "bundle_adjust",
    "calibrate",
    "express_in_world_frame",
    "flag_leds",
    "led_covariances",
    "review_sightings",
    "solve_pass",
    "summarize",
    "usability",
]

WHITENED_RMS_LIMIT = 2.0  # above: the model or the sigmas do not fit the data (not usable)
REJECTED_FRACTION_LIMIT = 0.05  # more sightings left out: not usable
MIN_BAR_POSITIONS = 2  # fewer bar positions with a complete pair: the scale is unverified
KERNEL_RESCALE_SPREAD = (
    1.25  # robust spread of the whitened residuals above which the kernel widens
)
MAX_KERNEL_RESCALES = 2
SHAPE_SIGMA_RATIO = 3.0  # LEDs with a larger sigma (times the median) do not define the shape
INSTALL_MIN_LEDS = 100  # well-determined LEDs needed to measure the installation's scatter
INSTALL_WIDEN = 1.05  # the prior is widened when the scatter exceeds it by more than this


def robust_spread(whitened: np.ndarray) -> float:
    """1.4826 median |w| over the rows of ``whitened`` (n, 2) that are finite: the robust
    standard deviation of whitened residuals (1 when they follow N(0, 1)); 1 with no row."""
    aw = np.abs(whitened)
    aw = aw[np.all(np.isfinite(aw), axis=1)]
    return 1.4826 * float(np.median(aw)) if aw.size else 1.0


# -- 2. graph -------------------------------------------------------------------------------------
def build_graph(
    data: CampaignData,
    options: CalibrationOptions,
    cameras: ViewCameras,
    used: np.ndarray,
    robust: str | None = None,
    kernel_scale: float = 1.0,
    prior_sigma: np.ndarray | None = None,
    model: SM.SightingModel | None = None,
    state: SM.ModelState | None = None,
) -> tuple[gtsam.NonlinearFactorGraph, np.ndarray]:
    """(graph, LED ids with a used sighting) of the sightings ``used`` (N,) (module docstring);
    ``robust``: the kernel of the sightings (default ``options.robust``), its threshold
    ``options.robust_threshold`` times ``kernel_scale``; ``prior_sigma`` (3,) m: the LED prior
    per axis (default ``options.led_prior_sigma_m``). ``model`` (default: from ``options``) and
    ``state``: how sightings are modelled (``sighting_model``: point LEDs through the fixed head
    unless asked otherwise)."""
    robust = options.robust if robust is None else robust
    seen = np.unique(data.led_id[used])
    model = model or SM.SightingModel.from_options(options)
    state = state or SM.initial_state(data, model)
    g = SM.sighting_factors(
        data, model, state, cameras, used, robust, options.robust_threshold * kernel_scale
    )
    g.push_back(SM.model_factors(data, model, state, seen))
    prior = options.led_prior_sigma_m if prior_sigma is None else prior_sigma
    g.push_back(G.led_prior_factors(data, seen, prior))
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
    return g, seen


# -- 3. one pass, with recovery ---------------------------------------------------------------------
@dataclass
class SolveState:
    """What the passes carry: the estimate (poses R (P, 3, 3), t (P, 3), LEDs (n, 3), bar
    translations), the used mask (N,), the sightings removed by recoveries (never re-admitted),
    why each unused sighting is out, and the LED flags of the recoveries."""

    R: np.ndarray
    t: np.ndarray
    leds: np.ndarray
    T_est: dict[tuple[int, int], np.ndarray]
    used: np.ndarray
    excluded: np.ndarray
    reasons: np.ndarray  # (N,) object: "" for used sightings
    flags: dict[int, str]
    n_recoveries: int = 0
    kernel_scale: float = 1.0  # the robust kernel's threshold, in units of robust_threshold
    prior_sigma: np.ndarray | None = None  # (3,) m, the LED prior per axis
    mstate: SM.ModelState | None = None  # the sighting model's own unknowns (coefficients, head)


def _extract(values: gtsam.Values, data: CampaignData, seen, R, t, leds):
    """Poses and seen LEDs read from ``values`` into copies of (R, t, leds)."""
    R, t, leds = R.copy(), t.copy(), leds.copy()
    for i in range(data.n_poses):
        p = values.atPose3(keys.X(i))
        R[i] = p.rotation().matrix()
        t[i] = p.translation()
    for j in seen:
        if values.exists(keys.L(int(j))):
            leds[int(j)] = values.atPoint3(keys.L(int(j)))
    return R, t, leds


def _depth(data: CampaignData, rows: np.ndarray, R, t, leds) -> np.ndarray:
    pi = data.pose_index[rows]
    return project(data.head, data.view[rows], R[pi], t[pi], leds[data.led_id[rows]]).depth


def _recover(data: CampaignData, state: SolveState, exc: Indeterminate, seen) -> str:
    """Remove the sightings behind an indeterminate system (module docstring, stage 3) from
    ``state`` and restart from the last accepted values; returns what was done. Raises
    ``CalibrationFailed`` when nothing can be removed."""
    kind, index = keys.parse(exc.key)
    what = keys.describe(exc.key)
    R, t, leds = _extract(exc.values, data, seen, state.R, state.t, state.leds)
    if kind == "led":
        rows = np.flatnonzero(state.used & (data.led_id == index))
    elif kind == "pose":
        rows = np.flatnonzero(state.used & (data.pose_index == index))
    else:
        raise CalibrationFailed(f"indeterminate system near {what}: no sighting to remove")
    if len(rows) == 0:
        raise CalibrationFailed(f"indeterminate system near {what}, which has no sighting left")
    near = rows[_depth(data, rows, R, t, leds) < MIN_DEPTH_M]
    if len(near):
        bad, why = near, f"recovery: {what} within {MIN_DEPTH_M:g} m of a camera plane"
    elif kind == "led":
        n_poses = len(np.unique(data.pose_index[rows]))
        bad = rows
        why = f"recovery: {what} indeterminate (seen from {n_poses} pose(s)); its sightings removed"
    else:
        raise CalibrationFailed(
            f"indeterminate system near {what}: none of its {len(rows)} sightings is at a "
            "camera plane (the pose is not determined by its sightings)"
        )
    state.used[bad] = False
    state.excluded[bad] = True
    state.reasons[bad] = why
    if kind == "led":
        leds[index] = data.nominal_leds[index]
        state.flags[int(index)] = f"indeterminate: {len(bad)} sighting(s) removed"
    state.R, state.t, state.leds = R, t, leds
    state.n_recoveries += 1
    return f"{why} ({len(bad)} sighting(s))"


def solve_pass(
    data: CampaignData,
    options: CalibrationOptions,
    cameras: ViewCameras,
    state: SolveState,
    n_pass: int,
    robust: str,
    t0: float,
    progress: Progress | None,
    model: SM.SightingModel | None = None,
) -> tuple[PassResult, gtsam.NonlinearFactorGraph, np.ndarray]:
    """Build and solve the graph of ``state.used``; on an indeterminate system remove the
    offending sightings (``_recover``) and solve again, at most ``max_indeterminate_retries``
    times. When nothing can be removed and the pass is robust, the kernel itself is the cause
    (a redescending kernel gives a gross residual almost no weight, which can leave a variable
    held by nothing but hard constraints): the pass is solved again without it. Returns (pass
    result, graph, LEDs seen). ``model``: the sighting model (default: from ``options``), its
    state ``state.mstate``."""
    model = model or SM.SightingModel.from_options(options)
    if state.mstate is None:
        state.mstate = SM.initial_state(data, model)
    while True:
        graph, seen = build_graph(
            data,
            options,
            cameras,
            state.used,
            robust,
            state.kernel_scale,
            state.prior_sigma,
            model,
            state.mstate,
        )
        values = G.initial_values(data, seen, state.R, state.t, state.leds, state.T_est)
        SM.insert_model_values(values, model, state.mstate, seen)
        tol = max_it = None
        if robust != "none" and options.reject_sigma:  # plain passes follow: find the outliers
            tol = max(options.robust_relative_tolerance, options.relative_tolerance)
            max_it = min(options.robust_max_iterations, options.max_iterations)
        try:
            result = iterate(graph, values, options, n_pass, t0, progress, tol, max_it)
            return result, graph, seen
        except Indeterminate as exc:
            if state.n_recoveries >= options.max_indeterminate_retries:
                raise CalibrationFailed(
                    f"{exc} after {state.n_recoveries} recoveries (each removed the sightings "
                    "of an indeterminate variable): the campaign does not determine the map",
                    exc.records,
                ) from None
            try:
                done = _recover(data, state, exc, seen)
            except CalibrationFailed:
                if robust == "none":
                    raise
                state.n_recoveries += 1
                done = f"{exc}, no sighting to remove: the {robust} kernel is dropped"
                robust = "none"
            if progress:
                progress(f"indeterminate system: {done}; solving again", 0, 0.0)


# -- 4. rejection and re-admission ----------------------------------------------------------------
@dataclass(frozen=True)
class SightingReview:
    """The used set after a pass (``used`` (N,)), the threshold (in sigma) and the robust spread
    of the whitened residuals it came from, and the whitened residuals (N, 2)."""

    used: np.ndarray
    threshold: float
    spread: float
    whitened: np.ndarray


def review_sightings(
    data: CampaignData,
    residuals: np.ndarray,
    depth: np.ndarray,
    used: np.ndarray,
    excluded: np.ndarray,
    reject_sigma: float,
) -> SightingReview:
    """Every sighting not ``excluded`` whose whitened |residual| is within ``reject_sigma`` times
    max(1, 1.4826 median |w|) on both axes and whose LED is at least ``MIN_DEPTH_M`` in front of
    its camera (stage 4 of the module docstring). The median runs over every sighting not
    ``excluded`` (the held-out ones too: the median ignores a minority of outliers, and a
    spread taken over the kept ones only would shrink with every cut)."""
    w = residuals / data.sigma
    aw = np.abs(w)
    # the threshold is reject_sigma sigmas, or as many robust standard deviations of the
    # whitened residuals when they are wider than N(0, 1) (a model that does not fit, e.g.
    # the constrained bar on a real bar, must not lose most of its sightings)
    spread = robust_spread(w[~excluded])
    threshold = reject_sigma * max(1.0, spread)
    fits = np.all(np.isfinite(aw), axis=1) & (np.max(aw, axis=1) <= threshold)
    fits &= depth >= MIN_DEPTH_M
    return SightingReview(fits & ~excluded, threshold, spread, w)


def installation_scatter(
    data: CampaignData, leds: np.ndarray, n_poses: np.ndarray
) -> np.ndarray | None:
    """(3,) m: RMS per axis of the well-determined LEDs (seen from at least 3 poses) about the
    nominal map, after the map's rigid fit onto it: what the installation's scatter is, as the
    calibration measures it (its own errors, microns, are negligible against millimetres).
    None with fewer than ``INSTALL_MIN_LEDS`` such LEDs. When it exceeds the LED prior (the
    ½ in tolerance as 3 sigma) the prior understates the installation, and so would the sigmas
    of every LED that the prior holds (seen from one or two poses, or not at all): the prior is
    widened to it and the problem solved again (``led_prior_from_data``; never narrowed)."""
    good = n_poses >= 3
    if np.count_nonzero(good) < INSTALL_MIN_LEDS:
        return None
    R, t = nominal_fit_frame(leds, data.nominal_leds)
    dev = (leds @ R.T + t - data.nominal_leds)[good]
    return np.sqrt(np.mean(dev**2, axis=0))


def refit_unseen_leds(
    data: CampaignData,
    state: SolveState,
    seen: np.ndarray,
    prior_sigma_m: np.ndarray,
    iterations: int = 6,
) -> np.ndarray:
    """``state.leds`` with every LED that has candidate sightings (not removed by a recovery)
    but none in the last pass re-estimated from them at the solved poses: Gauss-Newton on the
    point alone, its prior at the nominal position included (so one pose is enough). So a
    sighting held out at the initial guess (an LED installed beyond its tolerance, say) can be
    asked whether it fits the solution, like every other one."""
    leds = state.leds.copy()
    in_pass = np.zeros(data.n_leds, dtype=bool)
    in_pass[seen] = True
    rows = np.flatnonzero(~state.excluded & ~in_pass[data.led_id])
    if not len(rows):
        return leds
    lj = data.led_id[rows]
    ids, local = np.unique(lj, return_inverse=True)
    pi = data.pose_index[rows]
    w = 1.0 / data.sigma[rows]
    p = data.nominal_leds[ids].copy()
    for _ in range(iterations):
        pr = project(data.head, data.view[rows], state.R[pi], state.t[pi], p[local], True)
        front = pr.depth > MIN_DEPTH_M
        r = np.where(front[:, None], (pr.uv - data.uv[rows]) * w, 0.0)
        J = np.where(front[:, None, None], pr.J_point * w[:, :, None], 0.0)
        info = 1.0 / np.broadcast_to(np.asarray(prior_sigma_m, dtype=float), (3,)) ** 2
        H = np.zeros((len(ids), 3, 3)) + np.diag(info)
        g = (p - data.nominal_leds[ids]) * info
        np.add.at(H, local, np.einsum("nai,naj->nij", J, J))
        np.add.at(g, local, np.einsum("nai,na->ni", J, r))
        p = p - np.linalg.solve(H, g[:, :, None])[:, :, 0]
    leds[ids] = p
    return leds


@dataclass(frozen=True)
class BundleAdjustment:
    """The solution in the solver's gauge after the last pass: the graph and values it was
    solved with, poses R (P, 3, 3), t (P, 3), LEDs (n, 3) (nominal where unseen), the LEDs seen,
    bar translations {(o, s): T}, per-sighting residuals (N, 2) and depths (N,) at the solution,
    the used mask, the sightings left out with their reasons, every pass's record, the LED
    flags of the recoveries, the gate, the counts of re-admitted and recovered sightings, and
    the sighting model's state (coefficients, head)."""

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
    gate: Gate | None = None
    n_readmitted: int = 0
    n_recovered: int = 0
    settled: bool = True
    prior_sigma: np.ndarray | None = None  # (3,) m, the LED prior of the last pass
    installation_scatter: np.ndarray | None = None  # (3,) m when it widened the prior
    state: SM.ModelState | None = None  # the sighting model's state after the last pass

    @property
    def history(self) -> tuple[IterationRecord, ...]:
        return tuple(r for p in self.passes for r in p.records)


def _removed(data, used, residuals, reasons) -> tuple[RemovedSighting, ...]:
    out = []
    for n in np.flatnonzero(~used):
        out.append(
            RemovedSighting(
                int(data.sighting_ids[n]),
                int(data.pose_ids[data.pose_index[n]]),
                int(data.led_id[n]),
                int(data.view[n]),
                (
                    float(residuals[n, 0] / data.sigma[n, 0]),
                    float(residuals[n, 1] / data.sigma[n, 1]),
                ),
                str(reasons[n]) or "left out",
                int(n),
            )
        )
    return tuple(out)


def bundle_adjust(
    data: CampaignData,
    options: CalibrationOptions,
    progress: Progress | None,
    t_start: float,
    runtime: dict[str, float],
) -> BundleAdjustment:
    """Stages 1-4: gate, then solve passes with rejection and re-admission (timings into
    ``runtime``). Raises ``CalibrationFailed``."""
    cameras = view_cameras(data.head)
    N = data.n_sightings
    t0 = time.perf_counter()
    gate = initial_gate(data, options.led_prior_sigma_m, options.gate_sigma)
    runtime["gate"] = time.perf_counter() - t0
    reasons = np.full(N, "", dtype=object)
    for n in np.flatnonzero(gate.bad):
        reasons[n] = gate.reason(int(n))
    model = SM.SightingModel.from_options(options)
    T_est = G.initial_bar_translations(data) if options.bar == "constrained" else {}
    state = SolveState(
        gate.R.copy(),
        gate.t.copy(),
        data.nominal_leds.copy(),
        T_est,
        ~gate.bad,
        np.zeros(N, dtype=bool),
        reasons,
        {},
        prior_sigma=np.full(3, float(options.led_prior_sigma_m)),
        mstate=SM.initial_state(data, model),
    )
    ever_out = gate.bad.copy()
    rejecting = bool(options.reject_sigma)
    passes: list[PassResult] = []
    settled = False
    graph = seen = result = None
    robust = options.robust
    n_rescaled = 0
    if not model.is_default:  # a model beyond point LEDs starts from the point-LED solution
        t0 = time.perf_counter()
        warm_options = options
        if model.refine_head:
            warm_options = dataclasses.replace(
                options,
                robust_max_iterations=min(
                    options.robust_max_iterations, options.head_warm_start_max_iterations
                ),
            )
        warm, _, seen = solve_pass(
            data, warm_options, cameras, state, 0, robust, t_start, progress, SM.SightingModel()
        )
        passes.append(warm)
        _take_poses_leds(state, warm.values, data, seen)
        runtime["warm_start_point_leds"] = time.perf_counter() - t0
        if model.refine_head and robust != "none" and options.head_widen_first_pass:
            robust = _head_first_kernel(data, state, robust, progress)
    for n_pass in range(options.max_passes):
        t0 = time.perf_counter()
        result, graph, seen = solve_pass(
            data, options, cameras, state, n_pass, robust, t_start, progress, model
        )
        runtime[f"solve_{n_pass}"] = time.perf_counter() - t0
        passes.append(result)
        res, depth = _take_pass(state, result.values, data, seen, model)
        if not rejecting:
            settled = True
            break
        # LEDs none of whose sightings were in the pass have no estimate: place them where the
        # solved poses see them (with their prior) before asking whether their sightings fit
        state.leds = refit_unseen_leds(data, state, seen, state.prior_sigma)
        res, depth = SM.state_residuals(data, state.mstate, state.R, state.t, state.leds)
        rev = review_sightings(data, res, depth, state.used, state.excluded, options.reject_sigma)
        spread_used = robust_spread(rev.whitened[state.used])
        widen = spread_used > max(KERNEL_RESCALE_SPREAD, 1.1 * state.kernel_scale)
        if robust != "none" and widen and n_rescaled < MAX_KERNEL_RESCALES:
            n_rescaled += 1
            # the whitened residuals are wider than N(0, 1): a kernel at k sigma would treat the
            # body of the distribution as outliers; solve robustly again, the kernel widened
            state.kernel_scale = spread_used
            if progress:
                progress(
                    f"after pass {n_pass}: whitened residuals {spread_used:.2f} x wider than "
                    "their sigmas: the robust pass again with the kernel widened as much",
                    0,
                    0.0,
                )
            continue
        if robust == "none" and np.array_equal(rev.used, state.used):
            settled = True
            break
        robust = "none"
        if n_pass + 1 == options.max_passes:
            break
        left = state.used & ~rev.used
        back = ~state.used & rev.used
        for n in np.flatnonzero(left):
            if depth[n] < MIN_DEPTH_M:
                state.reasons[n] = f"LED {depth[n]:.3g} m from the camera plane (pass {n_pass})"
            else:
                state.reasons[n] = (
                    f"whitened residual {np.max(np.abs(rev.whitened[n])):.1f} > "
                    f"{rev.threshold:.3g} sigma (pass {n_pass})"
                )
        state.reasons[back] = ""
        ever_out |= left
        state.used = rev.used
        if progress:
            progress(
                f"after pass {n_pass}: {int(left.sum())} sightings out, {int(back.sum())} back "
                f"in (threshold {rev.threshold:.3g} sigma)",
                0,
                0.0,
            )
    widened = None
    if options.led_prior_from_data:
        scatter = installation_scatter(data, state.leds, poses_per_led(data, state.used))
        if scatter is not None and np.any(scatter > INSTALL_WIDEN * state.prior_sigma):
            widened = scatter
            state.prior_sigma = np.maximum(state.prior_sigma, scatter)
            if progress:
                progress(
                    "the LEDs scatter about the nominal map by "
                    f"{'/'.join(f'{1e3 * x:.2f}' for x in scatter)} mm (x/y/z), more than the "
                    "prior: solving again with that prior",
                    0,
                    0.0,
                )
            t0 = time.perf_counter()
            result, graph, seen = solve_pass(
                data, options, cameras, state, len(passes), "none", t_start, progress, model
            )
            runtime[f"solve_{len(passes)}"] = time.perf_counter() - t0
            passes.append(result)
            res, depth = _take_pass(state, result.values, data, seen, model)
    used = state.used.copy()
    return BundleAdjustment(
        graph,
        result.values,
        state.R,
        state.t,
        state.leds,
        seen,
        {k: np.asarray(v) for k, v in state.T_est.items()},
        res,
        depth,
        used,
        _removed(data, used, res, state.reasons),
        tuple(passes),
        dict(state.flags),
        gate,
        int(np.count_nonzero(ever_out & used)),
        int(np.count_nonzero(state.excluded)),
        settled,
        state.prior_sigma.copy(),
        widened,
        state.mstate,
    )


def _head_first_kernel(
    data: CampaignData, state: SolveState, robust: str, progress: Progress | None
) -> str:
    """The kernel of the first joint pass of a refined head, from the point-LED warm start's
    whitened residuals (through the head the campaign came with). When their robust spread is
    above ``KERNEL_RESCALE_SPREAD`` the head does not fit the campaign (it changed): the
    residuals are large because of it, not because they are outliers, and a kernel at a few
    sigma would hold them all in its redescending tail (the solver then crawls: tens of
    iterations). The pass is then solved with a Huber kernel (convex: every sighting keeps
    pulling, a gross outlier only linearly) at the threshold times that spread
    (``state.kernel_scale``); the plain passes that follow reject and re-admit as usual.
    Otherwise ``robust`` unchanged."""
    res, _ = SM.state_residuals(data, state.mstate, state.R, state.t, state.leds)
    spread = robust_spread(res[state.used] / data.sigma[state.used])
    if spread <= KERNEL_RESCALE_SPREAD:
        return robust
    state.kernel_scale = spread
    if progress:
        progress(
            f"point-LED warm start: whitened residuals {spread:.2f} x wider than their sigmas "
            "(the head does not fit): the first joint pass with a Huber kernel widened as much",
            0,
            0.0,
        )
    return "huber"


def _take_poses_leds(state: SolveState, values: gtsam.Values, data: CampaignData, seen) -> None:
    """Poses, LEDs and bar translations of a pass's solution into ``state``."""
    state.R, state.t, state.leds = _extract(values, data, seen, state.R, state.t, state.leds)
    state.T_est = {k: values.atPoint3(keys.T(*k)) for k in state.T_est}


def _take_pass(state: SolveState, values: gtsam.Values, data: CampaignData, seen, model):
    """A pass's solution into ``state`` (poses, LEDs, bar translations, sighting model); returns
    the residuals and depths of every sighting at it."""
    _take_poses_leds(state, values, data, seen)
    state.mstate = SM.read_model_state(values, model, state.mstate, seen, data.head)
    return SM.state_residuals(data, state.mstate, state.R, state.t, state.leds)


def refit_point_leds(
    data: CampaignData,
    options: CalibrationOptions,
    ba: BundleAdjustment,
    t_start: float,
    progress: Progress | None,
) -> PassResult:
    """The same used sightings solved again with point LEDs (the head refined or held as in
    ``ba``), warm-started at ``ba``'s solution, as its last pass was (plain least squares, its
    LED prior): the null model of the likelihood-ratio test (``led_model``)."""
    point = dataclasses.replace(SM.SightingModel.from_options(options), led_model="point")
    robust = "none" if options.reject_sigma else options.robust
    graph, seen = build_graph(
        data, options, view_cameras(data.head), ba.used, robust, 1.0, ba.prior_sigma, point,
        ba.state,
    )  # fmt: skip
    values = G.initial_values(data, seen, ba.R, ba.t, ba.leds, ba.bar_translations)
    SM.insert_model_values(values, point, ba.state, seen)
    return iterate(graph, values, options, len(ba.passes), t_start, progress)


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
        plain = options.robust == "none" or bool(options.reject_sigma)  # the last pass's kernel
        if info is not None and not options.refine_head and plain:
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


# -- 5. covariances and flags ---------------------------------------------------------------------
@dataclass(frozen=True)
class Covariances:
    """(n, 3, 3) LED covariances in the solver's gauge (m²; the prior's where unseen) and the
    Schur information they came from (None with ``covariance='gtsam'`` or ``'none'``)."""

    cov: np.ndarray
    info: LedInformation | None


def led_covariances(
    ba: BundleAdjustment, data: CampaignData, options: CalibrationOptions
) -> Covariances:
    """Stage 5: marginal covariance of every seen LED (``options.covariance``). Raises
    ``CalibrationFailed`` when the information matrix is singular."""
    prior = ba.prior_sigma if ba.prior_sigma is not None else np.full(3, options.led_prior_sigma_m)
    cov = np.tile(np.diag(np.asarray(prior) ** 2), (data.n_leds, 1, 1))
    info = None
    try:
        if options.covariance == "schur" and len(ba.seen):
            info = led_information(ba.graph, ba.values)
            cov[info.seen] = info.marginals()
        elif options.covariance == "gtsam" and len(ba.seen):
            cov[ba.seen] = led_covariances_gtsam(ba.graph, ba.values, ba.seen)
    except (np.linalg.LinAlgError, RuntimeError) as exc:
        raise CalibrationFailed(
            f"the covariances could not be computed (singular information: {exc})", ba.history
        ) from None
    return Covariances(cov, info)


def shape_members(seen: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """(n,) bool: the LEDs whose best rigid fit (equal weights) defines the map's *shape*: the
    seen LEDs whose largest marginal sigma (``cov`` (n, 3, 3), solver frame) is at most
    ``SHAPE_SIGMA_RATIO`` times the median over the seen ones. An LED that one, two or three
    poses barely determine has mm-sized errors (its depth rests on its prior); in the fit they
    would move the reference of every other LED by more than those LEDs' own sigmas. Every seen
    LED when fewer than 10 qualify."""
    seen = np.asarray(seen, dtype=bool)
    smax = np.sqrt(np.max(np.einsum("nii->ni", cov), axis=1))
    good = seen & (smax <= SHAPE_SIGMA_RATIO * np.median(smax[seen])) if seen.any() else seen
    return good if np.count_nonzero(good) >= 10 else seen


def poses_per_led(data: CampaignData, used: np.ndarray) -> np.ndarray:
    """(n,) distinct poses with a used sighting of each LED."""
    pairs = np.unique(np.stack([data.led_id[used], data.pose_index[used]], axis=1), axis=0)
    if not len(pairs):
        return np.zeros(data.n_leds, dtype=np.int64)
    return np.bincount(pairs[:, 0], minlength=data.n_leds)


def flag_leds(
    data: CampaignData,
    used: np.ndarray,
    led_seen: np.ndarray,
    cov: np.ndarray,
    options: CalibrationOptions,
    flags: dict[int, str],
) -> dict[int, str]:
    """{LED id: why} of the LEDs to distrust (sorted), added to ``flags`` (the solver's): unseen,
    seen from fewer than ``min_poses_per_led`` poses, or 1-sigma above ``flag_sigma_m`` (not
    tested without covariances: the σ is then the prior)."""
    flags = dict(flags)
    n_poses_per_led = poses_per_led(data, used)
    for j in range(data.n_leds):
        if j in flags:
            continue
        if not led_seen[j]:
            flags[j] = "unseen: nominal position and prior sigma"
        elif n_poses_per_led[j] < options.min_poses_per_led:
            flags[j] = f"seen from {n_poses_per_led[j]} pose(s) only: depth held by the prior"
        elif (
            options.covariance != "none" and np.sqrt(np.max(np.diag(cov[j]))) > options.flag_sigma_m
        ):
            flags[j] = (
                f"1-sigma {1e3 * np.sqrt(np.max(np.diag(cov[j]))):.2f} mm above the flag limit"
            )
    return dict(sorted(flags.items()))


# -- 6. scale and world frame ---------------------------------------------------------------------
@dataclass(frozen=True)
class FramedSolution:
    """The solution in the world frame: LEDs (n, 3), poses R (P, 3, 3), t (P, 3); the frame
    (p_W = frame_R^T (p' - frame_o), p' the solver's map scaled by ``scale.eta`` about
    ``scale_centre`` when applied); LED covariances with the frame's and the scale's
    uncertainty (n, 3, 3), after the best rigid fit over the seen LEDs (NaN: unseen or no Schur
    information), and the frame's own (6, 6) (None without Schur information). m, m²."""

    leds: np.ndarray
    R: np.ndarray
    t: np.ndarray
    frame_R: np.ndarray
    frame_o: np.ndarray
    led_cov: np.ndarray
    led_cov_shape: np.ndarray
    frame_cov: np.ndarray | None
    scale: ScaleDecision
    scale_applied: float
    scale_centre: np.ndarray
    shape_members: np.ndarray  # (n,) bool, the LEDs whose rigid fit defines the shape


def _bar_metric(data: CampaignData, R: np.ndarray, t: np.ndarray) -> BarMetric:
    return bar_metric(R, t, data.bar_position, data.station, data.orientation_deg, data.bar_lengths)


def _scale_decision(ba, covs, data, options) -> tuple[ScaleDecision, np.ndarray | None]:
    """(decision, Cov(seen LED, eta) (m, 3) or None) of the solver's solution."""
    metric = _bar_metric(data, ba.R, ba.t)
    eta = metric.scale_factor()
    if options.bar != "free" or eta is None:
        why = "no bar pair" if eta is None else f"not applied: bar mode {options.bar!r}"
        ev = None if eta is None else bar_evidence(metric, 1.0, ba.t, ba.R, covs.info, 0.0)
        return ScaleDecision(eta, False, why, None, {}, ev), None
    var_prop, c_seen = None, None
    if covs.info is not None:
        g = pose_translation_functional(covs.info, ba.R, metric.scale_factor_gradient(ba.t))
        c_seen, var_prop = covs.info.led_cross_pose_functional(g)
    return decide_scale(metric, ba.t, ba.R, covs.info, var_prop, options.bar_play_m), c_seen


def express_in_world_frame(
    ba: BundleAdjustment, covs: Covariances, data: CampaignData, options: CalibrationOptions
) -> FramedSolution:
    """Stage 6 (module docstring)."""
    decision, c_seen = _scale_decision(ba, covs, data, options)
    eta = decision.eta if decision.applied else 1.0
    var_eta = decision.sigma**2 if decision.applied and decision.sigma is not None else 0.0
    info = covs.info
    n = data.n_leds
    seen_mask = np.zeros(n, dtype=bool)
    seen_mask[ba.seen] = True
    cross = None
    if info is not None and decision.applied and c_seen is not None:
        cross = np.zeros((n, 3))
        cross[info.seen] = c_seen
    centre = ba.leds.mean(axis=0) if options.frame == "nominal" else ba.leds[0].copy()
    q = eta * (ba.leds - centre) + centre  # the scaled map, solver frame
    t_q = eta * (ba.t - centre) + centre
    cov_shape = np.full((n, 3, 3), np.nan)
    frame_cov = None
    if options.frame == "nominal":
        Rf, tf = nominal_fit_frame(q, data.nominal_leds)
        frame_R, frame_o = Rf.T, -Rf.T @ tf
        R_out = Rf
    else:
        Rc, o = ceiling_frame(q, data.layout)
        frame_R, frame_o, R_out = Rc, o, Rc.T
    members = shape_members(seen_mask, covs.cov)
    leds_W = (q - frame_o) @ frame_R
    t_W = (t_q - frame_o) @ frame_R
    R_W = np.einsum("ji,njk->nik", frame_R, ba.R)
    if info is None:
        cov_w = eta**2 * np.einsum("ij,njk,lk->nil", R_out, covs.cov, R_out)
    else:
        groups = np.where(seen_mask, -1, data.layout.strip_of(np.arange(n)))
        model = ScaledErrors(info, covs.cov, ba.leds - centre, eta, cross, var_eta, groups)
        shape = aligned_covariance(model, q, members, R_out)
        cov_shape[seen_mask] = shape[seen_mask]
        if options.frame == "nominal":
            everything = np.ones(n, dtype=bool)
            cov_w = aligned_covariance(model, q, everything, R_out)
            frame_cov = fit_motion_covariance(model, q, everything, members, frame_o, R_out)
        else:  # thesis frame: LED 0, first row and column; the scale about LED 0
            cov_w = ceiling_frame_covariance(ba.leds, data.layout, covs.cov, info)
            if cross is not None or var_eta:
                c = np.zeros((n, 3)) if cross is None else cross
                p_c = (ba.leds - ba.leds[0]) @ Rc
                cov_w = scaled_covariance(
                    cov_w, p_c, ceiling_frame_cross(ba.leds, data.layout, c), var_eta, eta
                )
                frame_cov = frame_relative_covariance(
                    ba.leds, data.layout, covs.cov, info, (eta, c[info.seen], var_eta), members
                )
            else:
                frame_cov = frame_relative_covariance(
                    ba.leds, data.layout, covs.cov, info, members=members
                )
    return FramedSolution(
        leds_W,
        R_W,
        t_W,
        frame_R,
        frame_o,
        cov_w,
        cov_shape,
        frame_cov,
        decision,
        eta,
        centre,
        members,
    )


# -- 8. summary -----------------------------------------------------------------------------------
def usability(
    termination: str,
    whitened_rms: float,
    n_removed: int,
    n_sightings: int,
    finite: bool,
    *,
    scale: ScaleDecision | None = None,
    bar_positions: int | None = None,
) -> tuple[bool, tuple[str, ...]]:
    """(usable, reasons): the last pass converged, the whitened residual RMS is at most
    ``WHITENED_RMS_LIMIT`` (the sigmas fit), at most ``REJECTED_FRACTION_LIMIT`` of the
    sightings were left out, every estimate is finite; with the free bar (``scale`` given) the
    scale was plausible enough to apply and ``bar_positions`` >= ``MIN_BAR_POSITIONS``."""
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
        reasons.append(f"{n_removed} sightings left out (> {100 * REJECTED_FRACTION_LIMIT:g} %)")
    if not finite:
        reasons.append("non-finite estimate")
    if scale is not None:
        if scale.eta is None:
            reasons.append("no complete bar pair: the scale is not verified")
        elif not scale.applied:
            reasons.append(f"bar scale {scale.reason}")
    if bar_positions is not None and bar_positions < MIN_BAR_POSITIONS:
        reasons.append(
            f"{bar_positions} bar position(s) with a complete station pair (at least "
            f"{MIN_BAR_POSITIONS} needed to verify the scale)"
        )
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
    runtime: dict[str, float],
) -> CalibrationSummary:
    """Stage 8: what happened and whether the result can be used."""
    used = ba.used
    whitened = residuals[used] / data.sigma[used] if np.any(used) else np.zeros((0, 2))
    w_rms = float(np.sqrt(np.mean(whitened**2))) if whitened.size else float("nan")
    finite = bool(np.all(np.isfinite(final.leds)) and np.all(np.isfinite(final.led_cov)))
    terminations = [p.termination for p in ba.passes]
    n_positions = len(set(bar_final.bar_position.tolist())) if bar_final.n_pairs else 0
    usable, reasons = usability(
        terminations[-1],
        w_rms,
        len(ba.removed),
        data.n_sightings,
        finite,
        scale=final.scale if options.bar == "free" else None,
        bar_positions=n_positions if options.bar != "off" else None,
    )
    history = ba.history
    termination = "; ".join(terminations)
    if not ba.settled:
        termination += f"; the used set still changed after {len(ba.passes)} passes"
    gate_out = 0
    if ba.gate is not None:
        gate_out = int(np.count_nonzero(ba.gate.bad & ~used))
    return CalibrationSummary(
        usable=usable,
        reasons=reasons,
        bar=options.bar,
        optimizer=options.optimizer,
        gauge=options.gauge,
        initial_error=float(history[0].error),
        final_error=float(history[-1].error),
        iterations=sum(1 for r in history if r.iteration > 0),
        termination=termination,
        n_sightings=data.n_sightings,
        n_used=int(used.sum()),
        n_removed=len(ba.removed),
        n_leds=data.n_leds,
        n_leds_seen=int(led_seen.sum()),
        n_flagged=n_flagged,
        whitened_rms=w_rms,
        bar_scale=final.scale.eta,
        bar_scale_applied=bool(final.scale.applied),
        bar_max_m=bar_final.max_m(),
        bar_rms_m=bar_final.rms_m(),
        bar_max_initial_m=bar_initial.max_m(),
        runtime_s=runtime,
        frame=options.frame,
        n_gated=gate_out,
        n_readmitted=ba.n_readmitted,
        n_recovered=ba.n_recovered,
        n_passes=len(ba.passes),
        bar_scale_reason=final.scale.reason,
        bar_positions=n_positions,
        led_prior_sigma_m=None if ba.prior_sigma is None else tuple(map(float, ba.prior_sigma)),
        led_prior_widened=ba.installation_scatter is not None,
    )


# -- all stages -----------------------------------------------------------------------------------
def calibrate(
    data: CampaignData,
    options: CalibrationOptions | None = None,
    progress: Progress | None = None,
) -> CalibrationResult:
    """Calibrate the ceiling of ``data`` (see module docstring). ``progress(stage, it, cost)``
    is called after every iteration. Raises ``CalibrationFailed`` (the reason, the costs so
    far) when the solve cannot go on.

    With a non-point LED model and ``options.led_model_select``, the model is kept only when
    its likelihood-ratio test fires; otherwise the result is the point-LED calibration of the
    same data, with the fitted model's coefficient and test in ``led_selection``
    (``led_model.LedModelSelection``)."""
    options = options or CalibrationOptions()
    result = _calibrate(data, options, progress)
    if options.led_model == "point" or not options.led_model_select:
        return result
    lr = (result.led_tests or {}).get("likelihood_ratio")
    if lr is None:
        return result
    seen = result.led_seen & (result.led_groups >= 0)
    k = result.led_k[seen] if result.led_k is not None else np.zeros(0)
    ks = result.led_k_sigma[seen] if result.led_k_sigma is not None else np.zeros(0)
    med = float(np.median(k)) if k.size else None
    smed = float(np.nanmedian(ks)) if ks.size and np.any(np.isfinite(ks)) else None
    if lr.fires:
        sel = LedModelSelection(options.led_model, options.led_model, med, smed, lr)
        return dataclasses.replace(result, led_selection=sel)
    sel = LedModelSelection(options.led_model, "point", med, smed, lr)
    point = _calibrate(data, dataclasses.replace(options, led_model="point"), progress)
    runtime = dict(point.summary.runtime_s)
    fit_s = float(result.summary.runtime_s.get("total", 0.0))
    runtime["led_model_fit"] = fit_s
    runtime["total"] = runtime.get("total", 0.0) + fit_s
    tests = {**(point.led_tests or {}), "likelihood_ratio": lr}
    return dataclasses.replace(
        point,
        options=options,
        summary=dataclasses.replace(point.summary, runtime_s=runtime),
        led_tests=tests,
        led_selection=sel,
    )


def _calibrate(
    data: CampaignData, options: CalibrationOptions, progress: Progress | None
) -> CalibrationResult:
    """``calibrate`` with the LED model of ``options`` as it is (no model selection)."""
    from hiball_graph.calibration.prediction import predict_pose_errors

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
    final = express_in_world_frame(ba, covs, data, options)
    runtime["frame_covariance"] = time.perf_counter() - t0
    bar_final = _bar_metric(data, final.R, final.t)
    evidence = final.scale.evidence
    if final.scale.eta is not None:
        evidence = bar_evidence(
            _bar_metric(data, ba.R, ba.t),
            final.scale_applied,
            ba.t,
            ba.R,
            covs.info,
            options.bar_play_m,
        )
    t0 = time.perf_counter()
    prediction = None
    if options.predict_poses and covs.info is not None:
        prediction = predict_pose_errors(data, options, ba, covs, final)
    runtime["prediction"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    tests = led_tests(data, options, ba, covs.info, t_start, progress)
    runtime["led_tests"] = time.perf_counter() - t0
    state = ba.state.scaled(final.scale_applied)
    k_sigma = _coefficient_sigmas(ba.state, covs.info)
    change = None
    R_out = final.R
    if options.refine_head:
        # the refined head's body frame put back on the goniometer head's (``head_refinement``)
        prior = SM.SightingModel.from_options(options).head_prior
        fix = head_frame_fix(data.head, state.head, prior.diagonal(data.head))
        state = dataclasses.replace(state, head=rotate_head_frame(state.head, fix.Q))
        R_out = final.R @ fix.Q.T
        change = head_change(
            data.head,
            state.head,
            head_covariance(covs.info),
            prior,
            options.head_test_alpha,
            projection=fix.A,
        )
        change = dataclasses.replace(change, frame_rotation_rad=fix.w)
    runtime["total"] = time.perf_counter() - t_start

    summary = summarize(
        data, options, ba, residuals, final, led_seen, len(flags), bar_initial, bar_final, runtime
    )
    return CalibrationResult(
        options=options,
        summary=summary,
        leds=final.leds,
        led_cov=final.led_cov,
        led_cov_shape=final.led_cov_shape,
        led_seen=led_seen,
        led_flags=flags,
        R=R_out,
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
        scale=final.scale_applied,
        scale_sigma=final.scale.sigma if final.scale.applied else None,
        frame_cov=final.frame_cov,
        residuals_all=ba.residuals,
        depth=ba.depth,
        led_n_poses=poses_per_led(data, ba.used),
        scale_parts=dict(final.scale.var_parts),
        bar_evidence=evidence,
        prediction=prediction,
        shape_members=final.shape_members,
        led_k=state.led_k,
        led_k_sigma=None
        if k_sigma is None
        else np.where(state.groups >= 0, k_sigma[np.maximum(state.groups, 0)], np.nan)
        * final.scale_applied,
        led_groups=state.groups if options.led_model != "point" else None,
        led_tests=tests,
        head=state.head if options.refine_head else None,
        head_change=change,
    )
