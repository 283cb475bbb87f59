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


def _truth(truth, data):
    """The simulation's truth of a goniometer campaign (``IntrinsicsTruth``, reports only): the
    true head, axis offset and the noise-free readings under the true distortion."""
    from hiball_graph.head import project_head
    from hiball_graph.inputs import dataset_head
    from hiball_graph.intrinsics.report import IntrinsicsTruth
    from hiball_graph.simulate.head_truth import Distortion

    true_model = dataset_head(truth, "head_truth")
    meta = truth.metadata
    delta_true = float(meta.get("goniometer_truth", {}).get("axis_offset_m", 0.0))
    dist = Distortion.from_dict(meta["distortion"]) if "distortion" in meta else Distortion.none()
    p = data.led_positions(delta_true)
    clean = dist.apply(data.view, project_head(true_model, data.view, p).uv)

    def measure(views, p_H):  # the true (distorted) measurement, at any LED position
        return dist.apply(views, project_head(true_model, views, p_H).uv)

    return IntrinsicsTruth(true_model, delta_true, clean, measure)


def run(args: argparse.Namespace) -> int:
    from hiball_graph import plausibility as pl
    from hiball_graph.dataset import load_dataset, resolve_dataset, truth_dataset
    from hiball_graph.fileio import json_safe
    from hiball_graph.head import save_head
    from hiball_graph.inputs import dataset_head
    from hiball_graph.intrinsics.calibrate import (
        GoniometerData,
        IntrinsicsOptions,
        calibrate_intrinsics,
    )
    from hiball_graph.intrinsics.report import intrinsics_report
    from hiball_graph.output import prepare_output, writing
    from hiball_graph.viz.intrinsics import plot_residual_fields, write_rerun

    t0 = time.perf_counter()
    say = progress_printer(args)
    meas_dir, truth_dir = resolve_dataset(args.dataset, args.truth)
    inputs = [meas_dir, truth_dir]
    target = prepare_output(args.out, "intrinsics", overwrite=args.overwrite, inputs=inputs)
    ds = load_dataset(meas_dir, expected_kind="goniometer")
    truth = truth_dataset(truth_dir, ds)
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
    report = intrinsics_report(
        data,
        start,
        options,
        result,
        compare=not args.no_compare,
        truth=None if truth is None else _truth(truth, data),
        names={
            "dataset": str(meas_dir),
            "head": str(target.path / "head.json"),
            "head_in_report": "head.json",
        },
        progress=say,
        input_warnings=warnings,
    )
    say(f"writing {target.path}")
    with writing(target, inputs) as out:
        save_head(result.head, out / "head.json")
        (out / "report.md").write_text(report.markdown)
        (out / "summary.json").write_text(json.dumps(json_safe(report.summary), indent=1) + "\n")
        plot_residual_fields(
            data.view,
            data.uv,
            report.residuals_no_tables,
            out / "residuals_no_tables.png",
            f"{args.model}: no tables",
        )
        for d in data.distances:
            plot_residual_fields(
                data.view,
                data.uv,
                report.residuals_no_tables,
                out / f"residuals_no_tables_{d:g}m.png",
                f"{args.model}: no tables",
                distance=data.distance,
                at_distance_m=float(d),
            )
        if result.head.tables:
            plot_residual_fields(
                data.view,
                data.uv,
                report.residuals_tables,
                out / "residuals_tables.png",
                f"{args.model}: tables",
            )
        if not args.no_rrd:
            write_rerun(
                result.head,
                data.led_positions(report.axis_offset_m),
                report.residuals_no_tables,
                {m: r.stats_no_tables.per_view for m, r in report.results.items()},
                out / "intrinsics.rrd",
                views=data.view,
                uv=data.uv,
                distance=data.distance,
            )
    print(
        report.line(args.model)
        + f"; wrote {target.path}/ (head.json, report.md, ...) in {time.perf_counter() - t0:.1f} s"
    )
    if not result.usable:
        print(f"hiball intrinsics: not usable: {result.reason}", file=sys.stderr)
    return 0 if result.usable else 1
