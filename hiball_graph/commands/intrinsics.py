"""``hiball intrinsics DATASET -o head.json [--model unc|revised|revised+axis] [--tables/--no-tables]
[--report-dir DIR] [--truth T] [--no-compare] [--no-rerun]``.

Calibrates the head from a goniometer dataset (SPEC §8; ``hiball_graph.intrinsics.calibrate``),
writes the head model, and a report into --report-dir (default: ``<head stem>_report`` beside
head.json): ``report.md`` (table like thesis table 5.7, per-view RMS, truth comparison when a truth
dataset is found beside the measurements or named by --truth), ``summary.json``, the residual
quiver plots ``residuals_no_tables.png`` / ``residuals_tables.png`` and ``intrinsics.rrd``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

HELP = "intrinsic calibration of the head from goniometer readings (SPEC §8, thesis §3.3, §5.3)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dataset", help="goniometer dataset: OUT or OUT/measurements")
    parser.add_argument("-o", "--out", required=True, help="head model to write (head.json)")
    parser.add_argument(
        "--model", choices=("unc", "revised", "revised+axis"), default="revised+axis"
    )
    parser.add_argument(
        "--tables", action=argparse.BooleanOptionalAction, default=True, help="correction tables"
    )
    parser.add_argument("--report-dir", help="report directory (default: beside the head model)")
    parser.add_argument("--truth", help="truth dataset (default: OUT/truth if present)")
    parser.add_argument(
        "--no-compare",
        action="store_true",
        help="report only the chosen model (skip the table-5.7 comparison and distance hold-out)",
    )
    parser.add_argument("--no-rerun", action="store_true", help="do not write intrinsics.rrd")
    parser.add_argument(
        "--distortion-iterations",
        type=int,
        default=2,
        help="rounds of distance-independent table + refit (0: single fit as the thesis)",
    )


def _truth_section(result, data, truth) -> tuple[str, dict, float]:
    """Errors against a simulation truth (reports only): lens centres, rotations, axis offset, and
    the RMS of the noise itself (measured - true distorted prediction)."""
    from hiball_graph.geometry import angle_between_rotations
    from hiball_graph.head import head_from_dict, project_head
    from hiball_graph.simulate.head_truth import Distortion

    true_model = head_from_dict(json.loads(truth.read_file("head_truth")), "head_truth.json")
    meta = truth.metadata
    delta_true = float(meta.get("goniometer_truth", {}).get("axis_offset_m", 0.0))
    dist = Distortion.from_dict(meta["distortion"]) if "distortion" in meta else Distortion.none()
    p = data.led_positions(delta_true)
    clean = dist.apply(data.view, project_head(true_model, data.view, p).uv)
    true_floor = float(np.sqrt(np.mean((data.uv - clean) ** 2)))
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


def run(args: argparse.Namespace) -> int:
    from hiball_graph.dataset import check_truth, load_dataset
    from hiball_graph.head import head_from_dict, save_head
    from hiball_graph.intrinsics.calibrate import (
        GoniometerData,
        IntrinsicsOptions,
        calibrate_intrinsics,
        predict,
    )
    from hiball_graph.intrinsics.report import (
        compare_models,
        distance_holdout,
        per_view_markdown,
        table57_markdown,
    )

    t0 = time.perf_counter()

    def say(msg: str) -> None:
        print(f"[{time.perf_counter() - t0:6.1f} s] {msg}", file=sys.stderr, flush=True)

    from hiball_graph.dataset import resolve_dataset

    meas_dir, truth_dir = resolve_dataset(args.dataset, args.truth)
    ds = load_dataset(meas_dir, expected_kind="goniometer")
    truth = None
    if truth_dir is not None:
        truth = load_dataset(truth_dir, expected_kind="truth")
        check_truth(truth, ds)
    start = head_from_dict(json.loads(ds.read_file("head")), f"{meas_dir}/head.json")
    data = GoniometerData.from_table(ds.table("goniometer"))
    options = IntrinsicsOptions(
        model=args.model, tables=args.tables, distortion_iterations=args.distortion_iterations
    )
    say(f"{len(data)} readings, model {args.model}")
    result = calibrate_intrinsics(data, start, options, say)
    out = Path(args.out)
    save_head(result.head, out)
    report_dir = Path(args.report_dir) if args.report_dir else out.parent / f"{out.stem}_report"
    report_dir.mkdir(parents=True, exist_ok=True)

    if args.no_compare:
        results = {args.model: result}
        holdouts = {}
    else:
        others = tuple(m for m in ("unc", "revised", "revised+axis") if m != args.model)
        say("comparison models: " + ", ".join(others))
        results = {args.model: result, **compare_models(data, start, options, others)}
        results = {m: results[m] for m in ("unc", "revised", "revised+axis")}
        holdouts = {}
        for m in results:
            say(f"distance hold-out, {m}")
            from dataclasses import replace

            holdouts[m] = distance_holdout(data, start, replace(options, model=m))

    delta = result.axis_offset_m or 0.0
    pred = predict(result.head, data, delta)
    res0 = pred - data.uv
    res1 = pred - result.head.ideal_from_measured(data.view, data.uv, data.distance)
    truth_md, truth_json, true_floor = "", {}, None
    if truth is not None:
        truth_md, truth_json, true_floor = _truth_section(result, data, truth)

    md = [
        f"# Intrinsic calibration report: {meas_dir}",
        "",
        f"Model written: {args.model} ({out}); {len(data)} readings; "
        f"usable: {result.usable} ({result.reason}); LM iterations {result.iterations}, "
        f"graph error {result.initial_error:.4g} → {result.final_error:.4g}.",
        "",
        "## Reprojection RMS (like thesis table 5.7)",
        "",
        table57_markdown(results, result.noise_floor, holdouts, true_floor),
        "## Per view (1e-4 sensor units, without / with tables)",
        "",
        per_view_markdown(results),
        truth_md,
    ]
    if result.axis_offset_m is not None and truth is None:
        md.append(f"Axis offset: {result.axis_offset_m * 1e6:.2f} µm.\n")
    (report_dir / "report.md").write_text("\n".join(md))
    summary = {
        "model": args.model,
        "head": str(out),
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
        "truth": truth_json or None,
    }
    (report_dir / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")

    from hiball_graph.viz.intrinsics import plot_residual_fields, write_rerun

    plot_residual_fields(
        data.view, data.uv, res0, report_dir / "residuals_no_tables.png", f"{args.model}: no tables"
    )
    if result.head.tables:
        plot_residual_fields(
            data.view, data.uv, res1, report_dir / "residuals_tables.png", f"{args.model}: tables"
        )
    if not args.no_rerun:
        write_rerun(
            result.head,
            data.led_positions(delta),
            res0,
            {m: r.stats_no_tables.per_view for m, r in results.items()},
            report_dir / "intrinsics.rrd",
        )
    s1 = result.stats_tables.rms if result.stats_tables else float("nan")
    print(
        f"intrinsics ({args.model}): RMS {result.stats_no_tables.rms * 1e4:.3f}e-4 without tables, "
        f"{s1 * 1e4:.3f}e-4 with (floor {result.noise_floor * 1e4:.3f}e-4)"
        + (
            f", axis offset {result.axis_offset_m * 1e6:.2f} µm"
            if result.axis_offset_m is not None
            else ""
        )
        + f"; wrote {out} and {report_dir}/ in {time.perf_counter() - t0:.1f} s"
    )
    return 0 if result.usable else 1
