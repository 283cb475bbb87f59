"""``hiball calibrate DATASET -o DIR``: ceiling calibration by bundle adjustment.

Reads a campaign dataset (DATASET or DATASET/measurements), checks it for plausibility
(``hiball_graph.plausibility``: pose guesses in the room and consistent with their sightings,
bar lengths, sigmas, enough bar positions; refused before solving, exit 2), calibrates, and
writes into DIR: ceiling.csv (led_id,x,y,z,sx,sy,sz in m, ceiling frame),
ceiling_shape_sigma.csv (same map, sigma of the shape after a rigid fit), report.json
(docs/calibration_report.md), PNG plots, calibration.rrd (rerun) and ceiling.ply (open3d).
DIR is written whole at the end (``hiball_graph.output``). Compares with the truth in
DATASET/../truth or --truth when present (report only; the estimator never sees it).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from hiball_graph.commands.common import add_output_arguments, print_warnings, progress_printer

HELP = "calibrate the ceiling LEDs of a static bar campaign (bundle adjustment)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dataset", help="campaign dataset directory (or its parent with measurements/)")
    add_output_arguments(
        p, "ceiling.csv, ceiling_shape_sigma.csv, report.json, plots, calibration.rrd, ceiling.ply"
    )
    p.add_argument(
        "--bar",
        choices=("free", "constrained", "off"),
        default="free",
        help="free: poses free, the bar sets the scale; constrained: station transforms shared "
        "by all bar positions (thesis eq. 4.26); off: bar unused",
    )
    p.add_argument(
        "--optimizer", choices=("dogleg", "lm"), default="dogleg", help="non-linear solver"
    )
    p.add_argument(
        "--robust",
        choices=("none", "huber", "cauchy"),
        default="none",
        help="robust kernel on the sightings",
    )
    p.add_argument(
        "--robust-threshold", type=float, default=3.0, help="robust kernel threshold k, in sigma"
    )
    p.add_argument(
        "--reject-sigma",
        type=float,
        default=4.0,
        help="reject sightings beyond this whitened residual, then solve again (0: off)",
    )
    p.add_argument(
        "--gauge",
        choices=("led-priors", "first-pose"),
        default="led-priors",
        help="how the gauge is fixed: priors on the nominal LEDs, or the first pose held",
    )
    p.add_argument(
        "--covariance",
        choices=("schur", "gtsam", "none"),
        default="schur",
        help="LED marginal covariances: Schur complement, gtsam.Marginals, or none",
    )
    p.add_argument(
        "--max-iterations", type=int, default=100, help="iterations per solve pass at most"
    )
    p.add_argument(
        "--head",
        metavar="FILE",
        help="head-model JSON to use (default: the dataset's head.json)",
    )
    p.add_argument(
        "--truth", help="truth dataset to compare with (default: DATASET/../truth if present)"
    )
    p.add_argument("--no-plots", action="store_true", help="do not write PNG plots")
    p.add_argument("--no-rrd", action="store_true", help="do not write calibration.rrd")


def _write_ceiling_csv(path: Path, leds: np.ndarray, sigma: np.ndarray) -> None:
    from hiball_graph.dataset import write_ceiling_csv

    write_ceiling_csv(path, np.arange(len(leds)), leds, np.maximum(sigma, 1e-15))


def run(args: argparse.Namespace) -> int:
    from hiball_graph.calibration.evaluation import compare_to_truth, load_truth
    from hiball_graph.calibration.metrics import per_view_rms, residual_vectors_world
    from hiball_graph.calibration.problem import campaign_from_dataset
    from hiball_graph.calibration.report import build_report, human_summary
    from hiball_graph.calibration.solve import CalibrationOptions, calibrate
    from hiball_graph.dataset import load_dataset, resolve_dataset
    from hiball_graph.fileio import atomic_write_text
    from hiball_graph.inputs import head_for
    from hiball_graph.output import prepare_output, writing
    from hiball_graph.plausibility import campaign_findings, refuse_or_warnings

    t_start = time.perf_counter()
    say = progress_printer(args)
    mdir, truth_path = resolve_dataset(args.dataset, args.truth)
    inputs = [mdir, truth_path, args.head]
    target = prepare_output(args.out, "calibrate", overwrite=args.overwrite, inputs=inputs)
    dataset = load_dataset(mdir, expected_kind=("campaign", "validation"))
    head, head_source = head_for(args.head, dataset)
    data = campaign_from_dataset(dataset, head=head)
    warnings = print_warnings(
        "calibrate", refuse_or_warnings(campaign_findings(data, bar=args.bar != "off"))
    )
    options = CalibrationOptions(
        bar=args.bar,
        optimizer=args.optimizer,
        robust=args.robust,
        robust_threshold=args.robust_threshold,
        reject_sigma=args.reject_sigma,
        gauge=args.gauge,
        covariance=args.covariance,
        max_iterations=args.max_iterations,
    )
    say(
        f"calibrate: {mdir}: {data.n_poses} poses, {data.n_sightings} sightings, "
        f"{data.n_leds} LEDs; bar {args.bar}, {args.optimizer}"
    )
    detail = progress_printer(args, detail=True)
    last = {"stage": None}

    def progress(stage: str, it: int, cost: float) -> None:
        line = f"{stage} iteration {it}: cost {cost:.8g}"
        if stage != last["stage"]:
            last["stage"] = stage
            say(line)
        else:
            detail(line)

    result = calibrate(data, options, progress)
    comparison = None
    if truth_path is not None:
        comparison = compare_to_truth(result, data, load_truth(truth_path, dataset))
    report_inputs = {
        "dataset": str(mdir),
        "dataset_id": dataset.dataset_id,
        "head": head_source,
        "truth": None if truth_path is None else str(truth_path),
    }
    report = build_report(data, result, comparison, report_inputs)
    report["input_warnings"] = warnings

    say(f"writing {target.path}")
    with writing(target, inputs) as tmp:
        _write_ceiling_csv(tmp / "ceiling.csv", result.leds, result.led_sigma)
        _write_ceiling_csv(tmp / "ceiling_shape_sigma.csv", result.leds, result.led_sigma_shape)
        from hiball_graph.viz.calibration import (
            plot_cost,
            plot_led_sigma_map,
            plot_per_view_rms,
            plot_residual_histogram,
            plot_truth_error_map,
            write_ply,
            write_rrd,
        )

        write_ply(tmp / "ceiling.ply", result.leds, result.led_sigma)
        if not args.no_plots:
            whitened = result.residuals / data.sigma
            plot_residual_histogram(whitened[result.used], tmp / "residual_histogram.png")
            plot_per_view_rms(
                per_view_rms(data, np.nan_to_num(result.residuals), result.used),
                tmp / "per_view_rms.png",
            )
            plot_led_sigma_map(
                result.leds, result.led_sigma, result.led_seen, tmp / "led_sigma_z.png"
            )
            plot_cost(
                [(r.solve_pass, r.iteration, r.error) for r in result.history], tmp / "cost.png"
            )
            if comparison and "_aligned_errors_m" in comparison:
                seen = result.led_seen & np.all(
                    np.isfinite(comparison["_aligned_errors_m"]), axis=1
                )
                plot_truth_error_map(
                    result.leds, comparison["_aligned_errors_m"], seen, tmp / "truth_error_map.png"
                )
        if not args.no_rrd:
            vec = residual_vectors_world(data, result.R, result.t, result.leds, result.used)
            write_rrd(
                tmp / "calibration.rrd",
                data.nominal_leds,
                result.leds,
                result.led_sigma,
                result.led_seen,
                result.R,
                result.t,
                data.led_id[result.used],
                vec,
                [r.error for r in result.history],
            )
        report["runtime_s"]["command_total"] = time.perf_counter() - t_start
        atomic_write_text(tmp / "report.json", json.dumps(report, indent=1, default=float) + "\n")
    print(human_summary(report))
    print(
        f"  written to {target.path}/ (ceiling.csv, ceiling_shape_sigma.csv, report.json, "
        f"ceiling.ply{'' if args.no_plots else ', *.png'}"
        f"{'' if args.no_rrd else ', calibration.rrd'})"
    )
    if not result.summary.usable:
        why = "; ".join(result.summary.reasons) or "see report.json"
        print(f"hiball calibrate: not usable: {why}", file=sys.stderr)
    return 0 if result.summary.usable else 1
