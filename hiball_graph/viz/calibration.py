"""Plots, rerun recording and PLY export of a ceiling calibration (docs/calibration_report.md:
review; all the calibration's viz code is here).

Colour scales (``viz.scales``): whitened residual sizes on the fixed 0..5 sigma scale
(``plasma``); LED sigmas (mm) on a robust scale from the 2nd to the 98th percentile of the seen
LEDs (``viridis``), the same in the plots, the recording and the PLY file.

PNG plots (bare matplotlib ``Figure``, titles and units on each):
``plot_residual_histogram``, ``plot_residual_review`` (every sighting's whitened size by pose,
and per LED over the ceiling, worst ones labelled), ``plot_per_view_rms``,
``plot_per_pose_rms``, ``plot_led_sigma_map``, ``plot_truth_error_map``, ``plot_cost`` (every
pass, the joins marked).

rerun (``CalibrationRecorder``; entity paths in ``docs/calibration_report.md``): the nominal
and calibrated ceilings, the LED 3-sigma ellipsoids, the poses, the head stepping through the
poses on the ``pose`` timeline, one Arrows3D per view with every used sighting's residual
(ids and whitened residual as ``Sighting:*`` components), the rejected sightings apart with
their reason, the cost of every iteration of every pass (``iteration`` timeline), per-view and
per-pose RMS bar charts, the worst sightings and LEDs as a text panel and as tables
(``rank`` timeline), and the blueprint that lays all of it out.

``write_ply``: the calibrated LEDs as a binary PLY with per-vertex ``led_id``, ``sigma_x/y/z``
(m, ceiling frame), ``shape_sigma_x/y/z`` (m), ``seen`` and colours (sigma_z on the robust
scale, stated in the header comments).
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from hiball_graph.calibration.review import CalibrationReview
from hiball_graph.fileio import atomic_write_bytes
from hiball_graph.head import N_VIEWS, VIEWS
from hiball_graph.viz.scales import (
    SIGMA_CMAP,
    SIGMA_PERCENTILES,
    WHITENED_CMAP,
    WHITENED_MAX,
    robust_limits,
    sigma_rgb,
    whitened_rgb,
)

ARROW_M_PER_SIGMA = 0.004  # residual arrows: 4 mm per sigma of whitened size, capped
ARROW_CAP_SIGMA = 10.0
ELLIPSOID_SIGMAS = 3.0  # LED ellipsoids: 3-sigma ...
ELLIPSOID_MAGNIFY = 100.0  # ... drawn 100 times larger
N_WORST = 20


def _save(fig: Figure, path: str | Path) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    atomic_write_bytes(Path(path), buf.getvalue())
    return Path(path)


def sigma_limits_mm(sigma_z_m: np.ndarray, seen: np.ndarray) -> tuple[float, float]:
    """Robust colour limits (mm) of the seen LEDs' sigma_z: the plots' and the PLY's scale."""
    return robust_limits(1e3 * np.asarray(sigma_z_m)[np.asarray(seen, bool)])


def _sigma_scale_text(lim: tuple[float, float]) -> str:
    p0, p1 = SIGMA_PERCENTILES
    return f"{SIGMA_CMAP} from {lim[0]:.4g} mm (p{p0:g}) to {lim[1]:.4g} mm (p{p1:g}), clipped"


# -- plots ------------------------------------------------------------------------------------
def plot_residual_histogram(rv: CalibrationReview, path: str | Path) -> Path:
    """Whitened residuals (u and v) of the used sightings vs N(0, 1); the rejected counted."""
    fig = Figure(figsize=(7, 4))
    ax = fig.subplots()
    w = rv.whitened[rv.used]
    w = w[np.all(np.isfinite(w), axis=1)]
    bins = np.linspace(-WHITENED_MAX, WHITENED_MAX, 81)
    outside = int(np.sum(np.abs(w) > WHITENED_MAX))
    ax.hist(np.clip(w[:, 0], -5, 5), bins=bins, density=True, alpha=0.5, label="u")
    ax.hist(np.clip(w[:, 1], -5, 5), bins=bins, density=True, alpha=0.5, label="v")
    x = np.linspace(-WHITENED_MAX, WHITENED_MAX, 400)
    ax.plot(x, np.exp(-0.5 * x**2) / np.sqrt(2 * np.pi), "k-", lw=1, label="N(0, 1)")
    ax.set_xlabel("whitened residual (residual / sigma; beyond ±5 counted in the end bins)")
    ax.set_ylabel("density (1/sigma)")
    rms = float(np.sqrt(np.mean(w**2))) if w.size else float("nan")
    ax.set_title(
        f"whitened residuals: {len(w)} used sightings, RMS {rms:.3f}; "
        f"{outside} components beyond ±5; {int(np.sum(~rv.used))} rejected (not shown)"
    )
    ax.legend()
    return _save(fig, path)


