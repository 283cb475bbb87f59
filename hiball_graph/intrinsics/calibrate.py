"""Intrinsic calibration of the head from goniometer readings (docs/system.md: intrinsics; thesis §3.1-3.3, §5.3).

Pipeline (``calibrate_intrinsics``):
1. Per view, the DLT on all its readings (``intrinsics.dlt``, eq. 3.9-3.15): a diagnostic and the
   starting roll and K of the UNC model.
2. UNC model (eq. 3.17-3.18): mechanical lens centres and sensor rotations from the starting head
   (the nominal ``head.json``), per view (alpha, u0, v0, roll) refined by a GTSAM graph
   (``factors.intrinsics.unc_factor``, Levenberg-Marquardt).
3. Revised model (eq. 5.11, docs/system.md: head): lens centres shared by the views of a lens (Point3), sensor
   rotations shared by the views of a sensor (Rot3), K' per view (Cal3_S2): 166 unknowns, started
   from the mechanical centres, the mechanical rotations turned by each sensor's mean UNC roll, and
   K' by linear least squares; weak priors toward the mechanical design
   (``IntrinsicsOptions.prior_*``) keep near-degenerate directions determined. Optionally (model
   "revised+axis") the goniometer axis offset delta (``intrinsics.rig``) is one more unknown.
4. Correction tables per view and LED distance from the residuals (``intrinsics.tables``).

Residual statistics are per axis in normalized sensor units: rms = sqrt(mean(du^2, dv^2)).
The *noise floor* is the RMS the readings' own noise would leave, estimated without truth as
sqrt(mean(sigma^2)) of the standard errors (a simulation report also computes it from the truth).

Graph keys (``hiball_graph.keys``): this graph has its own variables, ``lens_centre(k)``,
``sensor_rotation(s)``, ``view_calibration(v)``, ``unc_params(v)`` and ``AXIS_OFFSET``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import gtsam
import numpy as np

from hiball_graph import keys
from hiball_graph.factors.head_params import head_from_parameters
from hiball_graph.factors.intrinsics import SightingBatch, revised_factor, unc_factor
from hiball_graph.geometry import rot_z
from hiball_graph.head import (
    N_LENSES,
    N_SENSORS,
    N_VIEWS,
    VIEW_LENS,
    VIEW_SENSOR,
    CorrectionTable,
    HeadModel,
    project_head,
)
from hiball_graph.intrinsics import DEFAULT_MODEL, MODELS
from hiball_graph.intrinsics.dlt import DltCamera, dlt, nearest_rotation
from hiball_graph.intrinsics.rig import led_in_head_affine
from hiball_graph.intrinsics.tables import fit_table

__all__ = [
    "DEFAULT_MODEL",
    "MODELS",
    "GoniometerData",
    "IntrinsicsOptions",
    "IntrinsicsResult",
    "ResidualStats",
    "calibrate_intrinsics",
    "fit_revised",
    "fit_tables",
    "fit_unc",
    "predict",
    "residual_stats",
    "view_dlts",
]


@dataclass(frozen=True)
class GoniometerData:
    """Goniometer readings (N sightings): view (N,), motor angles (rad), LED distance (m),
    measured uv (N, 2) and their standard errors sigma (N, 2) (sample σ / sqrt(n_readings))."""

    view: np.ndarray
    azimuth: np.ndarray
    elevation: np.ndarray
    distance: np.ndarray
    uv: np.ndarray
    sigma: np.ndarray

    def __post_init__(self) -> None:
        view = np.asarray(self.view, dtype=np.int64)
        n = len(view)
        if n == 0:
            raise ValueError("GoniometerData: no readings")
        if np.any((view < 0) | (view >= N_VIEWS)):
            raise ValueError("GoniometerData.view: views are 0..25")
        object.__setattr__(self, "view", view)
        for name, shape in (
            ("azimuth", (n,)),
            ("elevation", (n,)),
            ("distance", (n,)),
            ("uv", (n, 2)),
            ("sigma", (n, 2)),
        ):
            arr = np.asarray(getattr(self, name), dtype=float)
            if arr.shape != shape or not np.all(np.isfinite(arr)):
                raise ValueError(f"GoniometerData.{name}: expected finite {shape}, got {arr.shape}")
            object.__setattr__(self, name, arr)
        if np.any(self.sigma <= 0) or np.any(self.distance <= 0):
            raise ValueError("GoniometerData: sigma and distance must be > 0")

    def __len__(self) -> int:
        return len(self.view)

    @staticmethod
    def from_table(cols: dict[str, np.ndarray]) -> GoniometerData:
        """From the columns of a dataset's ``goniometer`` table (datasets/README.md)."""
        return GoniometerData(
            cols["view"],
            cols["azimuth_rad"],
            cols["elevation_rad"],
            cols["led_distance_m"],
            np.stack([cols["u"], cols["v"]], axis=1),
            np.stack([cols["sigma_u"], cols["sigma_v"]], axis=1),
        )

    def subset(self, mask: np.ndarray) -> GoniometerData:
        return GoniometerData(
            self.view[mask],
            self.azimuth[mask],
            self.elevation[mask],
            self.distance[mask],
            self.uv[mask],
            self.sigma[mask],
        )

    def with_uv(self, uv: np.ndarray) -> GoniometerData:
        """The same readings with other (e.g. table-corrected) measurements."""
        return GoniometerData(
            self.view, self.azimuth, self.elevation, self.distance, uv, self.sigma
        )

    @property
    def distances(self) -> np.ndarray:
        """The distinct LED distances (m), sorted."""
        return np.unique(self.distance)

    def led_positions(self, axis_offset_m: float = 0.0) -> np.ndarray:
        """LED positions in H (N, 3) under the rig model of ``intrinsics.rig``."""
        p0, g = led_in_head_affine(self.azimuth, self.elevation, self.distance)
        return p0 + axis_offset_m * g


