"""Report fields of the models beyond the thesis: non-point LEDs and the refined head.

``report.json`` gets ``"led_model"`` (the model, its coefficients and the tests that say whether
the data show non-point LEDs) and, with ``--refine-head``, ``"head_refinement"`` (every head
parameter's change, sigma and significance). Fields: docs/calibration_report.md; method:
docs/led_model.md, docs/head_refinement.md. Units: fields end in their unit (_m, _mm, _rad).
"""

from __future__ import annotations

import numpy as np

from hiball_graph.calibration.result import CalibrationResult

__all__ = ["head_lines", "head_refinement_fields", "led_model_fields", "led_model_lines"]


def led_model_fields(result: CalibrationResult) -> dict:
    """The ``"led_model"`` section of report.json."""
    o = result.options
    out: dict = {"model": o.led_model, "coefficient_prior_m": o.led_coefficient_prior_m}
    if result.led_k is not None and result.led_groups is not None:
        groups = result.led_groups
        seen = result.led_seen & (groups >= 0)
        k = result.led_k[seen]
        out["coefficients"] = {
            "n_groups": len(np.unique(groups[seen])),
            "median_mm": float(1e3 * np.median(k)) if k.size else None,
            "min_mm": float(1e3 * np.min(k)) if k.size else None,
            "max_mm": float(1e3 * np.max(k)) if k.size else None,
            "sigma_median_mm": None
            if result.led_k_sigma is None
            else float(1e3 * np.nanmedian(result.led_k_sigma[seen])),
        }
    tests = result.led_tests or {}
    score, lr = tests.get("score"), tests.get("likelihood_ratio")
    out["score_test"] = None if score is None else score.to_dict()
    out["likelihood_ratio"] = None if lr is None else lr.to_dict()
    fired = [t.fires for t in (score, lr) if t is not None]
    out["non_point_evidence"] = None if not fired else bool(any(fired))
    sel = result.led_selection
    out["selection"] = None if sel is None else sel.to_dict()
    return out


def led_model_lines(fields: dict) -> list[str]:
    """Human summary lines of the ``"led_model"`` section."""
    lines = []
    c = fields.get("coefficients")
    if c:
        sig = "" if c["sigma_median_mm"] is None else f" ± {c['sigma_median_mm']:.4f}"
        lines.append(
            f"  LEDs {fields['model']}: coefficient k median {c['median_mm']:.4f}{sig} mm "
            f"(min {c['min_mm']:.4f}, max {c['max_mm']:.4f}) over {c['n_groups']} group(s)"
        )
    s, lr = fields.get("score_test"), fields.get("likelihood_ratio")
    if s:
        verdict = "non-point LEDs: try --led-model shared" if s["fires"] else "no evidence"
        lines.append(
            f"  non-point LED test (score, point fit): k ≈ {s['k_one_step_mm']:.4f} ± "
            f"{s['k_sigma_mm']:.4f} mm, z {s['z']:.1f}, p {s['p_value']:.2g} -> {verdict}"
        )
    if lr:
        verdict = "the data show non-point LEDs" if lr["fires"] else "no evidence against points"
        lines.append(
            f"  non-point LED test (likelihood ratio vs points): {lr['statistic']:.1f} on "
            f"{lr['dof']} dof, p {lr['p_value']:.2g} -> {verdict}"
        )
    sel = fields.get("selection")
    if sel and not sel["kept"]:
        k = sel["fitted_k_median_mm"]
        sk = sel["fitted_k_sigma_median_mm"]
        fit = "" if k is None else f" (fitted k {k:.4f}" + ("" if sk is None else f" ± {sk:.4f}")
        lines.append(
            f"  LED model {sel['requested']} not kept{fit and fit + ' mm)'}: the likelihood ratio "
            f"does not show non-point LEDs at the {sel['alpha']:g} level, so the map keeps "
            "point LEDs (k = 0); --keep-led-model keeps the fitted model"
        )
    return lines


def head_refinement_fields(result: CalibrationResult) -> dict | None:
    """The ``"head_refinement"`` section of report.json (None when the head was held)."""
    if result.head_change is None:
        return None
    o = result.options
    out = {
        "prior_sigmas": {
            "lens_m": o.head_prior_lens_m,
            "rotation_rad": o.head_prior_rotation_rad,
            "focal_rel": o.head_prior_focal_rel,
            "skew": o.head_prior_skew,
            "principal": o.head_prior_principal,
        },
        "bar_distances_in_graph_sigma_m": o.head_bar_range_sigma_m if o.bar == "free" else None,
        "refined_head_file": "head.json",
    }
    out.update(result.head_change.to_dict())
    return out


def head_lines(fields: dict | None) -> list[str]:
    """Human summary lines of the ``"head_refinement"`` section."""
    if not fields:
        return []
    params = fields["parameters"]
    lens = [p for p in params if p["name"].startswith("lens")]
    rot = [p for p in params if p["name"].startswith("sensor")]
    lines = [
        f"  head refined: lens centres moved up to {1e6 * max(abs(p['change']) for p in lens):.1f}"
        f" µm, sensors turned up to {1e3 * max(abs(p['change']) for p in rot):.3f} mrad per axis"
    ]
    if fields.get("global_p_value") is not None:
        verdict = "the head changed" if fields["head_changed"] else "no significant change"
        lines.append(
            f"    {fields['n_significant']} of {fields['n_informed']} informed parameters "
            f"significant (|z| > {fields['z_threshold']:.2f}, family-wise "
            f"{100 * fields['alpha_family']:g} %); global chi2 {fields['global_chi2']:.1f} on "
            f"{fields['global_dof']} dof, p {fields['global_p_value']:.2g} -> {verdict}"
        )
    return lines
