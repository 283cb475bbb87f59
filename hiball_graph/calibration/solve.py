"""Ceiling calibration by bundle adjustment (docs/system.md: calibration, thesis §4.1-4.2, §5.2).

``calibrate(data, options)`` estimates every LED position (and every head pose) of a static
campaign:

1. Graph (``graph``): one projection factor per averaged sighting, a prior per LED at its nominal
   position (σ = 12.7 mm / 3 by default), rotation and translation priors at each initial pose,
   and with ``bar="constrained"`` the thesis's eq. 4.26 (station poses tied by shared pure
   translations T(k), plus the known station distances). ``bar="free"`` (default, thesis §5.2):
   every pose is free and the bar only sets the final scale η and validates; ``bar="off"``: the
   bar is not used at all (its metric is still reported).
2. Gauge: ``"led-priors"`` (default): the LED priors define position, orientation and scale;
   ``"first-pose"``: the thesis's choice, the first pose held at its initial guess.
3. Solver: Powell's Dog-Leg (``gtsam.DoglegOptimizer``, initial trust region Δ0 = 1, thesis
   §4.1.1) or Levenberg-Marquardt, iterated by hand to record the cost of every iteration.
   GTSAM's cost is ½ Σ ‖whitened residual‖². An indeterminate system (GTSAM names the symbol in
   its RuntimeError) gets a prior on that variable and the solve is retried; the variable is
   flagged.
4. Rejection: sightings whose whitened residual exceeds ``reject_sigma`` on either axis are
   removed and the problem is solved again (warm start); every removal is listed. When the
   whitened residuals are wider than N(0, 1) (robust spread 1.4826·median|w| > 1) the threshold
   is ``reject_sigma`` times that spread, so a model that does not fit is reported, not gutted.
5. Frame and scale: the map is expressed in its own ceiling frame (docs/system.md: frames,
   ``ceiling.express_in_ceiling_frame``), poses with it; with ``bar="free"`` the map and the
   pose translations are multiplied by η = mean(known / estimated station distance) about the
   frame origin (LED 0).
6. Covariances: 3x3 marginal per LED (``covariance``), in the solver's gauge, then expressed in
   the ceiling frame *with* the frame definition's own uncertainty (LED 0, first row and column;
   ``frame``), and, with the free bar, scaled by η with η's own uncertainty propagated (η is an
   estimate from the pose distances, correlated with the map). ``led_cov_shape``: the same after
   the best rigid fit (the map's shape, free of the frame definition). ``frame_cov``: the frame's
   own uncertainty. LEDs without a sighting keep the nominal position and the prior σ.

The estimator reads only ``CampaignData``: never the simulator, never truth.
"""

from __future__ import annotations

import math
import re
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import gtsam
import numpy as np

from hiball_graph import keys
from hiball_graph.calibration import graph as G
from hiball_graph.calibration.covariance import METHODS, led_covariances_gtsam, led_information
from hiball_graph.calibration.frame import (
    ceiling_frame_covariance,
    ceiling_frame_cross,
    frame_relative_covariance,
    pose_translation_functional,
    rigid_aligned_covariance,
    rigid_aligned_cross,
    scaled_covariance,
)
from hiball_graph.calibration.metrics import (
    BarMetric,
    bar_metric,
    scale_factor_gradient,
    sighting_residuals,
)
from hiball_graph.calibration.problem import CampaignData
from hiball_graph.ceiling import ceiling_frame
from hiball_graph.factors.priors import LED_PRIOR_SIGMA_M, led_prior, pose_prior
from hiball_graph.factors.projection import ROBUST_KINDS, view_cameras

BAR_MODES = ("free", "constrained", "off")
OPTIMIZERS = ("dogleg", "lm")
GAUGES = ("led-priors", "first-pose")

Progress = Callable[[str, int, float], None]


