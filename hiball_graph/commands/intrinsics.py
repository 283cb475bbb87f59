"""``hiball intrinsics DATASET -o DIR [--model unc|revised|revised+axis] [--tables/--no-tables]
[--truth T] [--no-compare] [--no-rrd]``.

Calibrates the head from a goniometer dataset (``hiball_graph.intrinsics.calibrate``) and
writes into DIR, whole at the end: ``head.json`` (the head model, for ``--head FILE`` of the
other commands), ``report.md`` (table like thesis table 5.7, per-view RMS, truth comparison when
a truth dataset is found beside the measurements or named by --truth), ``summary.json``, the
residual quiver plots ``residuals_no_tables.png`` / ``residuals_tables.png`` (all distances),
``residuals_no_tables_Dm.png`` (one per LED distance D) and
``intrinsics.rrd``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from hiball_graph.commands.common import add_output_arguments, print_warnings, progress_printer
from hiball_graph.intrinsics import DEFAULT_MODEL, MODELS

HELP = "intrinsic calibration of the head from goniometer readings (thesis §3.3, §5.3)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dataset", help="goniometer dataset: OUT or OUT/measurements")
    add_output_arguments(
        parser, "head.json, report.md, summary.json, residual plots, intrinsics.rrd"
    )
    parser.add_argument(
        "--model",
        choices=MODELS,
        default=DEFAULT_MODEL,
        help="head model to fit: the UNC model, the revised model, or revised with the "
        "goniometer's axis offset",
    )
    parser.add_argument(
        "--tables",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="fit correction tables",
    )
    parser.add_argument(
        "--truth", help="truth dataset (default: OUT/truth beside the dataset, if present)"
    )
    parser.add_argument(
        "--no-compare",
        action="store_true",
        help="report only the chosen model (skip the table-5.7 comparison and distance hold-out)",
    )
    parser.add_argument("--no-rrd", action="store_true", help="do not write intrinsics.rrd")
    parser.add_argument(
        "--distortion-iterations",
        type=int,
        default=2,
        help="rounds of distance-independent table + refit (0: a single fit as the thesis)",
    )


def _truth_section(result, data, truth) -> tuple[str, dict, float]:
    """Errors against a simulation truth (reports only): lens centres, rotations, axis offset, and
    the RMS of the noise itself (measured - true distorted prediction)."""
    from hiball_graph.geometry import angle_between_rotations
    from hiball_graph.head import project_head
    from hiball_graph.inputs import dataset_head
    from hiball_graph.simulate.head_truth import Distortion

    true_model = dataset_head(truth, "head_truth")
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


def _true_measure(truth):
    """The simulation's true measurement (views, p_H) -> (u, v), for reports; None without truth."""
    if truth is None:
        return None
    from hiball_graph.head import project_head
    from hiball_graph.inputs import dataset_head
    from hiball_graph.simulate.head_truth import Distortion

    true_model = dataset_head(truth, "head_truth")
    meta = truth.metadata
    dist = Distortion.from_dict(meta["distortion"]) if "distortion" in meta else Distortion.none()
    return lambda views, p_H: dist.apply(views, project_head(true_model, views, p_H).uv)


