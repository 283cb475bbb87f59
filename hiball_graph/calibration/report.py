"""The calibration report: ``report.json`` content, headline grade and a short human summary.

Fields are documented in ``docs/calibration_report.md``. Units: SI in field names ending in
``_m``/``_s``/``_rad``; ``_mm``, ``_urad``, ``_deg`` where they say so.

Grade (headline), from the bar metric (thesis §4.2.4) and the residual consistency:
- D: the summary says the result is not usable (no convergence, residuals inconsistent with the
  sigmas, too many rejections, non-finite values).
- A: bar max error <= 0.10 mm and whitened residual RMS in [0.7, 1.3].
- B: bar max error <= 0.50 mm (the thesis's requirement, table 1.1) and whitened RMS <= 1.5.
- C: anything else that is usable. Without bar pairs the grade is at best B (scale unverified).
"""

from __future__ import annotations

import numpy as np

from hiball_graph.calibration.metrics import per_view_rms
from hiball_graph.calibration.problem import CampaignData
from hiball_graph.calibration.solve import CalibrationResult

GRADE_A_BAR_M = 0.10e-3
GRADE_B_BAR_M = 0.50e-3


def grade(result: CalibrationResult) -> tuple[str, str]:
    """(letter, why) of the rule in the module docstring."""
    s = result.summary
    if not s.usable:
        return "D", "not usable: " + "; ".join(s.reasons)
    w = s.whitened_rms
    if s.bar_max_m is None:
        if 0.7 <= w <= 1.3:
            return "B", f"no bar to check the scale; whitened RMS {w:.2f}"
        return "C", f"no bar to check the scale; whitened RMS {w:.2f} outside [0.7, 1.3]"
    bar = 1e3 * s.bar_max_m
    if s.bar_max_m <= GRADE_A_BAR_M and 0.7 <= w <= 1.3:
        return "A", f"bar max {bar:.3f} mm <= 0.10 mm, whitened RMS {w:.2f}"
    if s.bar_max_m <= GRADE_B_BAR_M and w <= 1.5:
        return "B", f"bar max {bar:.3f} mm <= 0.50 mm, whitened RMS {w:.2f}"
    return "C", f"bar max {bar:.3f} mm, whitened RMS {w:.2f}"


def _frame_fields(result: CalibrationResult) -> dict | None:
    """The ceiling frame's own uncertainty (why ceiling.csv sigmas exceed the shape sigmas)."""
    fs = result.frame_sigma
    if fs is None:
        return None
    origin, axes = fs
    reach = float(np.max(np.linalg.norm(result.leds[result.led_seen], axis=1), initial=0.0))
    return {
        "defined_by": "origin LED 0, x along the first row, y along the first column (docs/system.md: frames)",
        "origin_sigma_mm": [float(x) for x in 1e3 * origin],
        "axes_sigma_mrad": [float(x) for x in 1e3 * axes],
        "max_lever_arm_m": reach,
        "rotation_sigma_at_max_lever_arm_mm": float(1e3 * reach * np.max(axes)),
    }


def build_report(
    data: CampaignData,
    result: CalibrationResult,
    truth_comparison: dict | None = None,
    inputs: dict | None = None,
) -> dict:
    """JSON-ready report (see docs/calibration_report.md)."""
    s = result.summary
    letter, why = grade(result)
    views = per_view_rms(data, np.nan_to_num(result.residuals), result.used)
    sig = result.led_sigma
    seen = result.led_seen
    report = {
        "format": "hiball-calibration-report",
        "version": 1,
        "inputs": inputs or {"source": data.source},
        "grade": letter,
        "grade_reason": why,
        "usable": s.usable,
        "usable_reasons": list(s.reasons),
        "options": {k: v for k, v in result.options.__dict__.items()},
        "solver": {
            "optimizer": s.optimizer,
            "bar": s.bar,
            "gauge": s.gauge,
            "initial_cost": s.initial_error,
            "final_cost": s.final_error,
            "iterations": s.iterations,
            "termination": s.termination,
            "cost_per_iteration": [
                {"pass": r.solve_pass, "iteration": r.iteration, "cost": r.error}
                for r in result.history
            ],
        },
        "sightings": {
            "total": s.n_sightings,
            "used": s.n_used,
            "removed": s.n_removed,
            "whitened_rms": s.whitened_rms,
            "removed_list": [
                {
                    "sighting_id": r.sighting_id,
                    "pose_id": r.pose_id,
                    "led_id": r.led_id,
                    "view": r.view,
                    "whitened_uv": list(r.whitened),
                    "reason": r.reason,
                }
                for r in result.removed
            ],
        },
        "per_view_rms": views,
        "leds": {
            "total": s.n_leds,
            "seen": s.n_leds_seen,
            "flagged": [{"led_id": j, "reason": why} for j, why in result.led_flags.items()],
            "sigma_median_mm": [float(x) for x in 1e3 * np.median(sig[seen], axis=0)]
            if seen.any()
            else None,
            "sigma_max_mm": [float(x) for x in 1e3 * np.max(sig[seen], axis=0)]
            if seen.any()
            else None,
            "shape_sigma_median_mm": [
                float(x)
                for x in 1e3
                * np.median(np.sqrt(np.einsum("nii->ni", result.led_cov_shape[seen])), 0)
            ]
            if seen.any()
            else None,
            "shape_sigma_max_mm": [float(x) for x in 1e3 * np.max(result.led_sigma_shape[seen], 0)]
            if seen.any()
            else None,
            "frame": _frame_fields(result),
        },
        "bar": {
            "scale_factor": s.bar_scale,
            "scale_applied": s.bar_scale_applied,
            "scale_sigma": result.scale_sigma,
            "n_distances": result.bar_final.n_pairs,
            "max_mm": None if s.bar_max_m is None else 1e3 * s.bar_max_m,
            "rms_mm": None if s.bar_rms_m is None else 1e3 * s.bar_rms_m,
            "initial_max_mm": None if s.bar_max_initial_m is None else 1e3 * s.bar_max_initial_m,
            "initial_rms_mm": None
            if result.bar_initial.rms_m() is None
            else 1e3 * result.bar_initial.rms_m(),
            "per_pair": result.bar_final.per_pair(),
        },
        "bar_translations_m": {
            f"{o}/{s}": [float(x) for x in v] for (o, s), v in result.bar_translations.items()
        },
        "runtime_s": s.runtime_s,
    }
    if truth_comparison:
        report["truth"] = {k: v for k, v in truth_comparison.items() if not k.startswith("_")}
    return report


