"""The calibration report: ``report.json`` content, headline grade and a short human summary.

Fields are documented in ``docs/calibration_report.md``. Units: SI in field names ending in
``_m``/``_s``/``_rad``; ``_mm``, ``_urad``, ``_deg`` where they say so.

The grade rests on evidence the solve did not fit (docs/calibration_report.md: grade):

- the *predicted* pose error (``prediction``): what the map's whole uncertainty (the world frame
  and the bar scale included) does to synthetic validation poses over the working volume, as
  the largest error over those poses in 95 % of the map's draws, against the requirement of
  thesis table 1.1 (0.5 mm, 0.1°);
- the bar's distances (in-sample: the poses were solved with the map, and the scale was fitted
  to them), as the RMS they leave *unexplained* once the poses' own noise and the bar's stated
  play are removed in quadrature (``scale.BarEvidence``): a real bar's play does not count
  against the map, a model error does;
- with ``--validate DATASET`` (held out: not used by the solve), that dataset's poses solved
  on the map: its bar metric (max, against the requirement) and its resection residuals.

Grades: D not usable (the summary says why). A: whitened residual RMS in [0.7, 1.3], predicted
pose error within the requirement, unexplained bar RMS <= ``GRADE_A_BAR_EXCESS_M`` (0.05 mm)
and the held-out figures (when given) within the requirement. B: predicted pose error within
twice the requirement, unexplained bar RMS <= ``GRADE_B_BAR_EXCESS_M`` (0.25 mm), whitened RMS
<= 1.5, held-out bar within twice the requirement. C: anything else that is usable. Without bar
pairs or without covariances (no prediction) the grade is at best B.
"""

from __future__ import annotations

import math

import numpy as np

from hiball_graph.bar import REQUIREMENT_ORIENTATION_RAD, REQUIREMENT_POSITION_M
from hiball_graph.calibration.metrics import per_view_rms
from hiball_graph.calibration.model_report import (
    head_lines,
    head_refinement_fields,
    led_model_fields,
    led_model_lines,
)
from hiball_graph.calibration.problem import CampaignData
from hiball_graph.calibration.solve import CalibrationResult

GRADE_A_BAR_EXCESS_M = 0.05e-3
GRADE_B_BAR_EXCESS_M = 0.25e-3
HELD_OUT_RMS_LIMIT = 1.5  # median normalized resection residual RMS of the held-out poses


def _evidence(result: CalibrationResult, held_out: dict | None) -> tuple[dict, list[str]]:
    """{name: level} with level 'A', 'B' or 'C' for each piece of evidence, and the words."""
    levels: dict[str, str] = {}
    words: list[str] = []
    w = result.summary.whitened_rms
    levels["residuals"] = "A" if 0.7 <= w <= 1.3 else "B" if w <= 1.5 else "C"
    words.append(f"whitened RMS {w:.2f}")
    pred = result.prediction
    if pred is None:
        levels["prediction"] = "B"
        words.append("pose error not predicted (no covariances)")
    else:
        p, r = pred.position_max(0.95), pred.rotation_max(0.95)
        frac = max(p / REQUIREMENT_POSITION_M, r / REQUIREMENT_ORIENTATION_RAD)
        levels["prediction"] = "A" if frac <= 1 else "B" if frac <= 2 else "C"
        words.append(
            f"predicted pose error max {1e3 * p:.3f} mm / {math.degrees(r):.4f} deg over "
            f"{pred.n_poses} poses (95 % of {pred.n_draws} map draws)"
        )
    ev = result.bar_evidence
    if ev is None or not len(ev.errors_m):
        levels["bar"] = "B"
        words.append("no bar to check the scale")
    else:
        x = ev.excess_rms_m
        levels["bar"] = (
            "A" if x <= GRADE_A_BAR_EXCESS_M else "B" if x <= GRADE_B_BAR_EXCESS_M else "C"
        )
        words.append(f"bar (in-sample) unexplained RMS {1e3 * x:.3f} mm")
    if held_out:
        bar_max = held_out.get("bar_max_m")
        rms = held_out.get("residual_rms_median")
        lv = "A"
        if bar_max is not None:
            lv = (
                "A"
                if bar_max <= REQUIREMENT_POSITION_M
                else "B"
                if bar_max <= 2 * REQUIREMENT_POSITION_M
                else "C"
            )
            words.append(f"held-out bar max {1e3 * bar_max:.3f} mm")
        if rms is not None and np.isfinite(rms) and rms > HELD_OUT_RMS_LIMIT:
            lv = "C"
            words.append(f"held-out residual RMS {rms:.2f} > {HELD_OUT_RMS_LIMIT:g}")
        levels["held_out"] = lv
    return levels, words