def run(args: argparse.Namespace) -> int:
    from hiball_graph import plausibility as pl
    from hiball_graph.dataset import check_truth, load_dataset, resolve_dataset
    from hiball_graph.head import save_head
    from hiball_graph.inputs import dataset_head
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
    from hiball_graph.output import prepare_output, writing

    t0 = time.perf_counter()
    say = progress_printer(args)
    meas_dir, truth_dir = resolve_dataset(args.dataset, args.truth)
    inputs = [meas_dir, truth_dir]
    target = prepare_output(args.out, "intrinsics", overwrite=args.overwrite, inputs=inputs)
    ds = load_dataset(meas_dir, expected_kind="goniometer")
    truth = None
    if truth_dir is not None:
        truth = load_dataset(truth_dir, expected_kind="truth")
        check_truth(truth, ds)
    start = dataset_head(ds)
    g = ds.table("goniometer")
    g_file = str(meas_dir / ds.manifest["tables"]["goniometer"]["file"])
    findings = pl.check_sigmas(
        np.column_stack([g["sigma_u"], g["sigma_v"]]), g_file, ("sigma_u", "sigma_v")
    )
    findings += pl.check_led_distances(g["led_distance_m"], g_file, "led_distance_m")
    findings += pl.check_view_counts(g["view"], g_file)
    warnings = print_warnings("intrinsics", pl.refuse_or_warnings(findings))
    data = GoniometerData.from_table(g)
    options = IntrinsicsOptions(
        model=args.model, tables=args.tables, distortion_iterations=args.distortion_iterations
    )
    say(f"{len(data)} readings, model {args.model}")
    result = calibrate_intrinsics(data, start, options, say)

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
    from hiball_graph.intrinsics.downstream import (
        compare_at_tracking_distances,
        tracking_distance_markdown,
    )
    from hiball_graph.intrinsics.report import MODEL_LABELS

    heads = {m: r.head for m, r in results.items()}
    downstream = compare_at_tracking_distances(heads, args.model, _true_measure(truth))

    md = [
        f"# Intrinsic calibration report: {meas_dir}",
        "",
        f"Model written: {args.model} (head.json); {len(data)} readings; "
        f"usable: {result.usable} ({result.reason}); LM iterations {result.iterations}, "
        f"graph error {result.initial_error:.4g} → {result.final_error:.4g}.",
        "",
        "## Reprojection RMS (like thesis table 5.7)",
        "",
        table57_markdown(results, result.noise_floor, holdouts, true_floor),
        "## Per view (1e-4 sensor units, without / with tables)",
        "",
        per_view_markdown(results),
        tracking_distance_markdown(downstream, args.model, MODEL_LABELS),
        truth_md,
    ]
    if result.axis_offset_m is not None and truth is None:
        md.append(f"Axis offset: {result.axis_offset_m * 1e6:.2f} µm.\n")
    summary = {
        "model": args.model,
        "head": str(target.path / "head.json"),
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
        "input_warnings": warnings,
    }
    from hiball_graph.fileio import json_safe
    from hiball_graph.viz.intrinsics import plot_residual_fields, write_rerun

    say(f"writing {target.path}")
    with writing(target, inputs) as out:
        save_head(result.head, out / "head.json")
        (out / "report.md").write_text("\n".join(md))
        (out / "summary.json").write_text(json.dumps(json_safe(summary), indent=1) + "\n")
        plot_residual_fields(
            data.view, data.uv, res0, out / "residuals_no_tables.png", f"{args.model}: no tables"
        )
        for d in data.distances:
            plot_residual_fields(
                data.view,
                data.uv,
                res0,
                out / f"residuals_no_tables_{d:g}m.png",
                f"{args.model}: no tables",
                distance=data.distance,
                at_distance_m=float(d),
            )
        if result.head.tables:
            plot_residual_fields(
                data.view, data.uv, res1, out / "residuals_tables.png", f"{args.model}: tables"
            )
        if not args.no_rrd:
            write_rerun(
                result.head,
                data.led_positions(delta),
                res0,
                {m: r.stats_no_tables.per_view for m, r in results.items()},
                out / "intrinsics.rrd",
                views=data.view,
                uv=data.uv,
                distance=data.distance,
            )
    with_tables = (
        f"{result.stats_tables.rms * 1e4:.3f}e-4 with"
        if result.stats_tables
        else "no tables fitted"
    )
    print(
        f"intrinsics ({args.model}): RMS {result.stats_no_tables.rms * 1e4:.3f}e-4 without tables, "
        f"{with_tables} (floor {result.noise_floor * 1e4:.3f}e-4)"
        + (
            f", axis offset {result.axis_offset_m * 1e6:.2f} µm"
            if result.axis_offset_m is not None
            else ""
        )
        + f"; wrote {target.path}/ (head.json, report.md, ...) in {time.perf_counter() - t0:.1f} s"
    )
    if not result.usable:
        print(f"hiball intrinsics: not usable: {result.reason}", file=sys.stderr)
    return 0 if result.usable else 1
