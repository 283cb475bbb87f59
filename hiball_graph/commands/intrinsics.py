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


def _truth(truth, data):
    """The simulation's truth of a goniometer campaign (``IntrinsicsTruth``, reports only): the
    true head, axis offset and the noise-free readings under the true distortion."""
    from hiball_graph.head import head_from_dict, project_head
    from hiball_graph.intrinsics.report import IntrinsicsTruth
    from hiball_graph.simulate.head_truth import Distortion

    true_model = head_from_dict(json.loads(truth.read_file("head_truth")), "head_truth.json")
    meta = truth.metadata
    delta_true = float(meta.get("goniometer_truth", {}).get("axis_offset_m", 0.0))
    dist = Distortion.from_dict(meta["distortion"]) if "distortion" in meta else Distortion.none()
    p = data.led_positions(delta_true)
    clean = dist.apply(data.view, project_head(true_model, data.view, p).uv)
    return IntrinsicsTruth(true_model, delta_true, clean)


def run(args: argparse.Namespace) -> int:
    from hiball_graph.dataset import dataset_head, load_dataset, resolve_dataset, truth_dataset
    from hiball_graph.head import save_head
    from hiball_graph.intrinsics.calibrate import (
        GoniometerData,
        IntrinsicsOptions,
        calibrate_intrinsics,
    )
    from hiball_graph.intrinsics.report import intrinsics_report
    from hiball_graph.viz.intrinsics import plot_residual_fields, write_rerun

    t0 = time.perf_counter()

    def say(msg: str) -> None:
        print(f"[{time.perf_counter() - t0:6.1f} s] {msg}", file=sys.stderr, flush=True)

    meas_dir, truth_dir = resolve_dataset(args.dataset, args.truth)
    ds = load_dataset(meas_dir, expected_kind="goniometer")
    truth = truth_dataset(truth_dir, ds)
    start, _ = dataset_head(ds, hint="")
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
    report = intrinsics_report(
        data,
        start,
        options,
        result,
        compare=not args.no_compare,
        truth=None if truth is None else _truth(truth, data),
        names={"dataset": str(meas_dir), "head": str(out)},
        progress=say,
    )
    (report_dir / "report.md").write_text(report.markdown)
    (report_dir / "summary.json").write_text(json.dumps(report.summary, indent=1) + "\n")
    plot_residual_fields(
        data.view,
        data.uv,
        report.residuals_no_tables,
        report_dir / "residuals_no_tables.png",
        f"{args.model}: no tables",
    )
    if result.head.tables:
        plot_residual_fields(
            data.view,
            data.uv,
            report.residuals_tables,
            report_dir / "residuals_tables.png",
            f"{args.model}: tables",
        )
    if not args.no_rerun:
        write_rerun(
            result.head,
            data.led_positions(report.axis_offset_m),
            report.residuals_no_tables,
            {m: r.stats_no_tables.per_view for m, r in report.results.items()},
            report_dir / "intrinsics.rrd",
        )
    print(
        report.line(args.model)
        + f"; wrote {out} and {report_dir}/ in {time.perf_counter() - t0:.1f} s"
    )
    return 0 if result.usable else 1