@dataclass(frozen=True)
class IntrinsicsOptions:
    """Settings of the intrinsic calibration.

    model: "unc" | "revised" | "revised+axis" (see module docstring).
    tables: fit correction tables; table_size nodes per axis; table_smoothing (``fit_table``).
    prior_*: 1-σ of the weak priors of the revised model toward the starting (mechanical) head:
    lens centres (m), sensor rotations (rad), focal terms fx, fy (relative), skew s and principal
    point (sensor units), axis offset (m, prior mean 0).
    distortion_iterations: rounds of "fit one distance-independent table per view to the
    residuals, correct the readings with it, refit the model" after the first fit (0: the thesis's
    single fit). Distortion is a function of the measured point alone, so this removes its bias
    on the lens centres and the axis offset without absorbing their parallax between distances.
    max_iterations, relative_error_tol: Levenberg-Marquardt stopping rules.
    """

    model: str = DEFAULT_MODEL
    tables: bool = True
    table_size: int = 25
    table_smoothing: float = 0.05
    prior_lens_sigma_m: float = 1e-3
    prior_rotation_sigma_rad: float = 0.02
    prior_focal_rel: float = 0.05
    prior_skew_sigma: float = 0.5
    prior_principal_sigma: float = 1.0
    prior_axis_sigma_m: float = 2e-3
    distortion_iterations: int = 2
    max_iterations: int = 100
    relative_error_tol: float = 1e-10

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise ValueError(f"IntrinsicsOptions.model: {self.model!r} is not one of {MODELS}")
        if self.table_size < 2:
            raise ValueError("IntrinsicsOptions.table_size must be >= 2")
        for name in (
            "prior_lens_sigma_m",
            "prior_rotation_sigma_rad",
            "prior_focal_rel",
            "prior_skew_sigma",
            "prior_principal_sigma",
            "prior_axis_sigma_m",
        ):
            if not getattr(self, name) > 0:
                raise ValueError(f"IntrinsicsOptions.{name} must be > 0")
        if self.distortion_iterations < 0:
            raise ValueError("IntrinsicsOptions.distortion_iterations must be >= 0")


