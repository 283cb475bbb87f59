"""Figures of merit of the intrinsic calibration, in the form of thesis table 5.7 (§5.3.4).

- ``compare_models``: every model of ``calibrate.MODELS`` on the same readings.
- ``distance_holdout``: fit on all LED distances but one, then evaluate the held-out distance with
  the tables interpolated in distance (``HeadModel.ideal_from_measured``): how the model + tables
  generalize to a distance they were not fitted at, which is what tracking needs.
- ``table57_markdown`` / ``per_view_markdown``: the tables of the report (per-axis RMS, sensor
  units, and in units of the noise floor).
- ``intrinsics_report``: the whole report of ``hiball intrinsics`` (``IntrinsicsReport``: the
  Markdown, ``summary.json``'s dictionary, the residuals the plots need).

Truth: the estimator never sees it. A simulation's truth (``IntrinsicsTruth``: the true head,
axis offset and noise-free readings), built by the caller that names the truth dataset, is only
compared with (``truth_section``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from hiball_graph.geometry import angle_between_rotations
from hiball_graph.head import N_VIEWS, VIEWS, HeadModel
from hiball_graph.intrinsics.calibrate import (
    MODELS,
    GoniometerData,
    IntrinsicsOptions,
    IntrinsicsResult,
    calibrate_intrinsics,
    predict,
    residual_stats,
)
from hiball_graph.intrinsics.downstream import (
    compare_at_tracking_distances,
    tracking_distance_markdown,
)

__all__ = [
    "MODEL_LABELS",
    "HoldoutResult",
    "IntrinsicsReport",
    "IntrinsicsTruth",
    "compare_models",
    "distance_holdout",
    "intrinsics_report",
    "per_view_markdown",
    "table57_markdown",
    "truth_section",
]

MODEL_LABELS = {
    "unc": "UNC K Rθ Rcap Tcp (eq. 3.17)",
    "revised": "revised K' R'cap T'cp (eq. 5.11)",
    "revised+axis": "revised + goniometer axis offset",
}


@dataclass(frozen=True)
class HoldoutResult:
    """RMS (sensor units, per axis) at a held-out distance, without and with interpolated tables."""

    distance_m: float
    rms_no_tables: float
    rms_tables: float
    n: int


def compare_models(
    data,
    start,
    options: IntrinsicsOptions,
    models: tuple[str, ...] = MODELS,
    progress: Callable[[str], None] | None = None,
) -> dict[str, IntrinsicsResult]:
    """``calibrate_intrinsics`` for each model (same options otherwise, tables on)."""
    return {
        m: calibrate_intrinsics(data, start, replace(options, model=m, tables=True), progress)
        for m in models
    }


def distance_holdout(
    data: GoniometerData,
    start,
    options: IntrinsicsOptions,
    held_distance_m: float | None = None,
    progress: Callable[[str], None] | None = None,
) -> HoldoutResult | None:
    """Fit without one inner distance (default: the middle one), evaluate there; None if fewer
    than three distances."""
    ds = data.distances
    if len(ds) < 3:
        return None
    held = float(ds[len(ds) // 2]) if held_distance_m is None else float(held_distance_m)
    test = data.distance == held
    res = calibrate_intrinsics(data.subset(~test), start, replace(options, tables=True), progress)
    t = data.subset(test)
    delta = res.axis_offset_m or 0.0
    pred = predict(res.head, t, delta)
    ideal = res.head.ideal_from_measured(t.view, t.uv, t.distance)
    return HoldoutResult(
        held,
        residual_stats(pred - t.uv, t.sigma, t.view, t.distance).rms,
        residual_stats(ideal - pred, t.sigma, t.view, t.distance).rms,
        len(t),
    )


def _f(x: float | None, scale: float = 1e4) -> str:
    return "—" if x is None or not np.isfinite(x) else f"{x * scale:.3f}"


def table57_markdown(
    results: dict[str, IntrinsicsResult],
    floor: float,
    holdouts: dict[str, HoldoutResult | None] | None = None,
    true_floor: float | None = None,
) -> str:
    """Markdown table like thesis table 5.7 (RMS per axis in 1e-4 sensor units and / floor)."""
    lines = [
        "| model | RMS without tables | with tables (in-sample) | with tables (2-fold) | "
        "held-out distance, without / with tables | × floor (without / with) |",
        "|---|---|---|---|---|---|",
    ]
    for m, r in results.items():
        h = (holdouts or {}).get(m)
        with_t = r.stats_tables.rms if r.stats_tables else None
        hold = r.stats_tables_holdout.rms if r.stats_tables_holdout else None
        hd_txt = (
            "—" if h is None else f"{_f(h.rms_no_tables)} / {_f(h.rms_tables)} ({h.distance_m:g} m)"
        )
        ratio = f"{r.stats_no_tables.rms / floor:.2f} / " + (
            "—" if with_t is None else f"{with_t / floor:.3f}"
        )
        lines.append(
            f"| {MODEL_LABELS.get(m, m)} | {_f(r.stats_no_tables.rms)} | {_f(with_t)} | {_f(hold)} | "
            f"{hd_txt} | {ratio} |"
        )
    note = (
        f"\n\nUnits: 1e-4 normalized sensor units, RMS per axis. Noise floor sqrt(mean σ²) of the "
        f"readings' standard errors: {_f(floor)}"
    )
    if true_floor is not None:
        note += f"; RMS of the simulated noise itself (truth): {_f(true_floor)}"
    return "\n".join(lines) + note + ".\n"


def per_view_markdown(results: dict[str, IntrinsicsResult]) -> str:
    """Per-view RMS (1e-4 sensor units) without / with tables for each model."""
    names = list(results)
    head = "| view (lens→sensor) | " + " | ".join(f"{MODEL_LABELS.get(m, m)}" for m in names) + " |"
    lines = [head, "|---|" + "---|" * len(names)]
    for v in range(N_VIEWS):
        cells = []
        for m in names:
            r = results[m]
            a = r.stats_no_tables.per_view[v]
            b = r.stats_tables.per_view[v] if r.stats_tables else None
            cells.append(f"{_f(a)} / {_f(b)}")
        lens, sensor = VIEWS[v]
        lines.append(f"| {v} ({lens}→{sensor}) | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


@dataclass(frozen=True)
class IntrinsicsTruth:
    """A simulation's truth, for comparison only: the true head model, the goniometer's true
    axis offset (m), the noise-free (distorted) measurement of every reading (N, 2) and, when
    known, the true measurement function (views, p_H) -> (u, v) (for the tracking distances)."""

    head: HeadModel
    axis_offset_m: float
    clean_uv: np.ndarray
    measure: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None


def truth_section(
    result: IntrinsicsResult, data: GoniometerData, truth: IntrinsicsTruth
) -> tuple[str, dict, float]:
    """(Markdown, JSON fields, noise RMS) of the errors against the truth: lens centres and
    sensor rotations (revised model), axis offset, and the RMS of the noise itself (measured -
    noise-free)."""
    true_model, delta_true = truth.head, truth.axis_offset_m
    true_floor = float(np.sqrt(np.mean((data.uv - truth.clean_uv) ** 2)))
    out: dict = {"noise_rms_truth": true_floor, "axis_offset_true_m": delta_true}
    lines = ["## Against the simulation truth", ""]
    if result.head.model == "revised":
        err = result.head.lens_centres - true_model.lens_centres
        rot = angle_between_rotations(result.head.sensor_rotations, true_model.sensor_rotations)
        out["lens_centre_error_m"] = err.tolist()
        out["lens_centre_error_max_m"] = float(np.max(np.linalg.norm(err, axis=1)))
        out["sensor_rotation_error_rad"] = rot.tolist()
        lines.append("| lens | error x, y, z (µm) | norm (µm) | marginal σ (µm) |")
        lines.append("|---|---|---|---|")
        for k in range(6):
            sig = (
                ", ".join(f"{s * 1e6:.2f}" for s in result.lens_centre_sigma_m[k])
                if result.lens_centre_sigma_m is not None
                else "—"
            )
            lines.append(
                f"| {k} | {', '.join(f'{e * 1e6:.2f}' for e in err[k])} | "
                f"{np.linalg.norm(err[k]) * 1e6:.2f} | {sig} |"
            )
        lines.append("")
        lines.append(
            "Sensor rotation errors (mrad): " + ", ".join(f"{r * 1e3:.3f}" for r in rot) + "."
        )
    if result.axis_offset_m is not None:
        e = result.axis_offset_m - delta_true
        out["axis_offset_error_m"] = e
        lines.append(
            f"Axis offset: estimated {result.axis_offset_m * 1e6:.2f} µm "
            f"(σ {result.axis_offset_sigma_m * 1e6:.2f} µm), true {delta_true * 1e6:.2f} µm, "
            f"error {e * 1e6:.2f} µm."
        )
    lines.append(f"RMS of the simulated noise itself: {true_floor * 1e4:.3f}e-4.")
    return "\n".join(lines) + "\n", out, true_floor


@dataclass(frozen=True)
class IntrinsicsReport:
    """The report of one intrinsic calibration: ``markdown`` (report.md), ``summary``
    (summary.json), the models compared, the residuals of the chosen model without and with its
    tables (N, 2) and its axis offset (m, 0 if not estimated), for the plots."""

    result: IntrinsicsResult
    results: dict[str, IntrinsicsResult]
    markdown: str
    summary: dict
    residuals_no_tables: np.ndarray
    residuals_tables: np.ndarray
    axis_offset_m: float

    def line(self, model: str) -> str:
        """One printed line: RMS without / with tables, the floor, the axis offset."""
        r = self.result
        with_tables = (
            f"{r.stats_tables.rms * 1e4:.3f}e-4 with" if r.stats_tables else "no tables fitted"
        )
        return (
            f"intrinsics ({model}): RMS {r.stats_no_tables.rms * 1e4:.3f}e-4 without tables, "
            f"{with_tables} (floor {r.noise_floor * 1e4:.3f}e-4)"
            + (
                f", axis offset {r.axis_offset_m * 1e6:.2f} µm"
                if r.axis_offset_m is not None
                else ""
            )
        )


def intrinsics_report(
    data: GoniometerData,
    start: HeadModel,
    options: IntrinsicsOptions,
    result: IntrinsicsResult,
    compare: bool = True,
    truth: IntrinsicsTruth | None = None,
    names: dict[str, str] | None = None,
    progress: Callable[[str], None] | None = None,
    input_warnings: list[dict] | None = None,
) -> IntrinsicsReport:
    """The report of ``result`` (``options.model`` on ``data`` from ``start``): with
    ``compare``, every other model of ``MODELS`` and a distance hold-out per model (thesis
    table 5.7); residual statistics; the truth comparison when given. ``names``: 'dataset',
    'head' (the written head model, in the summary) and 'head_in_report' (in the Markdown);
    ``input_warnings``: the inputs' plausibility warnings, for the summary."""
    names = {"dataset": "<dataset>", "head": "<head>", **(names or {})}
    names.setdefault("head_in_report", names["head"])
    say = progress or (lambda _msg: None)
    model = options.model
    if compare:
        others = tuple(m for m in MODELS if m != model)
        say("comparison models: " + ", ".join(others))
        results = {model: result, **compare_models(data, start, options, others)}
        results = {m: results[m] for m in MODELS}
        holdouts = {}
        for m in results:
            say(f"distance hold-out, {m}")
            holdouts[m] = distance_holdout(data, start, replace(options, model=m))
    else:
        results, holdouts = {model: result}, {}
    delta = result.axis_offset_m or 0.0
    pred = predict(result.head, data, delta)
    res0 = pred - data.uv
    res1 = pred - result.head.ideal_from_measured(data.view, data.uv, data.distance)
    truth_md, truth_json, true_floor = "", {}, None
    if truth is not None:
        truth_md, truth_json, true_floor = truth_section(result, data, truth)
    heads = {m: r.head for m, r in results.items()}
    downstream = compare_at_tracking_distances(
        heads, model, None if truth is None else truth.measure
    )
    md = [
        f"# Intrinsic calibration report: {names['dataset']}",
        "",
        f"Model written: {model} ({names['head_in_report']}); {len(data)} readings; "
        f"usable: {result.usable} ({result.reason}); LM iterations {result.iterations}, "
        f"graph error {result.initial_error:.4g} → {result.final_error:.4g}.",
        "",
        "## Reprojection RMS (like thesis table 5.7)",
        "",
        table57_markdown(results, result.noise_floor, holdouts, true_floor),
        "## Per view (1e-4 sensor units, without / with tables)",
        "",
        per_view_markdown(results),
        tracking_distance_markdown(downstream, model, MODEL_LABELS),
        truth_md,
    ]
    if result.axis_offset_m is not None and truth is None:
        md.append(f"Axis offset: {result.axis_offset_m * 1e6:.2f} µm.\n")
    summary = {
        "model": model,
        "head": names["head"],
        "n_readings": len(data),
        "usable": result.usable,
        "reason": result.reason,
        "noise_floor": result.noise_floor,
        "axis_offset_m": result.axis_offset_m,
        "axis_offset_sigma_m": result.axis_offset_sigma_m,
        "models": {
            m: {
                "no_tables": r.stats_no_tables.to_dict(),
                "tables": r.stats_tables.to_dict() if r.stats_tables else None,
                "tables_2fold": r.stats_tables_holdout.to_dict()
                if r.stats_tables_holdout
                else None,
                "distance_holdout": None if holdouts.get(m) is None else holdouts[m].__dict__,
            }
            for m, r in results.items()
        },
        "tracking_distances": {
            g: {m: d.to_dict() for m, d in x.items()} for g, x in downstream.items()
        },
        "truth": truth_json or None,
        "input_warnings": list(input_warnings or []),
    }
    return IntrinsicsReport(result, results, "\n".join(md), summary, res0, res1, delta)