def grade(result: CalibrationResult, held_out: dict | None = None) -> tuple[str, str]:
    """(letter, why) of the rule in the module docstring; ``held_out``: the figures of
    ``held_out_fields``."""
    s = result.summary
    if not s.usable:
        return "D", "not usable: " + "; ".join(s.reasons)
    levels, words = _evidence(result, held_out)
    letter = max(levels.values())  # 'A' < 'B' < 'C'
    weakest = [k for k, v in levels.items() if v == letter and letter != "A"]
    why = "; ".join(words)
    if weakest:
        why += f" (limited by: {', '.join(weakest)})"
    return letter, why


def held_out_fields(validation_report: dict) -> dict:
    """The grade's figures of a held-out validation (``validation_report.validate_map``'s
    report): its bar max (m, None without bar pairs) and median resection residual RMS."""
    bar = validation_report.get("bar_metric")
    rms = [p["rms"] for p in validation_report.get("poses", []) if p.get("converged")]
    return {
        "dataset": validation_report.get("dataset"),
        "n_poses": validation_report.get("n_poses"),
        "n_solved": validation_report.get("n_solved"),
        "bar_max_m": None if not bar or not bar["n_pairs"] else bar["translation_error_m"]["max"],
        "bar_rms_m": None if not bar or not bar["n_pairs"] else bar["translation_error_m"]["rms"],
        "residual_rms_median": float(np.median(rms)) if rms else None,
    }


FRAME_DEFINITIONS = {
    "nominal": "the rigid fit of the map onto the nominal map, every LED with the same weight "
    "(docs/system.md: frames)",
    "thesis": "origin LED 0, x along the first row, y along the first column (docs/system.md: frames)",
}