@dataclass(frozen=True)
class CalibrationOptions:
    """Settings of ``calibrate`` (defaults: docs/system.md: calibration, thesis §4.1, §5.2)."""

    bar: str = "free"
    optimizer: str = "dogleg"
    robust: str = "none"
    robust_threshold: float = 3.0  # kernel parameter, in sigma
    reject_sigma: float | None = 4.0  # None or 0: no rejection pass
    gauge: str = "led-priors"
    led_prior_sigma_m: float = LED_PRIOR_SIGMA_M  # 12.7 mm taken as 3 sigma
    pose_prior_sigma_rot_rad: float = math.radians(2.0)
    pose_prior_sigma_trans_m: float = 0.02
    bar_sigma_rot_rad: float = 1e-6  # constrained bar: 1e-6 makes eq. 4.26 a hard constraint
    bar_sigma_trans_m: float = 1e-6
    bar_range_sigma_m: float | None = 1e-6  # constrained bar: known lengths (None: not used)
    max_iterations: int = 100
    relative_tolerance: float = 1e-8
    absolute_tolerance: float = 1e-9
    delta_initial: float = 1.0  # Dog-Leg initial trust region (thesis: 1)
    covariance: str = "schur"  # "schur", "gtsam" or "none"
    min_poses_per_led: int = 2  # LEDs seen from fewer distinct poses are flagged
    flag_sigma_m: float = 0.5e-3  # LEDs with a larger 1-sigma (any axis) are flagged
    max_indeterminate_retries: int = 20

    def __post_init__(self) -> None:
        checks = (
            ("bar", BAR_MODES),
            ("optimizer", OPTIMIZERS),
            ("robust", ROBUST_KINDS),
            ("gauge", GAUGES),
            ("covariance", (*METHODS, "none")),
        )
        for name, allowed in checks:
            if getattr(self, name) not in allowed:
                raise ValueError(
                    f"CalibrationOptions.{name}: {getattr(self, name)!r} not in {allowed}"
                )
        positive = (
            "robust_threshold",
            "led_prior_sigma_m",
            "pose_prior_sigma_rot_rad",
            "pose_prior_sigma_trans_m",
            "bar_sigma_rot_rad",
            "bar_sigma_trans_m",
            "delta_initial",
            "flag_sigma_m",
        )
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"CalibrationOptions.{name} must be > 0")
        if self.reject_sigma is not None and self.reject_sigma < 0:
            raise ValueError("CalibrationOptions.reject_sigma must be >= 0 (0: no rejection)")
        if self.max_iterations < 1:
            raise ValueError("CalibrationOptions.max_iterations must be >= 1")


@dataclass(frozen=True)
class IterationRecord:
    """Cost after one optimizer iteration (iteration 0: the starting cost of that pass)."""

    solve_pass: int  # 0 first solve, 1 after rejection, ...
    iteration: int
    error: float  # GTSAM cost ½ Σ ‖whitened‖²
    elapsed_s: float


@dataclass(frozen=True)
class RemovedSighting:
    sighting_id: int
    pose_id: int
    led_id: int
    view: int
    whitened: tuple[float, float]
    reason: str