def plot_residual_review(
    rv: CalibrationReview,
    leds: np.ndarray,
    pose_index: np.ndarray,
    led_id: np.ndarray,
    sighting_ids: np.ndarray,
    path: str | Path,
    n_label: int = 8,
) -> Path:
    """Left: each sighting's whitened size by pose (fixed 0..5 colour scale, rejected as red
    crosses, the worst labelled with their sighting id). Right: each LED over the ceiling,
    coloured by the RMS of all its sightings (rejected included), the worst LEDs labelled."""
    fig = Figure(figsize=(15, 6.2), constrained_layout=True)
    ax1, ax2 = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1.3, 1]})
    y = np.where(np.isfinite(rv.norm), np.maximum(rv.norm, 1e-2), np.nan)
    u = rv.used
    sc = ax1.scatter(
        pose_index[u], y[u], c=y[u], s=3, cmap=WHITENED_CMAP, vmin=0, vmax=WHITENED_MAX
    )
    ax1.scatter(pose_index[~u], y[~u], marker="x", c="tab:red", s=24, lw=1, label="rejected")
    for rank, k in enumerate(rv.worst_sightings(n_label)):
        if np.isfinite(y[k]):
            ax1.annotate(
                f"#{rank + 1} s{sighting_ids[k]}",
                (pose_index[k], y[k]),
                fontsize=7,
                xytext=(4, 2),
                textcoords="offset points",
            )
    ax1.set_yscale("log")
    ax1.axhline(WHITENED_MAX, color="0.5", lw=0.8, ls="--", label="5 sigma (top of the scale)")
    ax1.set_xlabel("pose index")
    ax1.set_ylabel("whitened residual size sqrt(wu² + wv²) (sigma, log)")
    ax1.set_title("every sighting at the final estimate (worst labelled by sighting id)")
    ax1.legend(loc="lower right", fontsize=7)
    fig.colorbar(sc, ax=ax1, label="whitened size (sigma), fixed scale 0..5", extend="max")
    has = (rv.led_n + rv.led_rejected) > 0
    sc2 = ax2.scatter(
        leds[has, 0],
        leds[has, 1],
        c=rv.led_rms_all[has],
        s=9,
        cmap=WHITENED_CMAP,
        vmin=0,
        vmax=WHITENED_MAX,
    )
    ax2.scatter(leds[~has, 0], leds[~has, 1], marker="x", c="0.6", s=8, label="unseen")
    rej_leds = np.unique(led_id[~u])
    ax2.scatter(
        leds[rej_leds, 0],
        leds[rej_leds, 1],
        s=40,
        facecolors="none",
        edgecolors="tab:red",
        label="LED with a rejected sighting",
    )
    for rank, j in enumerate(rv.worst_leds(n_label)):
        ax2.annotate(
            f"#{rank + 1} L{j}", leds[j, :2], fontsize=7, xytext=(4, 2), textcoords="offset points"
        )
    ax2.set_aspect("equal")
    ax2.set_xlabel("x (m, ceiling frame)")
    ax2.set_ylabel("y (m, ceiling frame)")
    ax2.set_title("per LED: whitened RMS of all its sightings (worst labelled by LED id)")
    ax2.legend(loc="upper right", fontsize=7)
    fig.colorbar(sc2, ax=ax2, label="whitened RMS per axis (sigma), fixed scale 0..5", extend="max")
    return _save(fig, path)