@dataclass(frozen=True)
class ResidualStats:
    """Per-axis RMS residuals (sensor units): overall, per view (26,) (NaN without data), per
    distance {d: rms}, and the RMS of the residuals in units of their σ (chi)."""

    rms: float
    per_view: np.ndarray
    per_distance: dict[float, float]
    chi_rms: float
    n: int

    def to_dict(self) -> dict:
        return {
            "rms": self.rms,
            "chi_rms": self.chi_rms,
            "n": self.n,
            "per_view": [None if not np.isfinite(x) else float(x) for x in self.per_view],
            "per_distance_m": {f"{d:g}": r for d, r in self.per_distance.items()},
        }


@dataclass(frozen=True)
class IntrinsicsResult:
    """Outcome of ``calibrate_intrinsics``.

    head: calibrated model (with tables if asked); axis_offset_m: estimated delta (model
    "revised+axis") else None; axis_offset_sigma_m: its marginal 1-σ; lens_centre_sigma_m (6, 3)
    marginal σ of the lens centres (revised models) else None; stats_no_tables / stats_tables /
    stats_tables_holdout: residuals without tables, with the tables (in-sample, as the thesis), and
    with tables fitted on the other half of the readings (2-fold); noise_floor: sqrt(mean σ^2);
    dlt: per-view DLT cameras (None if a view has < 6 readings); iterations, initial/final graph
    error; usable and reason.
    """

    model: str
    head: HeadModel
    axis_offset_m: float | None
    axis_offset_sigma_m: float | None
    lens_centre_sigma_m: np.ndarray | None
    stats_no_tables: ResidualStats
    stats_tables: ResidualStats | None
    stats_tables_holdout: ResidualStats | None
    noise_floor: float
    dlt: tuple[DltCamera | None, ...] = field(repr=False)
    iterations: int
    initial_error: float
    final_error: float
    usable: bool
    reason: str


def residual_stats(
    residual: np.ndarray, sigma: np.ndarray, views: np.ndarray, distance: np.ndarray
) -> ResidualStats:
    """Statistics of residuals (N, 2) (see ``ResidualStats``)."""
    per_view = np.full(N_VIEWS, np.nan)
    for v in range(N_VIEWS):
        m = views == v
        if np.any(m):
            per_view[v] = float(np.sqrt(np.mean(residual[m] ** 2)))
    per_distance = {
        float(d): float(np.sqrt(np.mean(residual[distance == d] ** 2))) for d in np.unique(distance)
    }
    return ResidualStats(
        float(np.sqrt(np.mean(residual**2))),
        per_view,
        per_distance,
        float(np.sqrt(np.mean((residual / sigma) ** 2))),
        len(views),
    )


def predict(head: HeadModel, data: GoniometerData, axis_offset_m: float = 0.0) -> np.ndarray:
    """Pinhole prediction (no tables) of every reading (N, 2)."""
    return project_head(head, data.view, data.led_positions(axis_offset_m)).uv


def view_dlts(data: GoniometerData) -> tuple[DltCamera | None, ...]:
    """The DLT of each view on all its readings (None for views with < 6 readings)."""
    p = data.led_positions()
    out = []
    for v in range(N_VIEWS):
        m = data.view == v
        out.append(dlt(p[m], data.uv[m]) if np.count_nonzero(m) >= 6 else None)
    return tuple(out)


def _batches(data: GoniometerData, with_gradient: bool):
    """(view, SightingBatch) per (view, distance)."""
    p0, g = led_in_head_affine(data.azimuth, data.elevation, data.distance)
    for v in range(N_VIEWS):
        for d in data.distances:
            m = (data.view == v) & (data.distance == d)
            if np.any(m):
                yield (
                    v,
                    SightingBatch(
                        p0[m], data.uv[m], data.sigma[m], g[m] if with_gradient else None
                    ),
                )


def _optimize(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, options: IntrinsicsOptions):
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(options.max_iterations)
    params.setRelativeErrorTol(options.relative_error_tol)
    params.setAbsoluteErrorTol(0.0)
    opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    initial = graph.error(values)
    result = opt.optimize()
    return result, opt.iterations(), initial, graph.error(result)


def _angle_mean(a: np.ndarray) -> float:
    return float(math.atan2(np.mean(np.sin(a)), np.mean(np.cos(a))))


