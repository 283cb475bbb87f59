"""``hiball validate DATASET --ceiling MAP.csv [--head H.json] [--truth T] [-o OUTDIR] [--json]``.

Validation of a ceiling map (SPEC §7, thesis §4.2.4, §4.3.1): every pose of a campaign or
validation dataset is solved from its own sightings on the given map (homography, then
refinement); then the bar metric (when the dataset has bar poses) and, when a truth dataset is
found (``OUT/truth`` beside ``OUT/measurements``, or ``--truth``), the pose errors against the
true poses. Prints mm / degrees; ``-o`` writes ``validation.json`` and PNG plots.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from hiball_graph.fileio import json_safe

HELP = "validate a ceiling map: poses from sightings, bar metric, errors vs truth (SPEC §7)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dataset", help="campaign or validation dataset: OUT or OUT/measurements")
    parser.add_argument(
        "--ceiling", required=True, help="ceiling map CSV (led_id,x,y,z[,sx,sy,sz])"
    )
    parser.add_argument("--head", help="head model JSON (default: the dataset's head.json)")
    parser.add_argument(
        "--truth", help="truth dataset (default: OUT/truth beside OUT/measurements, if present)"
    )
    parser.add_argument("-o", "--out", help="write OUTDIR/validation.json and PNG plots")
    parser.add_argument("--json", action="store_true", help="print the JSON summary to stdout")
    parser.add_argument(
        "--led-sigma",
        default="auto",
        metavar="CSV|auto|none",
        help="weight each sighting by its LED's uncertainty from this map CSV's sx, sy, sz "
        "(the shape sigma); auto (default): ceiling_shape_sigma.csv beside --ceiling if present",
    )
    parser.add_argument(
        "--reject-k",
        type=float,
        default=None,
        help="drop sightings whose normalized residual exceeds K sigma and refine again",
    )


def run(args: argparse.Namespace) -> int:
    from hiball_graph.dataset import (
        dataset_head,
        load_dataset,
        map_sigma_beside,
        read_ceiling_csv,
        resolve_dataset,
        truth_dataset,
    )
    from hiball_graph.validation_report import validate_map

    t_start = time.perf_counter()
    meas_dir, truth_dir = resolve_dataset(args.dataset, args.truth)
    ds = load_dataset(meas_dir, expected_kind=("campaign", "validation"))
    model, head_source = dataset_head(ds, args.head)
    map_ids, map_xyz, _ = read_ceiling_csv(args.ceiling)
    map_sigma, sigma_source = map_sigma_beside(args.led_sigma, args.ceiling, map_ids)
    truth = truth_dataset(truth_dir, ds)
    names = {
        "map": str(args.ceiling),
        "head": head_source,
        "sigma_source": sigma_source,
        "truth": str(truth_dir),
    }
    result = validate_map(ds, model, map_ids, map_xyz, map_sigma, truth, args.reject_k, names)
    lines = list(result.lines)
    report = result.report
    report["runtime_s"] = time.perf_counter() - t_start

    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        from hiball_graph.fileio import atomic_write_text
        from hiball_graph.viz.validation import plot_bar_errors, plot_pose_error_map

        written = [out / "validation.json"]
        metric, errors, solved = result.metric, result.errors, result.solved
        ok = solved.converged
        if metric is not None and metric.n_pairs:
            written.append(plot_bar_errors(metric, out / "bar_errors.png"))
        if errors is not None and len(errors.pose_ids):
            written.append(
                plot_pose_error_map(
                    solved.t[ok][:, :2],
                    errors.position_norm_m,
                    result.map_xyz[:, :2],
                    out / "pose_errors.png",
                    failed_xy=result.initial_t[~ok][:, :2],
                )
            )
        atomic_write_text(
            written[0], json.dumps(json_safe(report), indent=1, allow_nan=False) + "\n"
        )
        lines.append("written: " + ", ".join(str(w) for w in written))
    lines.append(f"run time {time.perf_counter() - t_start:.1f} s")
    if args.json:
        print(json.dumps(json_safe(report), indent=1, allow_nan=False))
    else:
        print("\n".join(lines))
    return 0