def plot_per_view_rms(rv: CalibrationReview, rms_urad: list, path: str | Path) -> Path:
    """Per view: whitened RMS of the used sightings (1 = consistent with the sigmas), the RMS
    as an angle (µrad) and the count of rejected sightings."""
    fig = Figure(figsize=(10, 6), constrained_layout=True)
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    v = np.arange(N_VIEWS)
    colours = ["C0" if x < 6 else "C1" for x in v]
    ax1.bar(v, np.nan_to_num(rv.view_rms), color=colours)
    ax1.axhline(1.0, color="k", lw=0.8, ls="--")
    for x in v[rv.view_rejected > 0]:
        ax1.annotate(
            f"{rv.view_rejected[x]} rej.",
            (x, np.nan_to_num(rv.view_rms[x])),
            ha="center",
            fontsize=7,
            color="tab:red",
            xytext=(0, 2),
            textcoords="offset points",
        )
    ax1.set_ylabel("whitened RMS per axis (sigma)")
    ax1.set_title(
        "per view: RMS of the used sightings (blue primary views 0-5, orange secondary; "
        "red: rejected sightings)"
    )
    ax2.bar(v, [x if x is not None else 0.0 for x in rms_urad], color=colours)
    ax2.set_ylabel("RMS residual (µrad)")
    ax2.set_xlabel("view")
    ax2.set_xticks(v)
    return _save(fig, path)


def plot_per_pose_rms(rv: CalibrationReview, bar_position: np.ndarray, path: str | Path) -> Path:
    """Per pose: whitened RMS of the used sightings, coloured by bar position (grey off the bar),
    rejected sightings marked."""
    fig = Figure(figsize=(11, 4), constrained_layout=True)
    ax = fig.subplots()
    p = np.arange(len(rv.pose_rms))
    cmap = np.array(["C0", "C1", "C2", "C3", "C4", "C5", "C6", "C8", "C9"])
    colours = np.where(bar_position >= 0, cmap[np.maximum(bar_position, 0) % len(cmap)], "0.6")
    ax.bar(p, np.nan_to_num(rv.pose_rms), color=colours, width=1.0)
    ax.axhline(1.0, color="k", lw=0.8, ls="--")
    rej = rv.pose_rejected > 0
    top = float(np.nanmax(rv.pose_rms, initial=1.0))
    ax.scatter(
        p[rej],
        np.full(rej.sum(), 1.05 * top),
        marker="v",
        c="tab:red",
        label="pose with rejected sightings",
    )
    ax.set_xlabel("pose index (colour: bar position)")
    ax.set_ylabel("whitened RMS per axis (sigma)")
    ax.set_title("per pose: RMS of the used sightings")
    if rej.any():
        ax.legend(loc="upper right")
    return _save(fig, path)


def plot_led_sigma_map(leds: np.ndarray, sigma: np.ndarray, seen: np.ndarray, path) -> Path:
    """LEDs over the ceiling coloured by sigma_z (mm) on the robust scale (same as the PLY)."""
    fig = Figure(figsize=(8, 7))
    ax = fig.subplots()
    lim = sigma_limits_mm(sigma[:, 2], seen)
    sc = ax.scatter(
        leds[seen, 0],
        leds[seen, 1],
        c=1e3 * sigma[seen, 2],
        s=6,
        cmap=SIGMA_CMAP,
        vmin=lim[0],
        vmax=lim[1],
    )
    ax.scatter(leds[~seen, 0], leds[~seen, 1], c="r", marker="x", s=10, label="unseen")
    fig.colorbar(sc, ax=ax, label="σz (mm, ceiling frame)", extend="both")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal")
    worst = float(1e3 * np.max(sigma[seen, 2])) if seen.any() else float("nan")
    ax.set_title(
        f"LED 1-sigma along z; colours {_sigma_scale_text(lim)}; max {worst:.4g} mm", fontsize=9
    )
    if (~seen).any():
        ax.legend(loc="upper right")
    return _save(fig, path)


def plot_truth_error_map(leds: np.ndarray, errors: np.ndarray, seen: np.ndarray, path) -> Path:
    fig = Figure(figsize=(8, 7))
    ax = fig.subplots()
    e = 1e3 * np.linalg.norm(errors[seen], axis=1)
    lim = robust_limits(e)
    sc = ax.scatter(leds[seen, 0], leds[seen, 1], c=e, s=6, cmap="magma", vmin=0, vmax=lim[1])
    fig.colorbar(
        sc, ax=ax, label=f"|error| after rigid fit (mm; clipped at p98 {lim[1]:.3g})", extend="max"
    )
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal")
    ax.set_title(f"shape error vs truth: RMS {np.sqrt(np.mean(e**2)):.3f} mm, max {e.max():.3f} mm")
    return _save(fig, path)


