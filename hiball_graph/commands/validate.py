"""``hiball validate DATASET --ceiling MAP.csv [--head FILE] [--truth T] [-o DIR] [--json]``.

Validation of a ceiling map (thesis §4.2.4, §4.3.1): every pose of a campaign or validation
dataset is solved from its own sightings on the given map (homography, then refinement); then
the bar metric (when the dataset has bar poses) and, when a truth dataset is found
(``OUT/truth`` beside ``OUT/measurements``, or ``--truth``), the pose errors against the true
poses. Prints mm / degrees; ``-o DIR`` writes DIR/validation.json and PNG plots, whole at the
end.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from hiball_graph.commands.common import add_output_arguments, print_warnings, progress_printer
from hiball_graph.fileio import json_safe

HELP = "validate a ceiling map: poses from sightings, bar metric, errors vs truth"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dataset", help="campaign or validation dataset: OUT or OUT/measurements")
    parser.add_argument(
        "--ceiling", required=True, help="ceiling map CSV (led_id,x,y,z[,sx,sy,sz])"
    )
    parser.add_argument(
        "--head", metavar="FILE", help="head model JSON (default: the dataset's head.json)"
    )
    parser.add_argument(
        "--truth", help="truth dataset (default: OUT/truth beside OUT/measurements, if present)"
    )
    add_output_arguments(parser, "validation.json and PNG plots", required=False)
    parser.add_argument(
        "--json", action="store_true", help="print the JSON summary to stdout instead of text"
    )
    parser.add_argument(
        "--led-sigma",
        default="auto",
        metavar="CSV|auto|none",
        help="weight each sighting by its LED's shape uncertainty: a covariance sidecar "
        "(ceiling_covariance.csv: full 3 x 3, with campaign pose counts) or a map CSV's sx, sy, "
        "sz; auto: ceiling_covariance.csv beside --ceiling, else ceiling_shape_sigma.csv, if "
        "present",
    )
    parser.add_argument(
        "--min-led-poses",
        type=int,
        default=3,
        help="leave out LEDs that fewer campaign poses saw (needs the pose counts of "
        "ceiling_covariance.csv; 0: keep every LED)",
    )
    parser.add_argument(
        "--reject-k",
        type=float,
        default=None,
        help="drop sightings whose normalized residual exceeds K sigma and refine again "
        "(default: keep all)",
    )


def run(args: argparse.Namespace) -> int:
    from hiball_graph import plausibility as pl
    from hiball_graph.dataset import load_dataset, resolve_dataset, truth_dataset
    from hiball_graph.inputs import head_for, read_map, read_map_coefficients, read_map_uncertainty
    from hiball_graph.output import prepare_output, writing
    from hiball_graph.validation_report import validate_map

    t_start = time.perf_counter()
    say = progress_printer(args)
    if args.reject_k is not None and not args.reject_k > 0:
        raise ValueError(f"--reject-k {args.reject_k}: a rejection threshold is > 0 (sigma)")
    if args.min_led_poses < 0:
        raise ValueError(f"--min-led-poses {args.min_led_poses}: a count is >= 0")
    meas_dir, truth_dir = resolve_dataset(args.dataset, args.truth)
    beside = Path(args.ceiling).with_name
    sigma_csv = {
        "auto": [beside("ceiling_shape_sigma.csv"), beside("ceiling_covariance.csv")],
        "none": [],
    }
    inputs = [
        meas_dir,
        truth_dir,
        args.ceiling,
        args.head,
        *sigma_csv.get(args.led_sigma, [args.led_sigma]),
    ]
    target = None
    if args.out:
        target = prepare_output(args.out, "validate", overwrite=args.overwrite, inputs=inputs)
    ds = load_dataset(meas_dir, expected_kind=("campaign", "validation"))
    model, head_source = head_for(args.head, ds)
    map_ids, map_xyz, _ = read_map(args.ceiling)
    map_k = read_map_coefficients(args.ceiling, map_ids)
    map_cov, map_sigma, n_poses, sigma_source = read_map_uncertainty(
        args.led_sigma, args.ceiling, map_ids
    )
    warnings = print_warnings("validate", pl.refuse_or_warnings(_input_findings(ds, meas_dir)))
    truth = truth_dataset(truth_dir, ds)
    names = {
        "map": str(args.ceiling),
        "head": head_source,
        "sigma_source": sigma_source,
        "truth": str(truth_dir),
    }
    result = validate_map(
        ds,
        model,
        map_ids,
        map_xyz,
        map_sigma,
        truth,
        args.reject_k,
        names,
        warnings,
        say,
        map_cov=map_cov,
        led_n_poses=n_poses,
        min_led_poses=args.min_led_poses,
        map_k=map_k,
    )
    lines = list(result.lines)
    report = result.report
    report["runtime_s"] = time.perf_counter() - t_start

    if target is not None:
        from hiball_graph.viz.validation import plot_bar_errors, plot_pose_error_map

        say(f"writing {target.path}")
        written = ["validation.json"]
        metric, errors, solved = result.metric, result.errors, result.solved
        ok = solved.converged
        with writing(target, inputs) as out:
            if metric is not None and metric.n_pairs:
                written.append(plot_bar_errors(metric, out / "bar_errors.png").name)
            if errors is not None and len(errors.pose_ids):
                written.append(
                    plot_pose_error_map(
                        solved.t[ok][:, :2],
                        errors.position_norm_m,
                        result.map_xyz[:, :2],
                        out / "pose_errors.png",
                        failed_xy=result.initial_t[~ok][:, :2],
                    ).name
                )
            (out / "validation.json").write_text(
                json.dumps(json_safe(report), indent=1, allow_nan=False) + "\n"
            )
        lines.append(f"written to {target.path}/: " + ", ".join(written))
    lines.append(f"run time {time.perf_counter() - t_start:.1f} s")
    if args.json:
        print(json.dumps(json_safe(report), indent=1, allow_nan=False))
    else:
        print("\n".join(lines))
    return 0


def _input_findings(ds, meas_dir: Path) -> list:
    """Plausibility findings of the dataset's sightings' sigmas and its bar (before solving)."""
    from hiball_graph import plausibility as pl

    s_file = str(meas_dir / ds.manifest["tables"]["sightings"]["file"])
    s_tab = ds.table("sightings")
    sig = np.column_stack([s_tab["sigma_u"], s_tab["sigma_v"]])
    findings = pl.check_sigmas(sig, s_file, ("sigma_u", "sigma_v"))
    p_tab = ds.table("poses")
    if ds.has_table("bar") and (p_tab["bar_position"] >= 0).any():
        bar = ds.table("bar")
        findings += pl.check_bar(
            bar["station_a"],
            bar["station_b"],
            bar["length_m"],
            str(meas_dir / ds.manifest["tables"]["bar"]["file"]),
            p_tab["bar_position"],
            p_tab["station"],
            p_tab["orientation_deg"],
            np.column_stack([p_tab["x"], p_tab["y"], p_tab["z"]]),
            str(meas_dir / ds.manifest["tables"]["poses"]["file"]),
            min_positions=1,
        )
    return findings
