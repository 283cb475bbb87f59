"""``hiball track DATASET --ceiling MAP.csv [--head H.json] --method isam2|scaat -o OUT [--truth T]``.

Runs an online tracker over a trajectory dataset's sightings (SPEC §5) and writes OUT/poses.csv
(t, x, y, z, qw, qx, qy, qz, sigma_x..z (m, W), sigma_rx..rz (rad, body)), OUT/summary.json
(throughput, latency per sighting, memory, errors vs truth when a truth dataset is found:
OUT/truth beside OUT/measurements, or --truth), OUT/errors.png, OUT/latency.png, OUT/track.rrd.
With ``--refine-map`` (iSAM2, off by default) the LEDs are variables with priors from the map's
sigma: OUT/map_changes.csv logs every change (t, LED, before, after, delta, sigma, sightings)
and OUT/ceiling_refined.csv is the refined map. Methods and options: docs/tracking.md.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from hiball_graph.fileio import json_safe

HELP = "track a trajectory dataset online (iSAM2 fixed-lag or SCAAT) and report (SPEC §5)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dataset", help="trajectory dataset (OUT or OUT/measurements)")
    parser.add_argument(
        "--ceiling", required=True, help="ceiling map CSV (led_id,x,y,z[,sx,sy,sz])"
    )
    parser.add_argument("--head", help="head model JSON (default: the dataset's head.json)")
    parser.add_argument("--method", choices=("isam2", "scaat"), default="isam2")
    parser.add_argument("-o", "--out", required=True, type=Path, help="output directory")
    parser.add_argument("--truth", help="truth dataset (default: OUT/truth beside the dataset)")
    parser.add_argument(
        "--q-v", type=float, default=0.03, help="white acceleration (m/s)^2/s (default 0.03)"
    )
    parser.add_argument(
        "--q-omega", type=float, default=0.05, help="angular (rad/s)^2/s (default 0.05)"
    )
    parser.add_argument("--sightings-per-state", type=int, default=4, help="iSAM2 decimation")
    parser.add_argument("--lag", type=float, default=0.05, help="iSAM2 smoother lag, s")
    parser.add_argument("--autocalibrate", action="store_true", help="SCAAT LED auto-calibration")
    parser.add_argument(
        "--refine-map",
        action="store_true",
        help="iSAM2 online map refinement: LED variables with priors from the map's sigma, "
        "every change logged to OUT/map_changes.csv (off by default)",
    )
    parser.add_argument(
        "--relinearize", action="store_true", help="iSAM2: enable relinearization (off by default)"
    )
    parser.add_argument("--no-rrd", action="store_true", help="skip the rerun recording")


def _poses_csv(run) -> str:
    q = run.quaternions
    cols = [
        "t",
        "x",
        "y",
        "z",
        "qw",
        "qx",
        "qy",
        "qz",
        "sigma_x_m",
        "sigma_y_m",
        "sigma_z_m",
        "sigma_rx_rad",
        "sigma_ry_rad",
        "sigma_rz_rad",
        "status",
    ]
    lines = [",".join(cols)]
    for i in range(len(run.t)):
        vals = [run.t[i], *run.p[i], *q[i], *run.sigma_p[i], *run.sigma_r[i]]
        lines.append(",".join(repr(float(v)) for v in vals) + f",{run.status[i]}")
    return "\n".join(lines) + "\n"


def _map_changes_csv(changes) -> str:
    """One row per logged LED update of the map refinement (m, s)."""
    cols = "t,led_id,x_before,y_before,z_before,x_after,y_after,z_after,dx,dy,dz,moved_m,"
    cols += "sigma_x,sigma_y,sigma_z,n_sightings"
    lines = [cols]
    for c in changes:
        vals = [*c.before, *c.after, *c.delta, float(np.linalg.norm(c.delta)), *c.sigma]
        lines.append(
            f"{c.t!r},{c.led_id}," + ",".join(repr(float(v)) for v in vals) + f",{c.n_sightings}"
        )
    return "\n".join(lines) + "\n"


def run(args: argparse.Namespace) -> int:
    from hiball_graph.dataset import (
        dataset_head,
        load_dataset,
        read_ceiling_csv,
        resolve_dataset,
        truth_dataset,
        write_ceiling_csv,
    )
    from hiball_graph.fileio import atomic_write_text
    from hiball_graph.tracking.common import LedMap
    from hiball_graph.tracking.evaluate import TruthTrajectory
    from hiball_graph.tracking.pipeline import track_stream, tracker_options
    from hiball_graph.viz.tracking import plot_errors, plot_latency, write_rrd

    meas_dir, truth_dir = resolve_dataset(args.dataset, args.truth)
    ds = load_dataset(meas_dir, expected_kind="trajectory")
    model, head_src = dataset_head(ds, args.head)
    ids, xyz, sig = read_ceiling_csv(args.ceiling)
    leds = LedMap.from_ids(ids, xyz, sig)
    truth = None
    tds = truth_dataset(truth_dir, ds)
    if tds is not None and tds.has_table("truth_trajectory"):
        truth = TruthTrajectory.from_table(tds.table("truth_trajectory"))
    opts = tracker_options(
        args.method,
        args.q_v,
        args.q_omega,
        args.sightings_per_state,
        args.lag,
        refine_map=args.refine_map,
        relinearize=args.relinearize,
        autocalibrate=args.autocalibrate,
    )
    names = {
        "dataset": str(meas_dir),
        "ceiling": str(args.ceiling),
        "head": head_src,
        "truth": str(truth_dir) if truth is not None else None,
    }
    report = track_stream(
        args.method, model, leds, ds.table("trajectory_sightings"), opts, truth, names, True
    )
    result, errors, summary = report.run, report.errors, report.summary
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "poses.csv", _poses_csv(result))
    extra = []
    if "map_refinement" in summary:
        tracker = report.tracker
        atomic_write_text(out / "map_changes.csv", _map_changes_csv(tracker.map_changes))
        ref = tracker.refined_map()
        write_ceiling_csv(
            out / "ceiling_refined.csv", np.arange(len(ref.positions)), ref.positions, ref.sigma
        )
        extra = ["map_changes.csv", "ceiling_refined.csv"]
    atomic_write_text(out / "summary.json", json.dumps(json_safe(summary), indent=2) + "\n")
    plot_latency(out / "latency.png", result.latency_s, f"{args.method}: latency per sighting")
    if errors is not None:
        plot_errors(
            out / "errors.png",
            result.t,
            errors[0],
            errors[1],
            result.sigma_p,
            f"{args.method}: error vs truth",
        )
    if not args.no_rrd:
        write_rrd(
            out / "track.rrd",
            leds.positions,
            result.t,
            result.R,
            result.p,
            result.t_sighting,
            result.d2,
            result.latency_s,
            report.truth_positions,
            None if errors is None else np.nan_to_num(errors[0]),
            None if errors is None else np.nan_to_num(errors[1]),
        )
    print("\n".join(report.lines()))
    print(
        f"wrote {out}/poses.csv, summary.json, latency.png"
        + (", errors.png" if errors is not None else "")
        + ("" if args.no_rrd else ", track.rrd")
        + "".join(f", {x}" for x in extra)
    )
    return 0 if report.usable else 1