def fit_unc(
    data: GoniometerData,
    start: HeadModel,
    dlts: tuple[DltCamera | None, ...],
    options: IntrinsicsOptions,
) -> tuple[HeadModel, int, float, float]:
    """The UNC model (per view alpha, u0, v0, roll; mechanical c_l and R_s of ``start``).

    Returns (model, iterations, initial error, final error).
    """
    p = data.led_positions()
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    init = np.zeros((N_VIEWS, 4))
    for v in range(N_VIEWS):
        lens, s = VIEW_LENS[v], VIEW_SENSOR[v]
        c, R_s = start.lens_centres[lens], start.sensor_rotations[s]
        cam = dlts[v]
        roll = 0.0
        if cam is not None:
            dR = cam.R @ R_s.T
            roll = math.atan2(dR[1, 0] - dR[0, 1], dR[0, 0] + dR[1, 1])
        m = data.view == v
        if np.count_nonzero(m) >= 3:
            xc = (p[m] - c) @ (rot_z(roll) @ R_s).T
            xn, yn = xc[:, 0] / xc[:, 2], xc[:, 1] / xc[:, 2]
            n = len(xn)
            A = np.zeros((2 * n, 3))
            A[0::2, 0], A[0::2, 1] = xn, 1.0
            A[1::2, 0], A[1::2, 2] = yn, 1.0
            sol = np.linalg.lstsq(A, data.uv[m].reshape(-1), rcond=None)[0]
            init[v] = [sol[0], sol[1], sol[2], roll]
        else:
            init[v] = [start.alpha[v], start.u0[v], start.v0[v], start.roll[v]]
            graph.add(
                gtsam.PriorFactorVector(
                    keys.unc_params(v), init[v], gtsam.noiseModel.Isotropic.Sigma(4, 1.0)
                )
            )
        values.insert(keys.unc_params(v), init[v])
    for v, batch in _batches(data, with_gradient=False):
        lens, s = VIEW_LENS[v], VIEW_SENSOR[v]
        graph.add(
            unc_factor(
                keys.unc_params(v), start.lens_centres[lens], start.sensor_rotations[s], batch
            )
        )
    result, iters, e0, e1 = _optimize(graph, values, options)
    x = np.array([result.atVector(keys.unc_params(v)) for v in range(N_VIEWS)])
    model = HeadModel(
        start.lens_centres,
        start.sensor_rotations,
        x[:, 0],
        x[:, 0],
        np.full(N_VIEWS, np.pi / 2),
        x[:, 1],
        x[:, 2],
        x[:, 3],
        model="unc",
        usable_limit=start.usable_limit,
        description="UNC model (thesis eq. 3.17-3.18) from goniometer readings",
    )
    return model, iters, e0, e1


def _linear_calibration(p: np.ndarray, uv: np.ndarray, c: np.ndarray, R: np.ndarray) -> np.ndarray:
    """K' (fx, fy, s, u0, v0) by linear least squares for fixed c and R."""
    xc = (p - c) @ R.T
    xn, yn = xc[:, 0] / xc[:, 2], xc[:, 1] / xc[:, 2]
    one = np.ones_like(xn)
    fx, s, u0 = np.linalg.lstsq(np.stack([xn, yn, one], 1), uv[:, 0], rcond=None)[0]
    fy, v0 = np.linalg.lstsq(np.stack([yn, one], 1), uv[:, 1], rcond=None)[0]
    return np.array([fx, fy, s, u0, v0])


