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
import math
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
        help="weight each sighting by its LED's uncertainty from this map CSV's sx, sy, sz "
        "(the shape sigma); auto: ceiling_shape_sigma.csv beside --ceiling if present",
    )
    parser.add_argument(
        "--reject-k",
        type=float,
        default=None,
        help="drop sightings whose normalized residual exceeds K sigma and refine again "
        "(default: keep all)",
    )


def _led_sigma(args, map_ids: np.ndarray) -> tuple[np.ndarray | None, str]:
    """(per-LED sigma (M, 3) aligned with map_ids, or None; a line saying where it came from)."""
    from hiball_graph.inputs import read_map

    choice = args.led_sigma
    if choice == "none":
        return None, "not used (--led-sigma none)"
    if choice == "auto":
        candidate = Path(args.ceiling).with_name("ceiling_shape_sigma.csv")
        if not candidate.exists():
            return None, "not used (no ceiling_shape_sigma.csv beside the map)"
        choice = str(candidate)
    ids, _, sigma = read_map(choice)
    if sigma is None:
        raise ValueError(f"{choice}: has no sx, sy, sz columns to weight sightings with")
    pos = {int(i): k for k, i in enumerate(ids)}
    missing = [int(i) for i in map_ids if int(i) not in pos]
    if missing:
        raise ValueError(
            f"{choice}: {len(missing)} LEDs of the map are missing (e.g. {missing[0]})"
        )
    aligned = sigma[[pos[int(i)] for i in map_ids]]
    return aligned, f"sightings weighted by the LED shape sigma of {choice}"


