"""``hiball track DATASET --ceiling MAP.csv [--head FILE] --method isam2|scaat -o DIR [--truth T]``.

Runs an online tracker over a trajectory dataset's sightings and writes DIR/poses.csv
(t, x, y, z, qw, qx, qy, qz, sigma_x..z (m, W), sigma_rx..rz (rad, body)), DIR/summary.json
(throughput, latency per sighting, memory, errors vs truth when a truth dataset is found:
OUT/truth beside OUT/measurements, or --truth; the counts of the per-sighting decisions and the
losses and re-initializations), DIR/errors.png, DIR/latency.png, DIR/innovation.png,
DIR/track.rrd (rerun, with its review layout; ``--spawn`` / ``--connect [URL]`` stream it to a
viewer while the tracker runs).
With ``--refine-map`` (iSAM2, off by default) the LEDs are variables with priors from the map's
sigma: DIR/map_changes.csv logs every change (t, LED, before, after, delta, sigma, sightings)
and DIR/ceiling_refined.csv is the refined map. DIR is written whole at the end; the stream is
checked first (enough sightings, increasing time stamps, sigmas; ``hiball_graph.plausibility``).
Methods and options: docs/tracking.md.
"""

from __future__ import annotations

import argparse
import json
import sys
from contextlib import ExitStack

import numpy as np

from hiball_graph.commands.common import (
    add_live_arguments,
    add_output_arguments,
    live_viewer,
    print_warnings,
    progress_printer,
    show_bars,
)
from hiball_graph.fileio import json_safe