def _xyz(v) -> str:
    return "/".join(f"{x:.3g}" for x in v)


def human_summary(report: dict) -> str:
    """A few lines for stdout."""
    s, b, sol = report["sightings"], report["bar"], report["solver"]
    lines = [
        f"grade {report['grade']}: {report['grade_reason']}",
        f"  {'usable' if report['usable'] else 'NOT usable'}: {'; '.join(report['usable_reasons'])}",
        f"  {sol['optimizer']}, bar {sol['bar']}, gauge {sol['gauge']}: cost "
        f"{sol['initial_cost']:.6g} -> {sol['final_cost']:.6g} in {sol['iterations']} iterations",
        f"  sightings {s['used']} used, {s['removed']} removed; whitened RMS {s['whitened_rms']:.3f}",
        f"  LEDs {report['leds']['seen']}/{report['leds']['total']} seen, "
        f"{len(report['leds']['flagged'])} flagged",
    ]
    if b["max_mm"] is not None:
        lines.append(
            f"  bar: max {b['max_mm']:.4f} mm, RMS {b['rms_mm']:.4f} mm over {b['n_distances']} "
            f"distances (before: max {b['initial_max_mm']:.3f} mm); scale factor "
            f"{b['scale_factor']:.8f}{' (applied)' if b['scale_applied'] else ''}"
        )
    lf = report["leds"]
    if lf.get("frame") and lf.get("sigma_median_mm") and lf.get("shape_sigma_median_mm"):
        f = lf["frame"]
        lines.append(
            f"  LED sigma median: {_xyz(lf['shape_sigma_median_mm'])} mm for the shape "
            f"(ceiling_shape_sigma.csv), {_xyz(lf['sigma_median_mm'])} mm in the ceiling frame "
            "(ceiling.csv), which adds the frame's own uncertainty:"
        )
        lines.append(
            f"    frame (LED 0, first row, first column): origin {_xyz(f['origin_sigma_mm'])} mm, "
            f"axes {_xyz(f['axes_sigma_mrad'])} mrad "
            f"(= {f['rotation_sigma_at_max_lever_arm_mm']:.2f} mm at {f['max_lever_arm_m']:.1f} m)"
        )
    if b.get("scale_sigma") is not None:
        lines.append(
            f"  bar scale factor sigma {1e6 * b['scale_sigma']:.0f} ppm (in the LED sigmas)"
        )
    t = report.get("truth", {})
    if "leds_ceiling_frame" in t:
        c, sh = t["leds_ceiling_frame"], t["leds_shape"]

        def pct(x, what):
            return "" if x is None else f", {100 * x:.2f} % {what}"

        lines.append(
            f"  vs truth, ceiling frame: RMS {c['rms_mm']:.3f} mm, max {c['max_mm']:.3f} mm"
            + pct(c["fraction_inside_3sigma_per_axis"], "inside 3 sigma per axis")
        )
        lines.append(
            f"  vs truth, shape (rigid fit): RMS {sh['rms_mm']:.3f} mm, max {sh['max_mm']:.3f} mm"
            + pct(sh["fraction_inside_3sigma_per_axis"], "inside 3 sigma per axis")
            + pct(sh["fraction_inside_3sigma_mahalanobis"], "Mahalanobis")
        )
    lines.append(f"  runtime {report['runtime_s'].get('total', float('nan')):.1f} s")
    return "\n".join(lines)
