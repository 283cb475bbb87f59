"""``hiball calibrate DATASET -o OUT``: ceiling calibration by bundle adjustment (SPEC §6).

Reads a campaign dataset (DATASET or DATASET/measurements), calibrates, and writes into OUT:
ceiling.csv (led_id,x,y,z,sx,sy,sz in m, ceiling frame), ceiling_shape_sigma.csv (same map, σ of
the shape after a rigid fit), report.json (docs/calibration_report.md),
PNG plots, calibration.rrd (rerun) and ceiling.ply (open3d). Everything is first written into a
temporary sibling directory, which replaces OUT only once complete. Compares with the truth in
DATASET/../truth or --truth when present (report only; the estimator never sees it).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HELP = "calibrate the ceiling LEDs of a static bar campaign (bundle adjustment, SPEC §6)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dataset", help="campaign dataset directory (or its parent with measurements/)")
    p.add_argument("-o", "--out", required=True, help="output directory")
    p.add_argument(
        "--bar",
        choices=("free", "constrained", "off"),
        default="free",
        help="free: poses free, bar sets the scale (default); constrained: thesis "
        "eq. 4.26; off: bar unused",
    )
    p.add_argument("--optimizer", choices=("dogleg", "lm"), default="dogleg")
    p.add_argument("--robust", choices=("none", "huber", "cauchy"), default="none")
    p.add_argument("--robust-threshold", type=float, default=3.0, help="kernel k in sigma (3)")
    p.add_argument(
        "--reject-sigma",
        type=float,
        default=4.0,
        help="reject sightings beyond this whitened residual, then re-solve (4; 0: off)",
    )
    p.add_argument("--gauge", choices=("led-priors", "first-pose"), default="led-priors")
    p.add_argument("--covariance", choices=("schur", "gtsam", "none"), default="schur")
    p.add_argument("--max-iterations", type=int, default=100)
    p.add_argument("--head", help="head-model JSON to use instead of the dataset's head.json")
    p.add_argument("--truth", help="truth dataset to compare with (default DATASET/../truth)")
    p.add_argument("--no-plots", action="store_true", help="do not write PNG plots")
    p.add_argument("--no-rrd", action="store_true", help="do not write calibration.rrd")
    p.add_argument("--quiet", action="store_true", help="no per-iteration progress")


def _write_ceiling_csv(path: Path, leds: np.ndarray, sigma: np.ndarray) -> None:
    try:
        from hiball_graph.dataset import write_ceiling_csv
    except ImportError:  # pragma: no cover - the dataset module provides it
        from hiball_graph.fileio import atomic_write_text

        rows = ["led_id,x,y,z,sx,sy,sz"] + [
            ",".join([str(j), *(repr(float(v)) for v in (*leds[j], *sigma[j]))])
            for j in range(len(leds))
        ]
        atomic_write_text(path, "\n".join(rows) + "\n")
        return
    write_ceiling_csv(path, np.arange(len(leds)), leds, np.maximum(sigma, 1e-15))


def run(args: argparse.Namespace) -> int:
    from hiball_graph.calibration.evaluation import compare_to_truth, load_truth
    from hiball_graph.calibration.metrics import per_view_rms, residual_vectors_world
    from hiball_graph.calibration.problem import campaign_from_dataset
    from hiball_graph.calibration.report import build_report, human_summary
    from hiball_graph.calibration.solve import CalibrationOptions, calibrate
    from hiball_graph.dataset import load_dataset, resolve_dataset
    from hiball_graph.fileio import atomic_write_text
    from hiball_graph.head import load_head

    t_start = time.perf_counter()
    mdir, truth_path = resolve_dataset(args.dataset, args.truth)
    dataset = load_dataset(mdir, expected_kind=("campaign", "validation"))
    head = load_head(args.head) if args.head else None
    data = campaign_from_dataset(dataset, head=head)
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
    print(
        f"calibrate: {mdir}: {data.n_poses} poses, {data.n_sightings} sightings, "
        f"{data.n_leds} LEDs; bar {args.bar}, {args.optimizer}",
        flush=True,
    )

    def progress(stage: str, it: int, cost: float) -> None:
        if not args.quiet:
            print(
                f"  [{time.perf_counter() - t_start:6.1f} s] {stage} iteration {it}: cost {cost:.8g}",
                flush=True,
            )

    result = calibrate(data, options, progress)
    comparison = None
    if truth_path is not None:
        comparison = compare_to_truth(result, data, load_truth(truth_path, dataset))
    inputs = {
        "dataset": str(mdir),
        "dataset_id": dataset.dataset_id,
        "head": args.head or "dataset head.json",
        "truth": None if truth_path is None else str(truth_path),
    }
    report = build_report(data, result, comparison, inputs)

    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    tmp.chmod(0o755)
    try:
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
        if out.exists():
            old = out.with_name(f".{out.name}.old-{int(time.time())}")
            out.replace(old)
            tmp.replace(out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            tmp.replace(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    print(human_summary(report))
    print(
        f"  written to {out}/ (ceiling.csv, ceiling_shape_sigma.csv, report.json, ceiling.ply"
        f"{'' if args.no_plots else ', *.png'}{'' if args.no_rrd else ', calibration.rrd'})"
    )
    return 0 if result.summary.usable else 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(run(argparse.ArgumentParser().parse_args()))
