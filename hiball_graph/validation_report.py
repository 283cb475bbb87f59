"""The validation of a ceiling map as one report (``hiball validate``; thesis §4.2.4, §4.3.1;
docs/system.md: validation).

``validate_map``: every pose of a campaign or validation dataset solved from its own sightings
on the map (``validation.solve_poses``), the bar metric when the dataset has bar poses and a
``bar`` table (``bar.bar_metric``), and, with a truth dataset (reports may compare; the poses
are solved without it), the pose errors against the true poses, the same after a rigid
alignment of the frames (the gauge removed), and the map against the true ceiling.
``ValidationReport`` holds the printable lines (mm, degrees), the JSON-ready dictionary
(``validation.json``, SI units) and the arrays the plots need.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from hiball_graph import validation as val
from hiball_graph.bar import BarMetric, bar_lengths_from_table, format_bar_metric
from hiball_graph.compare import map_differences
from hiball_graph.dataset import Dataset, truth_ceiling, truth_poses
from hiball_graph.geometry import quat_from_rotation
from hiball_graph.head import HeadModel

__all__ = ["ValidationReport", "validate_map"]


@dataclass(frozen=True)
class ValidationReport:
    """``lines``: the summary to print; ``report``: the JSON-ready dictionary; ``solved``,
    ``metric`` (None without bar pairs), ``errors`` (None without truth) for the plots, with
    the poses' initial positions ``initial_t`` (P, 3) and the map ``map_xyz`` (M, 3), m, W."""

    lines: tuple[str, ...]
    report: dict
    solved: val.SolvedPoses
    metric: BarMetric | None
    errors: val.PoseErrors | None
    initial_t: np.ndarray
    map_xyz: np.ndarray


def _failed_lines(solved: val.SolvedPoses, limit: int = 20) -> list[str]:
    lines = [f"  failed pose {pid}: {msg}" for pid, msg in solved.failed[:limit]]
    if len(solved.failed) > limit:
        lines.append(f"  ... and {len(solved.failed) - limit} more failed poses")
    return lines


def _bar_section(ds: Dataset, solved: val.SolvedPoses) -> tuple[BarMetric | None, list, dict]:
    """(metric, lines, report fields) of the bar metric, when the dataset has bar poses."""
    poses = ds.table("poses")
    on_bar = poses["bar_position"] >= 0
    if not on_bar.any():
        return None, [], {}
    if not ds.has_table("bar"):
        return (
            None,
            ["bar metric: the dataset has bar poses but no 'bar' table of known lengths"],
            {},
        )
    if not bar_lengths_from_table(ds.table("bar")):
        raise ValueError(f"{ds.path}: the 'bar' table has no known bar lengths")
    metric = val.dataset_bar_metric(ds, solved)
    return metric, format_bar_metric(metric), {"bar_metric": metric.summary_dict()}


def _truth_section(
    truth: Dataset,
    truth_name: str,
    solved: val.SolvedPoses,
    pose_ids: np.ndarray,
    map_ids: np.ndarray,
    map_xyz: np.ndarray,
    map_name: str,
) -> tuple[val.PoseErrors, list, dict]:
    """(pose errors, lines, report fields) against a truth dataset."""
    ok = solved.converged
    R_true, t_true = truth_poses(truth, pose_ids)
    errors = val.pose_errors(solved.R[ok], solved.t[ok], R_true[ok], t_true[ok], pose_ids[ok])
    lines = val.format_pose_errors(errors, f"pose errors vs truth ({truth_name})")
    fields: dict = {"pose_errors": errors.summary_dict()}
    try:
        al = val.align_poses(solved.t[ok], t_true[ok])
    except ValueError as exc:  # fewer than 3 poses, or all on one line (a single bar)
        lines.append(f"  no frame alignment: {exc}")
        al = None
    if al is not None:
        Ra, ta = val.apply_alignment(solved.R[ok], solved.t[ok], al)
        aligned = val.pose_errors(Ra, ta, R_true[ok], t_true[ok], pose_ids[ok])
        p = aligned.position
        lines.append(
            f"  after a rigid alignment of the frames (gauge removed): position max "
            f"{p['max'] * 1e3:.4f} mm, RMS {p['rms'] * 1e3:.4f} mm; orientation max "
            f"{math.degrees(aligned.orientation['max']):.5f} deg"
        )
        fields["pose_errors_aligned"] = aligned.summary_dict()
    if truth.has_table("truth_ceiling"):
        ids, xyz = truth_ceiling(truth)
        try:
            d = map_differences(
                ids, xyz, map_ids, map_xyz, name_a=truth_name, name_b=map_name, allow_partial=True
            )
        except ValueError as exc:
            d = None
            lines.append(f"  map vs truth_ceiling: not compared ({exc})")
        if d is not None:
            lines.append(
                f"  map vs truth_ceiling ({len(d.ids)} LEDs): raw RMS {d.raw_rms * 1e3:.4f} mm, "
                f"after rigid alignment RMS {d.rms * 1e3:.4f} mm, max {d.max * 1e3:.4f} mm"
            )
            fields["map_vs_truth"] = {
                k: v for k, v in d.summary_dict().items() if k in ("n_leds", "aligned", "raw")
            }
    return errors, lines, fields