def _frame_fields(result: CalibrationResult) -> dict | None:
    """The world frame's own uncertainty (why ceiling.csv sigmas exceed the shape sigmas)."""
    fs = result.frame_sigma
    if fs is None:
        return None
    origin, axes = fs
    reach = float(np.max(np.linalg.norm(result.leds[result.led_seen], axis=1), initial=0.0))
    return {
        "name": result.options.frame,
        "defined_by": FRAME_DEFINITIONS[result.options.frame],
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
    held_out: dict | None = None,
) -> dict:
    """JSON-ready report (see docs/calibration_report.md); ``held_out``: ``held_out_fields`` of
    a held-out validation (plus anything to show beside them)."""
    s = result.summary
    letter, why = grade(result, held_out)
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
            "gated": s.n_gated,
            "readmitted": s.n_readmitted,
            "recovered": s.n_recovered,
            "passes": s.n_passes,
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
            "scale_reason": s.bar_scale_reason,
            "scale_sigma": result.scale_sigma,
            "scale_variance_parts": dict(result.scale_parts),
            "positions": s.bar_positions,
            "play_mm": 1e3 * result.options.bar_play_m,
            "in_sample": None if result.bar_evidence is None else result.bar_evidence.to_dict(),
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
        "prediction": None if result.prediction is None else result.prediction.to_dict(),
        "held_out": held_out,
        "runtime_s": s.runtime_s,
    }
    report["led_model"] = led_model_fields(result)
    report["head_refinement"] = head_refinement_fields(result)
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
        f"{sol['initial_cost']:.6g} -> {sol['final_cost']:.6g} in {sol['iterations']} iterations, "
        f"{s.get('passes', 0)} passes",
        f"  sightings {s['used']} used, {s['removed']} left out ({s.get('gated', 0)} at the "
        f"initial gate, {s.get('recovered', 0)} by recoveries; {s.get('readmitted', 0)} "
        f"re-admitted); whitened RMS {s['whitened_rms']:.3f}",
        f"  LEDs {report['leds']['seen']}/{report['leds']['total']} seen, "
        f"{len(report['leds']['flagged'])} flagged",
    ]
    if report.get("options", {}).get("covariance") == "none":
        lines.append(
            "  LED sigmas not computed (--covariance none): the map's sx, sy, sz are the "
            "installation prior"
        )
    if b["max_mm"] is not None:
        ins = b.get("in_sample") or {}
        lines.append(
            f"  bar (in-sample): max {b['max_mm']:.4f} mm, RMS {b['rms_mm']:.4f} mm over "
            f"{b['n_distances']} distances (before: max {b['initial_max_mm']:.3f} mm)"
            + (
                f"; {ins['excess_rms_mm']:.4f} mm RMS unexplained by the poses' noise and the "
                f"bar's {b['play_mm']:g} mm play"
                if ins.get("excess_rms_mm") is not None
                else ""
            )
        )
        lines.append(f"  scale factor {b['scale_factor']:.8f}: {b.get('scale_reason', '')}")
    lf = report["leds"]
    if lf.get("frame") and lf.get("sigma_median_mm") and lf.get("shape_sigma_median_mm"):
        f = lf["frame"]
        lines.append(
            f"  LED sigma median: {_xyz(lf['shape_sigma_median_mm'])} mm for the shape "
            f"(ceiling_shape_sigma.csv), {_xyz(lf['sigma_median_mm'])} mm in the world frame "
            "(ceiling.csv), which adds the frame's own uncertainty:"
        )
        if max(*f["origin_sigma_mm"], *f["axes_sigma_mrad"]) < 1e-9:
            own = "no uncertainty of its own relative to the shape (the map defines it)"
        else:
            own = (
                f"origin {_xyz(f['origin_sigma_mm'])} mm, axes {_xyz(f['axes_sigma_mrad'])} mrad "
                f"(= {f['rotation_sigma_at_max_lever_arm_mm']:.3f} mm at "
                f"{f['max_lever_arm_m']:.1f} m)"
            )
        lines.append(f"    frame ({f.get('name', 'thesis')}: {f['defined_by']}): {own}")
    if b.get("scale_sigma") is not None:
        lines.append(
            f"  bar scale factor sigma {1e6 * b['scale_sigma']:.1f} ppm (in the LED sigmas)"
        )
    pr = report.get("prediction")
    if pr:
        lines.append(
            f"  predicted pose error (the map's uncertainty, frame and scale included, on "
            f"{pr['n_poses']} synthetic poses): max {pr['position_max_mm']['median']:.3f} mm "
            f"(95 %: {pr['position_max_mm']['p95']:.3f} mm), "
            f"{pr['rotation_max_deg']['p95']:.4f} deg (95 %); requirement 0.5 mm, 0.1 deg: "
            f"{'met' if pr['meets_requirement'] else 'NOT met'}"
        )
    ho = report.get("held_out")
    if ho:
        bar = (
            "no bar pairs"
            if ho.get("bar_max_m") is None
            else (f"bar max {1e3 * ho['bar_max_m']:.4f} mm, RMS {1e3 * ho['bar_rms_m']:.4f} mm")
        )
        rms = ho.get("residual_rms_median")
        lines.append(
            f"  held out ({ho.get('dataset')}): {ho.get('n_solved')}/{ho.get('n_poses')} poses "
            f"solved, {bar}" + ("" if rms is None else f", median residual RMS {rms:.2f}")
        )
        if ho.get("truth_position_max_mm") is not None:
            lines.append(
                f"    vs truth (report only): position max {ho['truth_position_max_mm']:.4f} "
                f"mm, RMS {ho['truth_position_rms_mm']:.4f} mm"
            )
    if report.get("led_model"):
        lines += led_model_lines(report["led_model"])
    lines += head_lines(report.get("head_refinement"))
    t = report.get("truth", {})
    if "leds_ceiling_frame" in t:
        c, sh = t["leds_ceiling_frame"], t["leds_shape"]

        no_cov = report.get("options", {}).get("covariance") == "none"

        def pct(x, what):
            if no_cov:
                return ""
            return "" if x is None else f", {100 * x:.2f} % {what}"

        lines.append(
            f"  vs truth, world frame: RMS {c['rms_mm']:.3f} mm, max {c['max_mm']:.3f} mm"
            + pct(c.get("fraction_inside_3sigma_all_axes"), "inside 3 sigma on all axes")
        )
        lines.append(
            f"  vs truth, shape (rigid fit): RMS {sh['rms_mm']:.3f} mm, max {sh['max_mm']:.3f} mm"
            + pct(sh.get("fraction_inside_3sigma_all_axes"), "inside 3 sigma on all axes")
            + pct(sh["fraction_inside_3sigma_mahalanobis"], "Mahalanobis")
        )
    lines.append(f"  runtime {report['runtime_s'].get('total', float('nan')):.1f} s")
    return "\n".join(lines)


def failure_report(data: CampaignData, options, failure, inputs: dict | None = None) -> dict:
    """JSON-ready report of a calibration that could not finish (``CalibrationFailed``): the
    reason, the options and the costs recorded until then; grade D, not usable, no map."""
    return {
        "format": "hiball-calibration-report",
        "version": 1,
        "inputs": inputs or {"source": data.source},
        "grade": "D",
        "grade_reason": f"failed: {failure.reason}",
        "usable": False,
        "usable_reasons": [f"the calibration failed: {failure.reason}"],
        "failed": failure.reason,
        "options": dict(options.__dict__),
        "solver": {
            "cost_per_iteration": [
                {"pass": r.solve_pass, "iteration": r.iteration, "cost": r.error}
                for r in failure.history
            ]
        },
        "sightings": {"total": data.n_sightings},
        "runtime_s": {},
    }