HELP = (
    "track a trajectory dataset online (iSAM2 fixed-lag or SCAAT) and report; "
    "or live: --device DEVICE, --replay DATASET [--realtime] (docs/live_tracking.md)"
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dataset", nargs="?", help="trajectory dataset (OUT or OUT/measurements)")
    parser.add_argument(
        "--ceiling",
        metavar="FILE",
        help="ceiling map CSV (led_id,x,y,z[,sx,sy,sz]); required with a DATASET (default live: "
        "the recording's or the simulated rig's map)",
    )
    parser.add_argument(
        "--head", metavar="FILE", help="head model JSON (default: the dataset's head.json)"
    )
    parser.add_argument(
        "--method", choices=("isam2", "scaat"), default="isam2", help="tracker (docs/tracking.md)"
    )
    add_output_arguments(
        parser,
        "poses.csv, summary.json, latency.png, errors.png, track.rrd (+ map refinement); "
        "required with a DATASET",
        required=False,
    )
    parser.add_argument(
        "--truth", help="truth dataset (default: OUT/truth beside the dataset, if present)"
    )
    parser.add_argument("--q-v", type=float, default=0.03, help="white acceleration, (m/s)^2/s")
    parser.add_argument(
        "--q-omega", type=float, default=0.05, help="white angular acceleration, (rad/s)^2/s"
    )
    parser.add_argument(
        "--sightings-per-state", type=int, default=4, help="iSAM2: sightings per pose state"
    )
    parser.add_argument("--lag", type=float, default=0.05, help="iSAM2 smoother lag, s")
    parser.add_argument("--autocalibrate", action="store_true", help="SCAAT LED auto-calibration")
    parser.add_argument(
        "--refine-map",
        action="store_true",
        help="iSAM2 online map refinement: LED variables with priors from the map's sigma, "
        "every change logged to DIR/map_changes.csv",
    )
    parser.add_argument("--relinearize", action="store_true", help="iSAM2: enable relinearization")
    parser.add_argument("--no-rrd", action="store_true", help="do not write track.rrd")
    add_live_arguments(parser)
    from hiball_graph.commands.track_live import add_device_live_arguments

    add_device_live_arguments(parser)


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
    if args.device or args.replay:  # live: hiball_graph/commands/track_live.py
        from hiball_graph.commands.track_live import run_session

        if args.dataset:
            raise ValueError("give a DATASET, --device or --replay, not several")
        return run_session(args, args.record, args.out)
    if not (args.dataset and args.ceiling and args.out):
        raise ValueError("a DATASET needs --ceiling and -o DIR (or track live: --device, --replay)")
    from hiball_graph import plausibility as pl
    from hiball_graph.dataset import load_dataset, resolve_dataset, truth_dataset, write_ceiling_csv
    from hiball_graph.fileio import atomic_write_text
    from hiball_graph.inputs import head_for, read_map
    from hiball_graph.output import prepare_output, writing
    from hiball_graph.tracking.common import LedMap
    from hiball_graph.tracking.evaluate import TruthTrajectory
    from hiball_graph.tracking.pipeline import track_stream, tracker_options
    from hiball_graph.viz.tracking import plot_errors, plot_innovation, plot_latency

    say = progress_printer(args)
    meas_dir, truth_dir = resolve_dataset(args.dataset, args.truth)
    inputs = [meas_dir, truth_dir, args.ceiling, args.head]
    target = prepare_output(args.out, "track", overwrite=args.overwrite, inputs=inputs)
    live = live_viewer(args)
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
    ds = load_dataset(meas_dir, expected_kind="trajectory")
    model, head_src = head_for(args.head, ds)
    ids, xyz, sig = read_map(args.ceiling)
    leds = LedMap.from_ids(ids, xyz, sig)
    tab = ds.table("trajectory_sightings")
    stream_file = str(meas_dir / ds.manifest["tables"]["trajectory_sightings"]["file"])
    if int(tab["led_id"].max()) >= len(leds.positions):
        raise ValueError(
            f"{args.ceiling}: the map has {len(leds.positions)} LEDs but the dataset "
            f"sights LED {int(tab['led_id'].max())}"
        )
    findings = pl.check_count(len(tab["t"]), pl.MIN_TRACKING_SIGHTINGS, stream_file, "sightings")
    findings += pl.check_timestamps(tab["t"], stream_file)
    findings += pl.check_sigmas(tab["sigma"], stream_file, ("sigma",))
    warnings = print_warnings("track", pl.refuse_or_warnings(findings))
    truth = None
    tds = truth_dataset(truth_dir, ds)
    if tds is not None and tds.has_table("truth_trajectory"):
        truth = TruthTrajectory.from_table(tds.table("truth_trajectory"))
    names = {
        "dataset": str(meas_dir),
        "ceiling": str(args.ceiling),
        "head": head_src,
        "truth": str(truth_dir) if truth is not None else None,
    }
    with ExitStack() as stack:
        recorder = None
        if live is not None or not args.no_rrd:
            from hiball_graph.viz.recording import Recording
            from hiball_graph.viz.tracking import TrackRecorder, tracking_blueprint

            recording = stack.enter_context(
                Recording("hiball-track", tracking_blueprint(), live, not args.no_rrd)
            )
            recorder = TrackRecorder(recording)
            recorder.start(leds.positions, model)
            if live is not None:
                say(f"streaming to the rerun viewer at {live.url}")
        report = track_stream(
            args.method,
            model,
            leds,
            tab,
            opts,
            truth,
            names,
            show_bars(args),
            warnings,
            say,
            observer=None if live is None else recorder.observe,
        )
        result, errors, summary, tracker = report.run, report.errors, report.summary, report.tracker
        extra = ["map_changes.csv", "ceiling_refined.csv"] if "map_refinement" in summary else []
        if recorder is not None:
            recorder.finish(
                result,
                leds.positions,
                report.truth_positions,
                None if errors is None else np.nan_to_num(errors[0]),
                None if errors is None else np.nan_to_num(errors[1]),
                report.gate,
            )
        say(f"writing {target.path}")
        with writing(target, inputs) as out:
            atomic_write_text(out / "poses.csv", _poses_csv(result))
            atomic_write_text(out / "summary.json", json.dumps(json_safe(summary), indent=2) + "\n")
            if extra:
                atomic_write_text(out / "map_changes.csv", _map_changes_csv(tracker.map_changes))
                ref = tracker.refined_map()
                write_ceiling_csv(
                    out / "ceiling_refined.csv",
                    np.arange(len(ref.positions)),
                    ref.positions,
                    ref.sigma,
                )
            plot_latency(
                out / "latency.png", result.latency_s, f"{args.method}: latency per sighting"
            )
            plot_innovation(out / "innovation.png", result.decisions, report.gate, args.method)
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
                recording.save(out / "track.rrd")
    print("\n".join(report.lines()))
    print(
        f"wrote {target.path}/poses.csv, summary.json, latency.png, innovation.png"
        + (", errors.png" if errors is not None else "")
        + ("" if args.no_rrd else ", track.rrd")
        + "".join(f", {x}" for x in extra)
    )
    ts = summary["tracker"]
    if not ts["usable"]:
        print(
            f"hiball track: not usable: {ts.get('message') or 'see summary.json'}",
            file=sys.stderr,
        )
    return 0 if ts["usable"] else 1