def _per_pose(
    solved: val.SolvedPoses, pose_ids: np.ndarray, errors: val.PoseErrors | None
) -> list[dict]:
    """One JSON row per pose: converged, sightings, and when solved its pose, residual RMS and
    (with truth) its errors."""
    ok = solved.converged
    q = quat_from_rotation(np.where(ok[:, None, None], solved.R, np.eye(3)))
    err_by_id = {}
    if errors is not None:
        err_by_id = {
            int(p): (float(a), float(b))
            for p, a, b in zip(errors.pose_ids, errors.position_norm_m, errors.angle_rad)
        }
    rows = []
    for i, pid in enumerate(pose_ids):
        row = {
            "pose_id": int(pid),
            "converged": bool(ok[i]),
            "n_sightings": int(solved.n_sightings[i]),
        }
        if ok[i]:
            row.update(
                t_m=solved.t[i].tolist(),
                q_wxyz=q[i].tolist(),
                n_used=int(solved.n_used[i]),
                rms=float(solved.rms[i]),
            )
            if int(pid) in err_by_id:
                row["position_error_m"], row["orientation_error_rad"] = err_by_id[int(pid)]
        rows.append(row)
    return rows


def validate_map(
    ds: Dataset,
    model: HeadModel,
    map_ids: np.ndarray,
    map_xyz: np.ndarray,
    map_sigma: np.ndarray | None = None,
    truth: Dataset | None = None,
    reject_k: float | None = None,
    names: dict[str, str] | None = None,
    input_warnings: list[dict] | None = None,
    progress: Callable[[str], None] | None = None,
    map_cov: np.ndarray | None = None,
    led_n_poses: np.ndarray | None = None,
    min_led_poses: int = 0,
    map_k: np.ndarray | None = None,
) -> ValidationReport:
    """Validate the map (ids (M,), xyz (M, 3) m in W, optional per-LED shape uncertainty:
    covariance (M, 3, 3) or sigma (M, 3); optional campaign pose counts (M,) and the least a
    used LED needs, ``validation.solve_poses``) on the campaign or validation dataset ``ds``
    (module docstring). ``names`` ('map', 'head', 'sigma_source', 'truth'): how to name the
    inputs in the text and the report; ``input_warnings``: the plausibility warnings of the
    inputs, for the report; ``map_k`` (M,): the LEDs' non-point coefficients (m) when the map
    has them (docs/led_model.md)."""
    names = {"map": "<map>", "head": "<head>", "sigma_source": "", "truth": "", **(names or {})}
    poses = ds.table("poses")
    pose_ids = poses["pose_id"]
    t0 = time.perf_counter()
    if progress:
        progress(f"validate: solving {len(pose_ids)} poses of {ds.path} on {names['map']}")
    solved = val.solve_poses(
        model,
        val.sightings_from_dataset(ds),
        map_ids,
        map_xyz,
        pose_ids,
        reject_k=reject_k,
        map_sigma=map_sigma,
        map_cov=map_cov,
        led_n_poses=led_n_poses,
        min_led_poses=min_led_poses,
        map_k=map_k,
    )
    t_solve = time.perf_counter() - t0
    weighting = (
        "full 3 x 3 LED covariance"
        if map_cov is not None
        else "per-axis LED sigma"
        if map_sigma is not None
        else "none (reading sigma only)"
    )
    selection = (
        f"LEDs seen from fewer than {min_led_poses} campaign poses left out "
        f"({solved.n_left_out} sightings)"
        if led_n_poses is not None and min_led_poses > 0
        else "every LED of the map used"
    )
    ok = solved.converged
    lines = [
        f"validation of {names['map']} on {ds.path} ({ds.kind}, id {ds.dataset_id!r})",
        f"  head model: {names['head']}",
        f"  LED uncertainty: {names['sigma_source']} ({weighting}); {selection}",
        "  LEDs: "
        + (
            "points"
            if map_k is None
            else f"non-point (map coefficients k, median {1e3 * np.median(map_k):.3f} mm)"
        ),
        f"  poses: {len(pose_ids)}, solved {int(ok.sum())}, failed {int((~ok).sum())} "
        f"({t_solve:.1f} s); normalized residual RMS median "
        f"{np.nanmedian(solved.rms) if ok.any() else float('nan'):.2f}",
    ]
    if solved.n_unmapped:
        lines.append(f"  {solved.n_unmapped} sightings of LEDs absent from the map were ignored")
    lines += _failed_lines(solved)
    report: dict = {
        "dataset": str(ds.path),
        "dataset_id": ds.dataset_id,
        "kind": ds.kind,
        "ceiling": names["map"],
        "head": names["head"],
        "led_model": None
        if map_k is None
        else {"median_k_m": float(np.median(map_k)), "max_abs_k_m": float(np.max(np.abs(map_k)))},
        "truth": names["truth"] if truth is not None else None,
        "n_poses": len(pose_ids),
        "n_solved": int(ok.sum()),
        "failed": [{"pose_id": p, "message": m} for p, m in solved.failed],
        "n_unmapped_sightings": solved.n_unmapped,
        "led_weighting": {
            "source": names["sigma_source"],
            "weighting": weighting,
            "min_led_poses": int(min_led_poses) if led_n_poses is not None else None,
            "n_left_out_sightings": solved.n_left_out,
        },
        "input_warnings": list(input_warnings or []),
        "requirement": {
            "max_position_m": val.REQUIREMENT_POSITION_M,
            "max_orientation_rad": val.REQUIREMENT_ORIENTATION_RAD,
            "source": "thesis table 1.1",
        },
    }
    metric, bar_lines, bar_fields = _bar_section(ds, solved)
    lines += bar_lines
    report.update(bar_fields)
    errors = None
    if truth is not None:
        errors, truth_lines, truth_fields = _truth_section(
            truth, names["truth"], solved, pose_ids, map_ids, map_xyz, names["map"]
        )
        lines += truth_lines
        report.update(truth_fields)
    report["poses"] = _per_pose(solved, pose_ids, errors)
    initial_t = np.column_stack([poses["x"], poses["y"], poses["z"]])
    return ValidationReport(tuple(lines), report, solved, metric, errors, initial_t, map_xyz)