def plot_cost(history: list[tuple[int, int, float]], path) -> Path:
    """Cost of every iteration of every pass (log scale); dashed lines where a pass starts."""
    fig = Figure(figsize=(7, 4))
    ax = fig.subplots()
    passes = np.array([p for p, _, _ in history])
    cost = np.array([c for _, _, c in history])
    x = np.arange(len(history))
    for p in np.unique(passes):
        m = passes == p
        ax.semilogy(x[m], cost[m], "o-", ms=4, label=f"pass {p}")
        if p > 0:
            ax.axvline(x[m][0] - 0.5, color="0.4", ls="--", lw=0.8)
            ax.annotate(
                f"pass {p} starts",
                (x[m][0] - 0.5, cost[m][0]),
                fontsize=7,
                rotation=90,
                va="bottom",
                ha="right",
            )
    ax.set_xlabel("iteration (all passes in order; 0 of each pass = its starting cost)")
    ax.set_ylabel("cost ½Σ‖whitened‖² (dimensionless)")
    ax.set_title(
        f"solver cost: {cost[0]:.4g} -> {cost[-1]:.4g} over {len(np.unique(passes))} pass(es)"
    )
    ax.legend()
    return _save(fig, path)


# -- rerun ------------------------------------------------------------------------------------
def calibration_blueprint():
    """The review layout: the 3-D scene left; cost and per-pose series, per-view and per-pose
    bars, and the worst items (text and tables) right."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="world", name="ceiling, poses, head, residuals"),
            rrb.Vertical(
                rrb.Tabs(
                    rrb.TimeSeriesView(origin="plots/cost", name="log10 cost per iteration"),
                    rrb.TimeSeriesView(origin="plots/pose", name="per pose (pose timeline)"),
                ),
                rrb.Tabs(
                    rrb.BarChartView(origin="bars/view_rms_whitened", name="RMS per view"),
                    rrb.BarChartView(origin="bars/view_rejected", name="rejected per view"),
                    rrb.BarChartView(origin="bars/pose_rms_whitened", name="RMS per pose"),
                ),
                rrb.Tabs(
                    rrb.TextDocumentView(origin="review/summary", name="worst items"),
                    rrb.DataframeView(
                        origin="review/worst_sightings",
                        name="worst sightings",
                        query=rrb.archetypes.DataframeQuery(timeline="rank"),
                    ),
                    rrb.DataframeView(
                        origin="review/worst_leds",
                        name="worst LEDs",
                        query=rrb.archetypes.DataframeQuery(timeline="rank"),
                    ),
                    rrb.TextLogView(origin="review/log", name="log"),
                ),
                row_shares=[1, 1, 1.4],
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


def _arrows(vec_W: np.ndarray, norm: np.ndarray) -> np.ndarray:
    """Residual arrows: the residual's direction at the LED, ARROW_M_PER_SIGMA per sigma."""
    n = np.linalg.norm(vec_W, axis=1, keepdims=True)
    unit = np.divide(vec_W, n, out=np.zeros_like(vec_W), where=n > 0)
    size = np.minimum(np.nan_to_num(norm), ARROW_CAP_SIGMA)
    return unit * (ARROW_M_PER_SIGMA * size)[:, None]