def fit_revised(
    data: GoniometerData,
    start: HeadModel,
    unc: HeadModel,
    options: IntrinsicsOptions,
    with_axis: bool,
) -> tuple[HeadModel, float | None, gtsam.NonlinearFactorGraph, gtsam.Values, tuple]:
    """The revised model (166 unknowns, +1 with the axis offset). ``start`` gives the mechanical
    design (priors, initial c_l and R_s), ``unc`` the per-view rolls of the initial rotations.

    Returns (model, axis offset or None, graph, optimized values, (iterations, e0, e1)).
    """
    p = data.led_positions()
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    lens_noise = gtsam.noiseModel.Isotropic.Sigma(3, options.prior_lens_sigma_m)
    rot_noise = gtsam.noiseModel.Isotropic.Sigma(3, options.prior_rotation_sigma_rad)
    for k in range(N_LENSES):
        values.insert(keys.lens_centre(k), start.lens_centres[k])
        graph.add(gtsam.PriorFactorPoint3(keys.lens_centre(k), start.lens_centres[k], lens_noise))
    R_init = np.empty((N_SENSORS, 3, 3))
    for s in range(N_SENSORS):
        views = np.nonzero(VIEW_SENSOR == s)[0]
        roll = _angle_mean(unc.roll[views]) if unc.model == "unc" else 0.0
        R_init[s] = nearest_rotation(rot_z(roll) @ start.sensor_rotations[s])
        values.insert(keys.sensor_rotation(s), gtsam.Rot3(R_init[s]))
        graph.add(
            gtsam.PriorFactorRot3(
                keys.sensor_rotation(s), gtsam.Rot3(start.sensor_rotations[s]), rot_noise
            )
        )
    for v in range(N_VIEWS):
        lens, s = VIEW_LENS[v], VIEW_SENSOR[v]
        m = data.view == v
        nominal = np.array(start.calibration(v))
        if np.count_nonzero(m) >= 5:
            cal = _linear_calibration(p[m], data.uv[m], start.lens_centres[lens], R_init[s])
        else:
            cal = nominal
        values.insert(keys.view_calibration(v), gtsam.Cal3_S2(*cal))
        f = 0.5 * (nominal[0] + nominal[1])
        sig = np.array(
            [
                options.prior_focal_rel * f,
                options.prior_focal_rel * f,
                options.prior_skew_sigma,
                options.prior_principal_sigma,
                options.prior_principal_sigma,
            ]
        )
        graph.add(
            gtsam.PriorFactorCal3_S2(
                keys.view_calibration(v),
                gtsam.Cal3_S2(*nominal),
                gtsam.noiseModel.Diagonal.Sigmas(sig),
            )
        )
    axis_key = None
    if with_axis:
        axis_key = keys.AXIS_OFFSET
        values.insert(axis_key, np.zeros(1))
        graph.add(
            gtsam.PriorFactorVector(
                axis_key,
                np.zeros(1),
                gtsam.noiseModel.Isotropic.Sigma(1, options.prior_axis_sigma_m),
            )
        )
    for v, batch in _batches(data, with_gradient=with_axis):
        graph.add(
            revised_factor(
                keys.lens_centre(VIEW_LENS[v]),
                keys.sensor_rotation(VIEW_SENSOR[v]),
                keys.view_calibration(v),
                batch,
                axis_key,
            )
        )
    result, iters, e0, e1 = _optimize(graph, values, options)
    centres = np.array([result.atPoint3(keys.lens_centre(k)) for k in range(N_LENSES)])
    rotations = np.array(
        [result.atRot3(keys.sensor_rotation(s)).matrix() for s in range(N_SENSORS)]
    )
    cals = np.array([result.atCal3_S2(keys.view_calibration(v)).vector() for v in range(N_VIEWS)])
    delta = float(result.atVector(axis_key)[0]) if with_axis else None
    desc = "revised model (thesis eq. 5.11) from goniometer readings" + (
        f"; goniometer axis offset {delta * 1e3:.4f} mm estimated" if with_axis else ""
    )
    model = head_from_parameters(centres, rotations, cals, start, desc)
    return model, delta, graph, result, (iters, e0, e1)