@dataclass(frozen=True)
class CalibrationSummary:
    """What happened and whether the result can be used (``usable``, ``reasons``)."""

    usable: bool
    reasons: tuple[str, ...]
    bar: str
    optimizer: str
    gauge: str
    initial_error: float
    final_error: float
    iterations: int  # over all passes
    termination: str
    n_sightings: int
    n_used: int
    n_removed: int
    n_leds: int
    n_leds_seen: int
    n_flagged: int
    whitened_rms: float  # RMS of the whitened residuals of the used sightings (1 if consistent)
    bar_scale: float | None  # eta from the bar (before it is applied)
    bar_scale_applied: bool
    bar_max_m: float | None  # after calibration (and scaling)
    bar_rms_m: float | None
    bar_max_initial_m: float | None  # with the initial poses
    runtime_s: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class CalibrationResult:
    """Calibrated map and poses in the ceiling frame (docs/system.md: frames), with diagnostics."""

    options: CalibrationOptions
    summary: CalibrationSummary
    leds: np.ndarray  # (n, 3) m
    led_cov: np.ndarray  # (n, 3, 3) m², in the ceiling frame (its definition's uncertainty in)
    led_cov_shape: np.ndarray  # (n, 3, 3) m², relative to the best rigid fit (NaN: not seen)
    led_seen: np.ndarray  # (n,) bool: had at least one used sighting
    led_flags: dict[int, str]  # LED id -> why it is flagged
    R: np.ndarray  # (P, 3, 3) world_from_head
    t: np.ndarray  # (P, 3)
    bar_translations: dict[int, np.ndarray]  # constrained bar: T(k), station-0 head frame
    residuals: np.ndarray  # (N, 2) normalized units, at the solution (NaN: never used)
    used: np.ndarray  # (N,) bool
    removed: tuple[RemovedSighting, ...]
    history: tuple[IterationRecord, ...]
    bar_initial: BarMetric
    bar_final: BarMetric
    frame_R: np.ndarray  # ceiling frame of the solution: p_W = frame_R^T (p - frame_o), then ·eta
    frame_o: np.ndarray
    scale: float  # eta applied (1 if none)
    scale_sigma: float | None = None  # 1-sigma of eta (free bar with covariances), propagated
    frame_cov: np.ndarray | None = None  # (6, 6) frame vs shape [origin m, axes rad] (frame.py)

    @property
    def led_sigma_shape(self) -> np.ndarray:
        """(n, 3) 1-sigma per axis relative to the best rigid fit (m): the map's shape, free of
        the frame definition; LEDs without a sighting get their ceiling-frame sigma (prior)."""
        d = np.einsum("nii->ni", self.led_cov_shape)
        d = np.where(np.isfinite(d), d, np.einsum("nii->ni", self.led_cov))
        return np.sqrt(np.maximum(d, 0.0))

    @property
    def frame_sigma(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(origin 1-sigma (3,) m, axes 1-sigma (3,) rad) of the ceiling frame's definition
        (LED 0, first row, first column) relative to the map's shape, on the ceiling axes
        (``frame.frame_relative_covariance``); None without covariances."""
        if self.frame_cov is None:
            return None
        s = np.sqrt(np.maximum(np.diag(self.frame_cov), 0.0))
        return s[:3], s[3:]

    @property
    def led_sigma(self) -> np.ndarray:
        """(n, 3) 1-sigma per axis, m."""
        return np.sqrt(np.maximum(np.einsum("nii->ni", self.led_cov), 0.0))


_SYMBOL_RE = re.compile(r"Symbol:\s*([A-Za-z])(\d+)")


def indeterminate_key(message: str) -> int | None:
    """The key GTSAM names in an indeterminate-system error message, if any."""
    m = _SYMBOL_RE.search(message)
    return gtsam.symbol(m.group(1), int(m.group(2))) if m else None


def _optimizer(graph, values, options: CalibrationOptions):
    if options.optimizer == "dogleg":
        params = gtsam.DoglegParams()
        params.setDeltaInitial(options.delta_initial)
    else:
        params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(options.relative_tolerance)
    params.setAbsoluteErrorTol(options.absolute_tolerance)
    params.setMaxIterations(options.max_iterations)
    if options.optimizer == "dogleg":
        return gtsam.DoglegOptimizer(graph, values, params)
    return gtsam.LevenbergMarquardtOptimizer(graph, values, params)


def _iterate(graph, values, options, solve_pass, t0, progress) -> tuple[gtsam.Values, list, str]:
    """Run the optimizer one iteration at a time; returns (values, records, termination)."""
    opt = _optimizer(graph, values, options)
    err = graph.error(values)
    records = [IterationRecord(solve_pass, 0, err, time.perf_counter() - t0)]
    if progress:
        progress(f"solve {solve_pass}", 0, err)
    termination = f"maximum iterations ({options.max_iterations})"
    for it in range(1, options.max_iterations + 1):
        opt.iterate()
        new = opt.error()
        records.append(IterationRecord(solve_pass, it, new, time.perf_counter() - t0))
        if progress:
            progress(f"solve {solve_pass}", it, new)
        if new > err * (1 + 1e-12):
            termination = "cost increased: stopped"
            break
        if gtsam.checkConvergence(
            options.relative_tolerance, options.absolute_tolerance, 0.0, err, new
        ):
            termination = "converged (relative or absolute cost decrease below tolerance)"
            err = new
            break
        err = new
    return opt.values(), records, termination


def _solve_with_recovery(
    graph, values, data, options, solve_pass, t0, progress, flags, extra
) -> tuple[gtsam.Values, list, str]:
    """``_iterate``, adding a prior to whatever variable GTSAM reports as indeterminate."""
    for _ in range(options.max_indeterminate_retries + 1):
        try:
            return _iterate(graph, values, options, solve_pass, t0, progress)
        except RuntimeError as exc:
            key = indeterminate_key(str(exc))
            if key is None:
                raise
            kind, index = keys.parse(key)
            if kind == "led":
                sigma = min(options.led_prior_sigma_m, LED_PRIOR_SIGMA_M)
                f = led_prior(key, data.nominal_leds[index], sigma)
                graph.add(f)
                extra.add(f)
                flags[index] = "indeterminate: held by an added prior at the nominal position"
            elif kind == "pose":
                for f in pose_prior(
                    key,
                    G.to_pose3(data.initial_R[index], data.initial_t[index]),
                    options.pose_prior_sigma_rot_rad / 10,
                    options.pose_prior_sigma_trans_m / 10,
                ):
                    graph.add(f)
                    extra.add(f)
            elif kind == "bar":
                f = gtsam.PriorFactorPoint3(
                    key, values.atPoint3(key), gtsam.noiseModel.Isotropic.Sigma(3, 1e-3)
                )
                graph.add(f)
                extra.add(f)
            else:
                raise
            if progress:
                progress(f"indeterminate {keys.describe(key)}: prior added, retrying", 0, 0.0)
    raise RuntimeError("calibration: too many indeterminate variables (see the flagged LEDs)")


def _extract(values, data, led_ids, R_prev, t_prev, leds_prev):
    R = R_prev.copy()
    t = t_prev.copy()
    leds = leds_prev.copy()
    for i in range(data.n_poses):
        p = values.atPose3(keys.X(i))
        R[i] = p.rotation().matrix()
        t[i] = p.translation()
    for j in led_ids:
        leds[int(j)] = values.atPoint3(keys.L(int(j)))
    return R, t, leds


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
    cameras = view_cameras(data.head)
    used = np.ones(data.n_sightings, dtype=bool)
    flags: dict[int, str] = {}
    extra = gtsam.NonlinearFactorGraph()
    T_init = G.initial_bar_translations(data) if options.bar == "constrained" else {}
    R, t, leds = data.initial_R.copy(), data.initial_t.copy(), data.nominal_leds.copy()
    T_est = dict(T_init)
    history: list[IterationRecord] = []
    removed: list[RemovedSighting] = []
    terminations = []
    initial_error = None

    def build(used_mask):
        seen = np.unique(data.led_id[used_mask])
        g = G.sighting_factors(data, cameras, used_mask, options.robust, options.robust_threshold)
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
        for f in range(extra.size()):
            if all(values_keys_ok(k, seen) for k in extra.at(f).keys()):
                g.add(extra.at(f))
        return g, seen

    def values_keys_ok(key, seen):
        kind, idx = keys.parse(key)
        return kind != "led" or idx in set(seen.tolist())

    solve_pass = 0
    while True:
        t0 = time.perf_counter()
        graph, seen = build(used)
        values = G.initial_values(data, seen, R, t, leds, T_est)
        runtime[f"build_{solve_pass}"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        values, records, termination = _solve_with_recovery(
            graph, values, data, options, solve_pass, t_start, progress, flags, extra
        )
        runtime[f"optimize_{solve_pass}"] = time.perf_counter() - t0
        if initial_error is None:
            initial_error = records[0].error
        history.extend(records)
        terminations.append(termination)
        R, t, leds = _extract(values, data, seen, R, t, leds)
        for k in T_est:
            T_est[k] = values.atPoint3(keys.T(k))
        res, depth = sighting_residuals(data, R, t, leds)
        if not options.reject_sigma or solve_pass >= 1:
            break
        w = np.abs(res / data.sigma)
        # the threshold is reject_sigma sigmas, or as many robust standard deviations of the
        # whitened residuals when they are wider than N(0, 1) (a model that does not fit, e.g.
        # the constrained bar on a real bar, must not lose most of its sightings)
        spread = 1.4826 * float(np.median(w[used])) if np.any(used) else 1.0
        threshold = options.reject_sigma * max(1.0, spread)
        bad = used & ((np.max(w, axis=1) > threshold) | (depth <= 0))
        if not np.any(bad):
            break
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
                    (float(res[n, 0] / data.sigma[n, 0]), float(res[n, 1] / data.sigma[n, 1])),
                    reason,
                )
            )
        used &= ~bad
        solve_pass += 1
    final_error = history[-1].error
    residuals = np.where(used[:, None], res, np.nan) if data.n_sightings else res

    # covariances in the solver's gauge
    t0 = time.perf_counter()
    cov = np.tile(np.eye(3) * options.led_prior_sigma_m**2, (data.n_leds, 1, 1))
    info = None
    if options.covariance == "schur" and len(seen):
        info = led_information(graph, values)
        cov[info.seen] = info.marginals()
    elif options.covariance == "gtsam" and len(seen):
        cov[seen] = led_covariances_gtsam(graph, values, seen)
    runtime["covariance"] = time.perf_counter() - t0

    # flags
    led_seen = np.zeros(data.n_leds, dtype=bool)
    led_seen[seen] = True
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

    # ceiling frame, then the bar scale about its origin
    bar_initial = bar_metric(data, data.initial_t)
    Rc, o = ceiling_frame(leds, data.layout)
    leds_c = (leds - o) @ Rc
    R_c = np.einsum("ji,njk->nik", Rc, R)
    t_c = (t - o) @ Rc
    t0 = time.perf_counter()
    cov_c = ceiling_frame_covariance(leds, data.layout, cov, info)
    frame_cov = None if info is None else frame_relative_covariance(leds, data.layout, cov, info)
    cov_shape = np.full((data.n_leds, 3, 3), np.nan)
    if info is not None:
        cov_shape[info.seen] = rigid_aligned_covariance(leds, cov, info, Rc)
    runtime["frame_covariance"] = time.perf_counter() - t0
    bar_before = bar_metric(data, t_c)
    eta = bar_before.scale_factor()
    scale = 1.0
    scale_sigma = None
    if options.bar == "free" and eta is not None:
        scale = eta
        t0 = time.perf_counter()
        if info is not None:  # eta is an estimate too: propagate it (frame.py)
            g = pose_translation_functional(info, R, scale_factor_gradient(data, t))
            c_seen, var_eta = info.led_cross_pose_functional(g)
            scale_sigma = math.sqrt(max(var_eta, 0.0))
            c = np.zeros((data.n_leds, 3))
            c[info.seen] = c_seen
            cov_c = scaled_covariance(
                cov_c, leds_c, ceiling_frame_cross(leds, data.layout, c), var_eta, scale
            )
            d_s, q_s = rigid_aligned_cross(leds, info, c_seen, Rc)
            cov_shape[info.seen] = scaled_covariance(cov_shape[info.seen], q_s, d_s, var_eta, scale)
            frame_cov = frame_relative_covariance(
                leds, data.layout, cov, info, (scale, c_seen, var_eta)
            )
        else:
            cov_c = cov_c * scale**2
            cov_shape = cov_shape * scale**2
        runtime["frame_covariance"] += time.perf_counter() - t0
        leds_c = leds_c * scale
        t_c = t_c * scale
    bar_final = bar_metric(data, t_c)
    runtime["total"] = time.perf_counter() - t_start

    whitened = residuals[used] / data.sigma[used] if np.any(used) else np.zeros((0, 2))
    w_rms = float(np.sqrt(np.mean(whitened**2))) if whitened.size else float("nan")
    reasons = []
    if not terminations[-1].startswith("converged"):
        reasons.append(f"optimizer did not converge: {terminations[-1]}")
    if not np.isfinite(w_rms):
        reasons.append("no sighting used")
    elif w_rms > 2.0:
        reasons.append(
            f"whitened residual RMS {w_rms:.2f} > 2: the model or the sigmas do not fit the data"
        )
    if data.n_sightings and len(removed) > 0.05 * data.n_sightings:
        reasons.append(f"{len(removed)} sightings rejected (> 5 %)")
    if not np.all(np.isfinite(leds_c)) or not np.all(np.isfinite(cov_c)):
        reasons.append("non-finite estimate")
    usable = not reasons
    if usable:
        reasons.append("converged; residuals consistent with the sigmas")
    summary = CalibrationSummary(
        usable=usable,
        reasons=tuple(reasons),
        bar=options.bar,
        optimizer=options.optimizer,
        gauge=options.gauge,
        initial_error=float(initial_error),
        final_error=float(final_error),
        iterations=sum(1 for r in history if r.iteration > 0),
        termination="; ".join(terminations),
        n_sightings=data.n_sightings,
        n_used=int(used.sum()),
        n_removed=len(removed),
        n_leds=data.n_leds,
        n_leds_seen=int(led_seen.sum()),
        n_flagged=len(flags),
        whitened_rms=w_rms,
        bar_scale=eta,
        bar_scale_applied=options.bar == "free" and eta is not None,
        bar_max_m=bar_final.max_m(),
        bar_rms_m=bar_final.rms_m(),
        bar_max_initial_m=bar_initial.max_m(),
        runtime_s=runtime,
    )
    return CalibrationResult(
        options=options,
        summary=summary,
        leds=leds_c,
        led_cov=cov_c,
        led_cov_shape=cov_shape,
        led_seen=led_seen,
        led_flags=dict(sorted(flags.items())),
        R=R_c,
        t=t_c,
        bar_translations={k: np.asarray(v) for k, v in T_est.items()},
        residuals=residuals,
        used=used,
        removed=tuple(removed),
        history=tuple(history),
        bar_initial=bar_initial,
        bar_final=bar_final,
        frame_R=Rc,
        frame_o=o,
        scale=scale,
        scale_sigma=scale_sigma,
        frame_cov=frame_cov,
    )