def _truth_rows(truth, pose_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    from hiball_graph.geometry import rotation_from_quat

    tp = truth.table("truth_poses")
    index = {int(p): i for i, p in enumerate(tp["pose_id"])}
    rows = np.array([index[int(p)] for p in pose_ids], dtype=np.int64)
    q = np.column_stack([tp["qw"], tp["qx"], tp["qy"], tp["qz"]])[rows]
    t = np.column_stack([tp["x"], tp["y"], tp["z"]])[rows]
    return rotation_from_quat(q).reshape(-1, 3, 3), t.reshape(-1, 3)


def _deg(x: float) -> float:
    return math.degrees(x)


def run(args: argparse.Namespace) -> int:
    from hiball_graph import plausibility as pl
    from hiball_graph import validation as val
    from hiball_graph.compare import map_differences
    from hiball_graph.dataset import check_truth, load_dataset, resolve_dataset
    from hiball_graph.geometry import quat_from_rotation
    from hiball_graph.inputs import head_for, read_map
    from hiball_graph.output import prepare_output, writing

    t_start = time.perf_counter()
    say = progress_printer(args)
    if args.reject_k is not None and not args.reject_k > 0:
        raise ValueError(f"--reject-k {args.reject_k}: a rejection threshold is > 0 (sigma)")
    meas_dir, truth_dir = resolve_dataset(args.dataset, args.truth)
    sigma_csv = {"auto": Path(args.ceiling).with_name("ceiling_shape_sigma.csv"), "none": None}
    inputs = [
        meas_dir,
        truth_dir,
        args.ceiling,
        args.head,
        sigma_csv.get(args.led_sigma, args.led_sigma),
    ]
    target = None
    if args.out:
        target = prepare_output(args.out, "validate", overwrite=args.overwrite, inputs=inputs)
    ds = load_dataset(meas_dir, expected_kind=("campaign", "validation"))
    model, head_source = head_for(args.head, ds)
    map_ids, map_xyz, _ = read_map(args.ceiling)
    map_sigma, sigma_source = _led_sigma(args, map_ids)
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
    warnings = print_warnings("validate", pl.refuse_or_warnings(findings))
    truth = None
    if truth_dir is not None:
        truth = load_dataset(truth_dir, expected_kind="truth")
        check_truth(truth, ds)

    poses = ds.table("poses")
    pose_ids = poses["pose_id"]
    sightings = val.sightings_from_dataset(ds)
    t0 = time.perf_counter()
    say(f"validate: solving {len(pose_ids)} poses of {meas_dir} on {args.ceiling}")
    solved = val.solve_poses(
        model, sightings, map_ids, map_xyz, pose_ids, reject_k=args.reject_k, map_sigma=map_sigma
    )
    t_solve = time.perf_counter() - t0
    ok = solved.converged

    lines = [
        f"validation of {args.ceiling} on {meas_dir} ({ds.kind}, id {ds.dataset_id!r})",
        f"  head model: {head_source}",
        f"  LED uncertainty: {sigma_source}",
        f"  poses: {len(pose_ids)}, solved {int(ok.sum())}, failed {int((~ok).sum())} "
        f"({t_solve:.1f} s); normalized residual RMS median "
        f"{np.nanmedian(solved.rms) if ok.any() else float('nan'):.2f}",
    ]
    if solved.n_unmapped:
        lines.append(f"  {solved.n_unmapped} sightings of LEDs absent from the map were ignored")
    for pid, msg in solved.failed[:20]:
        lines.append(f"  failed pose {pid}: {msg}")
    if len(solved.failed) > 20:
        lines.append(f"  ... and {len(solved.failed) - 20} more failed poses")

    report: dict = {
        "dataset": str(meas_dir),
        "dataset_id": ds.dataset_id,
        "kind": ds.kind,
        "ceiling": str(args.ceiling),
        "head": head_source,
        "truth": str(truth_dir) if truth is not None else None,
        "n_poses": len(pose_ids),
        "n_solved": int(ok.sum()),
        "failed": [{"pose_id": p, "message": m} for p, m in solved.failed],
        "n_unmapped_sightings": solved.n_unmapped,
        "input_warnings": warnings,
        "requirement": {
            "max_position_m": val.REQUIREMENT_POSITION_M,
            "max_orientation_rad": val.REQUIREMENT_ORIENTATION_RAD,
            "source": "thesis table 1.1",
        },
    }

    metric = None
    on_bar = poses["bar_position"] >= 0
    if ds.has_table("bar") and on_bar.any():
        lengths = val.bar_lengths_from_table(ds.table("bar"))
        metric = val.bar_metric(
            solved.R,
            solved.t,
            poses["bar_position"],
            poses["station"],
            poses["orientation_deg"],
            lengths,
            valid=ok,
            pose_ids=pose_ids,
        )
        lines += val.format_bar_metric(metric)
        report["bar_metric"] = metric.summary_dict()
    elif on_bar.any():
        lines.append("bar metric: the dataset has bar poses but no 'bar' table of known lengths")

    errors = None
    if truth is not None:
        R_true, t_true = _truth_rows(truth, pose_ids)
        errors = val.pose_errors(solved.R[ok], solved.t[ok], R_true[ok], t_true[ok], pose_ids[ok])
        lines += val.format_pose_errors(errors, f"pose errors vs truth ({truth_dir})")
        report["pose_errors"] = errors.summary_dict()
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
                f"{_deg(aligned.orientation['max']):.5f} deg"
            )
            report["pose_errors_aligned"] = aligned.summary_dict()
        d = None
        if truth.has_table("truth_ceiling"):
            tc = truth.table("truth_ceiling")
            try:
                d = map_differences(
                    tc["led_id"],
                    np.column_stack([tc["x"], tc["y"], tc["z"]]),
                    map_ids,
                    map_xyz,
                    name_a=str(truth_dir),
                    name_b=str(args.ceiling),
                    allow_partial=True,
                )
            except ValueError as exc:
                d = None
                lines.append(f"  map vs truth_ceiling: not compared ({exc})")
        if d is not None:
            lines.append(
                f"  map vs truth_ceiling ({len(d.ids)} LEDs): raw RMS {d.raw_rms * 1e3:.4f} mm, "
                f"after rigid alignment RMS {d.rms * 1e3:.4f} mm, max {d.max * 1e3:.4f} mm"
            )
            report["map_vs_truth"] = {
                k: v for k, v in d.summary_dict().items() if k in ("n_leds", "aligned", "raw")
            }
    per_pose = []
    q = quat_from_rotation(np.where(ok[:, None, None], solved.R, np.eye(3)))
    err_by_id = {}
    if errors is not None:
        err_by_id = {
            int(p): (float(a), float(b))
            for p, a, b in zip(errors.pose_ids, errors.position_norm_m, errors.angle_rad)
        }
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
        per_pose.append(row)
    report["poses"] = per_pose
    report["runtime_s"] = time.perf_counter() - t_start

    if target is not None:
        from hiball_graph.viz.validation import plot_bar_errors, plot_pose_error_map

        say(f"writing {target.path}")
        written = ["validation.json"]
        with writing(target, inputs) as out:
            if metric is not None and metric.n_pairs:
                written.append(plot_bar_errors(metric, out / "bar_errors.png").name)
            t_init = np.column_stack([poses["x"], poses["y"], poses["z"]])
            leds_xy = map_xyz[:, :2]
            if errors is not None and len(errors.pose_ids):
                written.append(
                    plot_pose_error_map(
                        solved.t[ok][:, :2],
                        errors.position_norm_m,
                        leds_xy,
                        out / "pose_errors.png",
                        failed_xy=t_init[~ok][:, :2],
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