def _quaternions_xyzw(cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(half-axes sigma (n, 3), rotation quaternions xyzw (n, 4)) of 3x3 covariances."""
    from hiball_graph.geometry import quat_from_rotation

    evals, evecs = np.linalg.eigh(cov)
    evecs = evecs * np.where(np.linalg.det(evecs) < 0, -1.0, 1.0)[:, None, None]
    q = quat_from_rotation(evecs)  # wxyz
    return np.sqrt(np.maximum(evals, 0.0)), np.concatenate([q[:, 1:], q[:, :1]], axis=1)


class CalibrationRecorder:
    """Logs a calibration to a ``viz.recording.Recording`` as it proceeds: ``start`` (the
    inputs), ``progress`` (a ``calibrate`` progress callback: the cost of each iteration),
    ``result`` (the solution and its review)."""

    def __init__(self, recording) -> None:
        self.recording = recording
        self.rec = recording.rec
        self._k = 0  # iteration over all passes
        self._pass = None

    def start(self, data) -> None:
        import rerun as rr

        from hiball_graph.viz.recording import log_head, view_annotations

        rec = self.rec
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rec.log("world", view_annotations(), static=True)
        rec.log(
            "world/leds/nominal",
            rr.Points3D(data.nominal_leds, radii=0.003, colors=[150, 150, 150]),
            static=True,
        )
        rec.log(
            "world/poses/initial",
            rr.Points3D(data.initial_t, radii=0.006, colors=[120, 160, 255]),
            static=True,
        )
        log_head(rec, "world/head", data.head)
        rec.log(
            "review/log",
            rr.TextLog(
                f"{data.source}: {data.n_poses} poses, {data.n_sightings} sightings, "
                f"{data.n_leds} LEDs"
            ),
            static=False,
        )

    def progress(self, stage: str, it: int, cost: float) -> None:
        """``calibrate``'s progress callback: log10 of the cost on the ``iteration`` timeline,
        one series per pass; a marker where each pass starts."""
        import rerun as rr

        rec = self.rec
        if not stage.startswith("solve "):
            rec.set_time("iteration", sequence=self._k)
            rec.log("review/log", rr.TextLog(stage, level="WARN"))
            return
        p = int(stage.split()[1])
        rec.set_time("iteration", sequence=self._k)
        if p != self._pass:
            self._pass = p
            rec.log(f"plots/cost/pass_{p}", rr.SeriesLines(names=f"pass {p}"), static=True)
            rec.log("plots/cost/pass_start", rr.Scalars(np.log10(max(cost, 1e-300))))
            rec.log("review/log", rr.TextLog(f"pass {p} starts: cost {cost:.6g}"))
        rec.log(f"plots/cost/pass_{p}", rr.Scalars(np.log10(max(cost, 1e-300))))
        self._k += 1

    def replay(self, history) -> None:
        """Log a finished history as ``progress`` would have (recordings made afterwards)."""
        for r in history:
            self.progress(f"solve {r.solve_pass}", r.iteration, r.error)

    def result(self, data, result, rv: CalibrationReview, n_worst: int = N_WORST) -> None:
        import rerun as rr

        from hiball_graph.calibration.metrics import residual_vectors_world

        rec = self.rec
        rec.reset_time()
        rec.log(
            "plots/cost/pass_start",
            rr.SeriesPoints(names="pass starts", marker_sizes=6),
            static=True,
        )
        leds, seen = result.leds, result.led_seen
        sig = result.led_sigma
        lim = sigma_limits_mm(sig[:, 2], seen)
        colours = sigma_rgb(1e3 * sig[:, 2], lim)
        colours[~seen] = [255, 0, 0]
        flags = [result.led_flags.get(j, "") for j in range(data.n_leds)]
        rec.log(
            "world/leds/calibrated",
            rr.Points3D(leds, radii=0.004, colors=colours),
            rr.DynamicArchetype(
                "Led",
                components={
                    "led_id": np.arange(data.n_leds),
                    "sigma_x_mm": 1e3 * sig[:, 0],
                    "sigma_y_mm": 1e3 * sig[:, 1],
                    "sigma_z_mm": 1e3 * sig[:, 2],
                    "rms_whitened": rv.led_rms,
                    "rms_whitened_all": rv.led_rms_all,
                    "n_used": rv.led_n,
                    "n_rejected": rv.led_rejected,
                    "flag": flags,
                },
            ),
            static=True,
        )
        half, quat = _quaternions_xyzw(result.led_cov[seen])
        rec.log(
            "world/leds/sigma_ellipsoids",
            rr.Ellipsoids3D(
                centers=leds[seen],
                half_sizes=ELLIPSOID_SIGMAS * ELLIPSOID_MAGNIFY * half,
                quaternions=quat,
                colors=colours[seen],
                fill_mode="solid",
            ),
            static=True,
        )
        # poses and the head stepping through them
        pose_col = whitened_rgb(rv.pose_rms)
        rec.log(
            "world/poses/solved",
            rr.Points3D(result.t, radii=0.008, colors=pose_col),
            rr.DynamicArchetype(
                "Pose",
                components={
                    "pose_index": np.arange(data.n_poses),
                    "pose_id": data.pose_ids,
                    "rms_whitened": rv.pose_rms,
                    "n_used": rv.pose_n,
                    "n_rejected": rv.pose_rejected,
                    "bar_position": data.bar_position,
                    "station": data.station,
                },
            ),
            static=True,
        )
        idx = [rr.TimeColumn("pose", sequence=np.arange(data.n_poses))]
        rec.send_columns(
            "world/head",
            indexes=idx,
            columns=rr.Transform3D.columns(translation=result.t, mat3x3=result.R),
        )
        rec.send_columns(
            "plots/pose/rms_whitened",
            indexes=idx,
            columns=rr.Scalars.columns(scalars=np.nan_to_num(rv.pose_rms)),
        )
        rec.send_columns(
            "plots/pose/n_rejected",
            indexes=idx,
            columns=rr.Scalars.columns(scalars=rv.pose_rejected.astype(float)),
        )
        # every sighting's residual
        everything = np.ones(data.n_sightings, dtype=bool)
        vec = residual_vectors_world(data, result.R, result.t, leds, everything)
        arrows = _arrows(vec, rv.norm)
        col = whitened_rgb(rv.norm)
        origin = leds[data.led_id]

        def ids(m):
            return {
                "sighting_id": data.sighting_ids[m],
                "pose_id": data.pose_ids[data.pose_index[m]],
                "pose_index": data.pose_index[m],
                "led_id": data.led_id[m],
                "view": data.view[m],
                "whitened_u": rv.whitened[m, 0],
                "whitened_v": rv.whitened[m, 1],
                "whitened_norm": rv.norm[m],
            }

        for v in range(N_VIEWS):
            m = rv.used & (data.view == v)
            if not np.any(m):
                continue
            rec.log(
                f"world/residuals/view_{v:02d}",
                rr.Arrows3D(
                    origins=origin[m],
                    vectors=arrows[m],
                    colors=col[m],
                    class_ids=data.view[m],
                    radii=0.0008,
                ),
                rr.DynamicArchetype("Sighting", components=ids(m)),
                static=True,
            )
        m = ~rv.used
        if np.any(m):
            reasons = [rv.reason[k] for k in np.flatnonzero(m)]
            rec.log(
                "world/rejected",
                rr.Arrows3D(
                    origins=origin[m],
                    vectors=arrows[m],
                    colors=[255, 0, 0],
                    class_ids=data.view[m],
                    radii=0.0015,
                    labels=reasons,
                    show_labels=False,
                ),
                rr.DynamicArchetype("Sighting", components={**ids(m), "reason": reasons}),
                static=True,
            )
        worst = rv.worst_sightings(n_worst)
        worst_leds = rv.worst_leds(n_worst)
        status = ["used" if rv.used[k] else f"rejected: {rv.reason[k]}" for k in worst]
        rec.log(
            "world/worst_sightings",
            rr.Points3D(
                origin[worst],
                radii=0.02,
                colors=[255, 0, 255],
                labels=[f"#{r + 1} s{data.sighting_ids[k]}" for r, k in enumerate(worst)],
            ),
            static=True,
        )
        # bars
        rec.log("bars/view_rms_whitened", rr.BarChart(np.nan_to_num(rv.view_rms)), static=True)
        rec.log("bars/view_rejected", rr.BarChart(rv.view_rejected.astype(float)), static=True)
        rec.log("bars/pose_rms_whitened", rr.BarChart(np.nan_to_num(rv.pose_rms)), static=True)
        # tables (one row per rank)
        ranks = [rr.TimeColumn("rank", sequence=np.arange(1, len(worst) + 1))]
        rec.send_columns(
            "review/worst_sightings",
            indexes=ranks,
            columns=rr.DynamicArchetype.columns(
                archetype="WorstSighting", components={**ids(worst), "status": status}
            ),
        )
        ranks = [rr.TimeColumn("rank", sequence=np.arange(1, len(worst_leds) + 1))]
        rec.send_columns(
            "review/worst_leds",
            indexes=ranks,
            columns=rr.DynamicArchetype.columns(
                archetype="WorstLed",
                components={
                    "led_id": worst_leds,
                    "rms_whitened_all": rv.led_rms_all[worst_leds],
                    "max_whitened_norm": rv.led_max_norm[worst_leds],
                    "n_used": rv.led_n[worst_leds],
                    "n_rejected": rv.led_rejected[worst_leds],
                    "sigma_z_mm": 1e3 * sig[worst_leds, 2],
                },
            ),
        )
        rec.log(
            "review/summary",
            rr.TextDocument(
                review_markdown(data, result, rv, n_worst), media_type=rr.MediaType.MARKDOWN
            ),
            static=True,
        )


def review_markdown(data, result, rv: CalibrationReview, n_worst: int = N_WORST) -> str:
    """The text panel: the scales, then the worst sightings, LEDs, views and poses, the
    rejected sightings and the flagged LEDs."""
    from hiball_graph.viz.recording import markdown_table

    s = result.summary
    lim = sigma_limits_mm(result.led_sigma[:, 2], result.led_seen)
    out = [
        "# Calibration review",
        f"{'usable' if s.usable else 'NOT usable'}: {'; '.join(s.reasons)}. "
        f"{s.n_used} sightings used, {s.n_removed} rejected; whitened RMS {s.whitened_rms:.3f}.",
        "",
        "## Legend",
        f"- Residual arrows (`world/residuals/view_VV`, one entity per view; rejected in red "
        f"under `world/rejected`): at the LED, in the direction of the residual, "
        f"{1e3 * ARROW_M_PER_SIGMA:g} mm per sigma of whitened size (capped at "
        f"{ARROW_CAP_SIGMA:g} sigma); colour = whitened size sqrt(wu² + wv²) on the fixed scale "
        f"0..{WHITENED_MAX:g} sigma ({WHITENED_CMAP}: dark = consistent, yellow = 5 sigma or "
        "more). Hover an arrow for its sighting, pose, LED and view ids (`Sighting:*`).",
        f"- LEDs (`world/leds/calibrated`): colour = sigma_z, {_sigma_scale_text(lim)}; red = "
        f"unseen. Ellipsoids: {ELLIPSOID_SIGMAS:g}-sigma (ceiling frame) drawn "
        f"{ELLIPSOID_MAGNIFY:g} times larger.",
        "- Poses (`world/poses/solved`): colour = whitened RMS of the pose's sightings (same "
        "0..5 scale); the head (`world/head`) steps through the poses on the `pose` timeline.",
        "- Cost: log10 of ½Σ‖whitened‖² per iteration, one series per pass, a point where each "
        "pass starts (`iteration` timeline).",
        "",
        f"## {n_worst} worst sightings (whitened size at the final estimate, rejected included)",
    ]
    rows = []
    for r, k in enumerate(rv.worst_sightings(n_worst)):
        rows.append(
            [
                r + 1,
                int(data.sighting_ids[k]),
                int(data.pose_ids[data.pose_index[k]]),
                int(data.led_id[k]),
                int(data.view[k]),
                float(rv.norm[k]),
                float(rv.whitened[k, 0]),
                float(rv.whitened[k, 1]),
                "used" if rv.used[k] else f"rejected: {rv.reason[k]}",
            ]
        )
    out.append(
        markdown_table(
            ["rank", "sighting", "pose", "LED", "view", "size (sigma)", "wu", "wv", "status"], rows
        )
    )
    out += ["", f"## {n_worst} worst LEDs (whitened RMS of all their sightings)"]
    rows = [
        [
            r + 1,
            int(j),
            float(rv.led_rms_all[j]),
            float(rv.led_max_norm[j]),
            int(rv.led_n[j]),
            int(rv.led_rejected[j]),
            float(1e3 * result.led_sigma[j, 2]),
            result.led_flags.get(int(j), ""),
        ]
        for r, j in enumerate(rv.worst_leds(n_worst))
    ]
    out.append(
        markdown_table(
            ["rank", "LED", "RMS sigma", "max size", "used", "rejected", "sigma_z mm", "flag"], rows
        )
    )
    out += ["", "## Views (whitened RMS of the used sightings, worst first)"]
    order = np.argsort(-np.nan_to_num(rv.view_rms, nan=-1.0))
    out.append(
        markdown_table(
            ["view", "lens -> sensor", "RMS sigma", "used", "rejected"],
            [
                [
                    int(v),
                    f"{VIEWS[v][0]} -> {VIEWS[v][1]}",
                    float(rv.view_rms[v]),
                    int(rv.view_n[v]),
                    int(rv.view_rejected[v]),
                ]
                for v in order[:10]
            ],
        )
    )
    out += ["", "## Poses (whitened RMS of the used sightings, worst first)"]
    order = np.argsort(-np.nan_to_num(rv.pose_rms, nan=-1.0))
    out.append(
        markdown_table(
            ["pose index", "pose id", "bar position", "station", "RMS sigma", "used", "rejected"],
            [
                [
                    int(i),
                    int(data.pose_ids[i]),
                    int(data.bar_position[i]),
                    int(data.station[i]),
                    float(rv.pose_rms[i]),
                    int(rv.pose_n[i]),
                    int(rv.pose_rejected[i]),
                ]
                for i in order[:10]
            ],
        )
    )
    out += ["", f"## Rejected sightings ({s.n_removed})"]
    out.append(
        markdown_table(
            ["sighting", "pose", "LED", "view", "reason"],
            [[r.sighting_id, r.pose_id, r.led_id, r.view, r.reason] for r in result.removed[:100]],
        )
    )
    if s.n_removed > 100:
        out.append(f"... and {s.n_removed - 100} more (report.json lists them all)")
    out += ["", f"## Flagged LEDs ({len(result.led_flags)})"]
    out.append(
        markdown_table(
            ["LED", "why"], [[j, why] for j, why in list(result.led_flags.items())[:100]]
        )
    )
    return "\n".join(out) + "\n"


def write_rrd(path: str | Path, data, result, rv: CalibrationReview, live=None) -> Path:
    """A calibration recording made after the fact (the command records as it solves)."""
    from hiball_graph.viz.recording import Recording

    with Recording("hiball-calibration", calibration_blueprint(), live=live) as recording:
        rec = CalibrationRecorder(recording)
        rec.start(data)
        rec.replay(result.history)
        rec.result(data, result, rv)
        return recording.save(path)


# -- PLY ----------------------------------------------------------------------------------------
def write_ply(
    path: str | Path,
    leds: np.ndarray,
    sigma: np.ndarray,
    seen: np.ndarray | None = None,
    shape_sigma: np.ndarray | None = None,
) -> Path:
    """Binary little-endian PLY of the LEDs (m, ceiling frame): x y z (double), red green blue
    (uchar; sigma_z on the robust scale of the plots, stated in the header), led_id (int),
    sigma_x/y/z and shape_sigma_x/y/z (float, m), seen (uchar). Readable by open3d
    (``o3d.t.io.read_point_cloud`` keeps the extra properties) and any PLY reader."""
    leds = np.asarray(leds, dtype=float)
    n = len(leds)
    seen = np.ones(n, dtype=bool) if seen is None else np.asarray(seen, dtype=bool)
    shape_sigma = sigma if shape_sigma is None else shape_sigma
    lim = sigma_limits_mm(sigma[:, 2], seen)
    colours = sigma_rgb(1e3 * sigma[:, 2], lim)
    fields = [
        ("x", "<f8"),
        ("y", "<f8"),
        ("z", "<f8"),
        ("red", "u1"),
        ("green", "u1"),
        ("blue", "u1"),
        ("led_id", "<i4"),
        ("sigma_x", "<f4"),
        ("sigma_y", "<f4"),
        ("sigma_z", "<f4"),
        ("shape_sigma_x", "<f4"),
        ("shape_sigma_y", "<f4"),
        ("shape_sigma_z", "<f4"),
        ("seen", "u1"),
    ]
    rows = np.zeros(n, dtype=fields)
    for k, name in enumerate("xyz"):
        rows[name] = leds[:, k]
        rows[f"sigma_{name}"] = sigma[:, k]
        rows[f"shape_sigma_{name}"] = shape_sigma[:, k]
    rows["red"], rows["green"], rows["blue"] = colours.T
    rows["led_id"] = np.arange(n)
    rows["seen"] = seen
    ply_type = {"<f8": "double", "u1": "uchar", "<i4": "int", "<f4": "float"}
    header = [
        "ply",
        "format binary_little_endian 1.0",
        "comment hiball-graph calibrated ceiling: positions and sigmas in m, ceiling frame",
        "comment sigma_*: 1-sigma per axis in the ceiling frame (as ceiling.csv); shape_sigma_*: "
        "relative to the best rigid fit (as ceiling_shape_sigma.csv)",
        f"comment colour: sigma_z on {_sigma_scale_text(lim)} over the seen LEDs",
        f"element vertex {n}",
        *[f"property {ply_type[t]} {name}" for name, t in fields],
        "end_header",
    ]
    body = ("\n".join(header) + "\n").encode("ascii") + rows.tobytes()
    atomic_write_bytes(Path(path), body)
    return Path(path)