def fit_tables(
    head: HeadModel,
    data: GoniometerData,
    axis_offset_m: float,
    options: IntrinsicsOptions,
    mask: np.ndarray | None = None,
    per_distance: bool = True,
) -> tuple[CorrectionTable, ...]:
    """One table per (view, distance) from the residuals of ``head`` (readings in ``mask``);
    with ``per_distance`` False, one table per view over all distances (distance_m = mean)."""
    pred = predict(head, data, axis_offset_m)
    use = np.ones(len(data), bool) if mask is None else mask
    tables = []
    groups = data.distances if per_distance else [None]
    for v in range(N_VIEWS):
        for d in groups:
            m = use & (data.view == v)
            if d is not None:
                m &= data.distance == d
            else:
                d = float(np.mean(data.distance[m])) if np.any(m) else 1.0
            if np.count_nonzero(m) < 4:
                continue
            tables.append(
                fit_table(
                    v,
                    float(d),
                    data.uv[m],
                    pred[m] - data.uv[m],
                    data.sigma[m],
                    options.table_size,
                    options.table_smoothing,
                )
            )
    return tuple(tables)


def _table_residuals(
    head: HeadModel, tables: tuple[CorrectionTable, ...], data: GoniometerData, delta: float
) -> np.ndarray:
    pred = predict(head, data, delta)
    ideal = head.with_tables(tables).ideal_from_measured(data.view, data.uv, data.distance)
    return ideal - pred


def calibrate_intrinsics(
    data: GoniometerData,
    start: HeadModel,
    options: IntrinsicsOptions | None = None,
    progress: Callable[[str], None] | None = None,
) -> IntrinsicsResult:
    """Calibrate the head from goniometer readings, starting from the mechanical head ``start``."""
    options = options or IntrinsicsOptions()
    say = progress or (lambda _msg: None)
    say("DLT per view")
    dlts = view_dlts(data)
    say("UNC model")
    unc, iters, e0, e1 = fit_unc(data, start, dlts, options)
    head, delta, delta_sigma, centre_sigma = unc, None, None, None
    if options.model != "unc":
        with_axis = options.model == "revised+axis"
        say(f"{options.model} model")
        head, delta, graph, values, (iters, e0, e1) = fit_revised(
            data, start, unc, options, with_axis
        )
        for k in range(options.distortion_iterations):
            say(f"{options.model} model, distortion round {k + 1}")
            shared = fit_tables(head, data, delta or 0.0, options, per_distance=False)
            corrected = head.with_tables(shared).ideal_from_measured(data.view, data.uv)
            head, delta, graph, values, (iters, _, e1) = fit_revised(
                data.with_uv(corrected), start, unc, options, with_axis
            )
        try:
            marg = gtsam.Marginals(graph, values)
            centre_sigma = np.array(
                [
                    np.sqrt(np.diag(marg.marginalCovariance(keys.lens_centre(k))))
                    for k in range(N_LENSES)
                ]
            )
            if delta is not None:
                delta_sigma = float(np.sqrt(marg.marginalCovariance(keys.AXIS_OFFSET)[0, 0]))
        except RuntimeError:
            centre_sigma = None
    d = 0.0 if delta is None else delta
    res = predict(head, data, d) - data.uv
    stats0 = residual_stats(res, data.sigma, data.view, data.distance)
    floor = float(np.sqrt(np.mean(data.sigma**2)))
    stats1 = stats_h = None
    if options.tables:
        say("correction tables")
        tables = fit_tables(head, data, d, options)
        stats1 = residual_stats(
            _table_residuals(head, tables, data, d), data.sigma, data.view, data.distance
        )
        half = (np.arange(len(data)) % 2) == 0
        res_h = np.empty_like(res)
        for fit_mask in (half, ~half):
            t = fit_tables(head, data, d, options, fit_mask)
            r = _table_residuals(head, t, data, d)
            res_h[~fit_mask] = r[~fit_mask]
        stats_h = residual_stats(res_h, data.sigma, data.view, data.distance)
        head = head.with_tables(tables)
    converged = np.isfinite(e1) and e1 <= e0 * (1 + 1e-9)
    missing = [v for v in range(N_VIEWS) if not np.any(data.view == v)]
    usable = bool(converged and not missing)
    reason = "ok"
    if not converged:
        reason = "optimizer did not reduce the error"
    elif missing:
        reason = f"views without readings: {missing}"
    return IntrinsicsResult(
        options.model,
        head,
        delta,
        delta_sigma,
        centre_sigma,
        stats0,
        stats1,
        stats_h,
        floor,
        dlts,
        iters,
        float(e0),
        float(e1),
        usable,
        reason,
    )
