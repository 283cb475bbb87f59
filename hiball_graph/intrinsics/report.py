"""Figures of merit of the intrinsic calibration, in the form of thesis table 5.7 (§5.3.4).

- ``compare_models``: every model of ``calibrate.MODELS`` on the same readings.
- ``distance_holdout``: fit on all LED distances but one, then evaluate the held-out distance with
  the tables interpolated in distance (``HeadModel.ideal_from_measured``): how the model + tables
  generalize to a distance they were not fitted at, which is what tracking needs.
- ``table57_markdown`` / ``per_view_markdown``: the tables of the report (per-axis RMS, sensor
  units, and in units of the noise floor).

No truth here: comparisons with a truth dataset belong to the command that names it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from hiball_graph.head import N_VIEWS, VIEWS
from hiball_graph.intrinsics.calibrate import (
    MODELS,
    GoniometerData,
    IntrinsicsOptions,
    IntrinsicsResult,
    calibrate_intrinsics,
    predict,
    residual_stats,
)

__all__ = [
    "MODEL_LABELS",
    "HoldoutResult",
    "compare_models",
    "distance_holdout",
    "per_view_markdown",
    "table57_markdown",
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
