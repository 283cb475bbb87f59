"""``hiball track DATASET --ceiling MAP.csv [--head FILE] --method isam2|scaat -o DIR [--truth T]``.

Runs an online tracker over a trajectory dataset's sightings and writes DIR/poses.csv
(t, x, y, z, qw, qx, qy, qz, sigma_x..z (m, W), sigma_rx..rz (rad, body), status: initializing,
tracking, or a "lost" row (no pose) at each loss), DIR/summary.json (throughput, latency per
sighting, memory, errors vs truth when a truth dataset is found: OUT/truth beside
OUT/measurements, or --truth; the counts of the per-sighting decisions, every event with its
cause, the diagnosis: periods without a track, share rejected, median whitened innovation
against its expected value, "the map does not fit"; the LEDs flagged with their evidence),
DIR/decisions.csv (one row per sighting: what the tracker decided and why), DIR/leds.csv
(per LED: sightings, tested, used, rejected, flagged), DIR/errors.png, DIR/latency.png,
DIR/innovation.png, DIR/track.rrd (rerun, with its review layout; ``--spawn`` / ``--connect
[URL]`` stream it to a viewer while the tracker runs).
With ``--refine-map`` (either method; off by default) the LEDs the tracker flags, and those
with a large map sigma, are re-estimated: DIR/map_changes.csv logs each (t, LED, before, after,
delta, sigma, sightings, kind) and DIR/ceiling_refined.csv is the refined map. DIR is written whole at the end; the stream is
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
    add_motion_arguments,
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
        help="ceiling map CSV (led_id,x,y,z[,sx,sy,sz]), e.g. from `hiball calibrate`; required "
        "with a DATASET and with --device (default with --replay: the map the recording was "
        "tracked on)",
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
    add_motion_arguments(parser)
    parser.add_argument(
        "--refine-map",
        "--autocalibrate",
        dest="refine_map",
        action="store_true",
        help="re-estimate the LEDs the tracker flags (and those with a map sigma over 0.5 mm); "
        "each change logged to DIR/map_changes.csv, the map to DIR/ceiling_refined.csv",
    )
    parser.add_argument("--relinearize", action="store_true", help="iSAM2: enable relinearization")
    parser.add_argument("--no-rrd", action="store_true", help="do not write track.rrd")
    add_live_arguments(parser)
    from hiball_graph.commands.track_live import add_device_live_arguments

    add_device_live_arguments(parser)


def _poses_csv(run) -> str:
    """Estimates and, at each loss, a "lost" row without a pose, in time order."""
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
    lost = [e.t for e in run.decisions.events if e.kind == "lost"] if run.decisions else []
    k = 0
    blank = ",".join(["nan"] * 13)
    for i in range(len(run.t)):
        while k < len(lost) and lost[k] <= run.t[i]:
            lines.append(f"{lost[k]!r},{blank},lost")
            k += 1
        vals = [run.t[i], *run.p[i], *q[i], *run.sigma_p[i], *run.sigma_r[i]]
        lines.append(",".join(repr(float(v)) for v in vals) + f",{run.status[i]}")
    lines += [f"{t!r},{blank},lost" for t in lost[k:]]
    return "\n".join(lines) + "\n"


def _decisions_csv(log) -> str:
    """One row per sighting: t, view, led_id, tested, d2, wu, wv, used, reason code and name."""
    from hiball_graph.tracking.decisions import Reason

    n = log.n
    names = np.array([r.name.lower() for r in Reason])[log.reason[:n].astype(np.int64)]
    cols = [
        np.char.mod("%.9g", log.t[:n]),
        log.view[:n].astype(str),
        log.led_id[:n].astype(str),
        log.tested.astype(int).astype(str),
        np.char.mod("%.6g", log.d2[:n]),
        np.char.mod("%.6g", log.wu[:n]),
        np.char.mod("%.6g", log.wv[:n]),
        log.accepted.astype(int).astype(str),
        log.reason[:n].astype(str),
        names,
    ]
    head = "t,view,led_id,tested,d2,wu,wv,used,reason,reason_name"
    rows = [",".join(r) for r in zip(*cols, strict=True)]
    return "\n".join([head, *rows]) + "\n"


def _leds_csv(table: dict) -> str:
    cols = list(table)
    lines = [",".join(cols)]
    for row in zip(*(table[c].tolist() for c in cols), strict=True):
        lines.append(",".join(f"{v:.6g}" if isinstance(v, float) else str(v) for v in row))
    return "\n".join(lines) + "\n"


def _map_changes_csv(changes) -> str:
    """One row per logged LED update of the map refinement (m, s)."""
    cols = "t,led_id,x_before,y_before,z_before,x_after,y_after,z_after,dx,dy,dz,moved_m,"
    cols += "sigma_x,sigma_y,sigma_z,n_sightings,kind"
    lines = [cols]
    for c in changes:
        vals = [*c.before, *c.after, *c.delta, float(np.linalg.norm(c.delta)), *c.sigma]
        lines.append(
            f"{c.t!r},{c.led_id},"
            + ",".join(repr(float(v)) for v in vals)
            + f",{c.n_sightings},{c.kind}"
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
    from hiball_graph.dataset import (
        load_dataset,
        read_ceiling_coefficients,
        resolve_dataset,
        truth_dataset,
        write_ceiling_csv,
    )
    from hiball_graph.fileio import atomic_write_text
    from hiball_graph.inputs import head_for, read_map, read_map_coefficients
    from hiball_graph.output import prepare_output, writing
    from hiball_graph.tracking.common import LedMap
    from hiball_graph.tracking.diagnosis import led_table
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
    )
    ds = load_dataset(meas_dir, expected_kind="trajectory")
    model, head_src = head_for(args.head, ds)
    ids, xyz, sig = read_map(args.ceiling)
    # a map of non-point LEDs (k, sk columns, docs/led_model.md): the trackers use its model
    leds = LedMap.from_ids(ids, xyz, sig, read_map_coefficients(args.ceiling, ids))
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
            atomic_write_text(out / "decisions.csv", _decisions_csv(result.decisions))
            atomic_write_text(
                out / "leds.csv",
                _leds_csv(led_table(result.decisions, tracker.health, len(leds.positions))),
            )
            if extra:
                atomic_write_text(out / "map_changes.csv", _map_changes_csv(tracker.map_changes))
                ref = tracker.refined_map()
                k = read_ceiling_coefficients(args.ceiling)  # kept as they were
                ksig = None
                if k is not None:
                    ksig = np.empty(len(ref.positions))
                    ksig[k[0]] = k[2]
                write_ceiling_csv(
                    out / "ceiling_refined.csv",
                    np.arange(len(ref.positions)),
                    ref.positions,
                    ref.sigma,
                    ref.k,
                    ksig,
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
        f"wrote {target.path}/poses.csv, summary.json, decisions.csv, leds.csv, latency.png, "
        "innovation.png"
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
