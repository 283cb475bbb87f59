"""Live tracking for ``hiball track --device DEVICE`` / ``--replay DATASET`` and ``hiball record``
(a helper of those commands, not a subcommand).

One session: a source (a controller through pyusb, or a recording), a tracker, the pose stream
(OSC over UDP, on by default to 127.0.0.1:9000), optionally the rerun viewer (``--spawn``,
``--connect URL``, ``--rrd FILE``), a poses.csv and summary (``-o OUT``) and a recording
(``--record DIR``). Ctrl-C ends a session cleanly. Library code: ``hiball_graph.tracking.live``,
``.sources``, ``.publish``, ``.recording``; ``hiball_graph.viz.live``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

__all__ = ["add_device_live_arguments", "run_session"]


def add_device_live_arguments(parser: argparse.ArgumentParser, record: bool = False) -> None:
    from hiball_graph.commands.device_options import add_device_arguments

    if not record:
        g = parser.add_argument_group("live tracking (instead of a DATASET)")
        g.add_argument(
            "--replay",
            metavar="DATASET",
            help="play a trajectory dataset through the live path (default: unused)",
        )
        g.add_argument(
            "--realtime", action="store_true", help="--replay at the recording's own pace"
        )
        g.add_argument(
            "--record",
            metavar="DIR",
            type=Path,
            help="also record the live stream into DIR, as `hiball record` (default: unused)",
        )
    add_device_arguments(parser, required=False)
    g = parser.add_argument_group("live output")
    g.add_argument(
        "--osc",
        default="127.0.0.1:9000",
        metavar="HOST:PORT",
        help="send every pose as OSC over UDP to HOST:PORT ('off': do not)",
    )
    g.add_argument(
        "--predict",
        action="store_true",
        help="also publish a pose the moment each read of the controller returns: the latest "
        "estimate extrapolated to the newest frame's time (flag 4 'predicted'; it does not "
        "include the frames read; the tracker's estimate follows); device only "
        "(docs/pose_stream.md)",
    )
    g.add_argument(
        "--view-file",
        metavar="FILE",
        help="write the live view to a rerun recording file (default: unused)",
    )
    g.add_argument(
        "--duration",
        type=float,
        help="stop after this many seconds of device time (default: run until Ctrl-C)",
    )
    g.add_argument(
        "--rows",
        type=int,
        help="LED rows of the ceiling (default: 35, with --scene the scene's, with --replay the "
        "recording's)",
    )
    g.add_argument(
        "--strips",
        type=int,
        help="strips of 8 LEDs per row (default: 10, with --scene the scene's, with --replay "
        "the recording's)",
    )
    g.add_argument(
        "--sim-clock",
        choices=("realtime", "virtual"),
        default="realtime",
        help="simulated rig only: device time runs with the wall clock, or as fast as the host "
        "reads (tests)",
    )
    g.add_argument(
        "--sim-hold",
        type=float,
        default=3.0,
        help="simulated rig only: seconds the head is held still at the start (acquisition)",
    )


def _map_from_dataset(ds):
    import tempfile

    from hiball_graph.dataset import read_ceiling_csv

    if not ds.has_file("ceiling"):
        return None
    with tempfile.TemporaryDirectory() as tmp:
        p = Path(tmp) / "ceiling.csv"
        p.write_bytes(ds.read_file("ceiling"))
        return read_ceiling_csv(p)


def _ceiling_text(ids, xyz, sigma) -> str:
    cols = "led_id,x,y,z" + (",sx,sy,sz" if sigma is not None else "")
    lines = [cols]
    for i in range(len(ids)):
        vals = [*xyz[i]] + ([*sigma[i]] if sigma is not None else [])
        lines.append(f"{int(ids[i])}," + ",".join(repr(float(v)) for v in vals))
    return "\n".join(lines) + "\n"


def run_session(
    args: argparse.Namespace, record_dir: Path | None = None, session_out: str | None = None
) -> int:
    """Run one live session (module docstring); returns the exit code."""
    from hiball_graph import __version__
    from hiball_graph.ceiling import CeilingLayout
    from hiball_graph.commands.common import live_viewer, progress_printer
    from hiball_graph.dataset import load_dataset, read_ceiling_csv, resolve_dataset
    from hiball_graph.fileio import atomic_write_text, json_safe
    from hiball_graph.head import head_from_dict, head_to_dict, load_head
    from hiball_graph.tracking.common import LedMap
    from hiball_graph.tracking.live import run_live
    from hiball_graph.tracking.pipeline import make_tracker
    from hiball_graph.tracking.publish import OscPoseStream, PoseCsv, parse_endpoint

    say = progress_printer(args)
    replay = getattr(args, "replay", None)
    if replay and args.device:
        raise ValueError("give --device or --replay, not both")
    if record_dir is not None and replay:
        raise ValueError("--record records a device, not a replay")
    from hiball_graph.output import (
        OutputTarget,
        finish_working,
        new_run_id,
        prepare_output,
        start_working,
        writing,
    )

    inputs = [replay, args.ceiling, args.head, getattr(args, "scene", None)]
    if not replay and not args.ceiling:
        raise ValueError(
            "--ceiling MAP is required to track from a device: a map calibrated for its ceiling "
            "(`hiball calibrate`; with --device sim --scene SIM_OUT, one calibrated from that "
            "world's campaign, e.g. `make live`)"
        )
    out_target = rec_target = None
    if session_out is not None:
        out_target = prepare_output(session_out, "track", overwrite=args.overwrite, inputs=inputs)
    if record_dir is not None:
        rec_target = prepare_output(
            record_dir,
            "record",
            overwrite=getattr(args, "overwrite", False) and session_out is None,
            inputs=inputs,
        )
    rig = controller = None
    map_data = None
    head_src = args.head
    map_k = None  # non-point LED coefficients of the map (docs/led_model.md)
    if args.ceiling:
        from hiball_graph.inputs import read_map_coefficients

        map_data = read_ceiling_csv(args.ceiling)
        map_k = read_map_coefficients(args.ceiling, map_data[0])
    if replay:
        from hiball_graph.tracking.sources import ReplaySource

        meas, _truth = resolve_dataset(replay, None)
        ds = load_dataset(meas, expected_kind="trajectory")
        if args.head:
            model = load_head(args.head)
        elif ds.has_file("head"):
            model = head_from_dict(json.loads(ds.read_file("head")), str(ds.file_path("head")))
            head_src = str(ds.file_path("head"))
        else:
            raise ValueError(f"{meas}: no head.json; give --head")
        if map_data is None:  # the map the recording was tracked on (given to `hiball record`)
            map_data = _map_from_dataset(ds)
            if map_data is None:
                raise ValueError(f"{meas}: no ceiling.csv attachment; give --ceiling")
        if args.rows is not None or args.strips is not None or getattr(args, "scene", None):
            raise ValueError("--replay takes the layout from the recording: leave out "
                             "--rows/--strips/--scene")  # fmt: skip
        if "layout" not in ds.metadata:
            raise ValueError(f"{ds.path}: manifest.json, field 'metadata.layout': missing")
        layout = CeilingLayout.from_dict(ds.metadata["layout"])
        source = ReplaySource(ds, realtime=args.realtime)
        origin = f"replay of {meas}" + (" (realtime)" if args.realtime else "")
    else:
        from hiball_graph.commands.device_options import (
            connect,
            device_layout,
            device_spec,
            sim_faults,
        )
        from hiball_graph.tracking.sources import DeviceSource, DeviceSourceOptions

        spec = device_spec(args)
        layout, scene = device_layout(args, spec)
        if spec.kind == "sim":
            from hiball_graph.simulate.rig import motion_rig

            rig = motion_rig(
                spec.seed,
                layout,
                hold_s=args.sim_hold,
                realtime=args.sim_clock == "realtime",
                faults=sim_faults(args),
                scene=scene,
            )
            model = load_head(args.head) if args.head else rig.user_head
            if not args.head:
                head_src = "the simulated rig's head model" + (
                    f" (the scene's, {scene.source})" if scene is not None else ""
                )
        else:
            if not args.head:
                raise ValueError("--head is required with a real controller")
            model = load_head(args.head)
        controller = connect(args, spec, rig)
        origin = f"{controller.transport.description} ({spec})" + (
            f" in the scene of {scene.source}" if scene is not None else ""
        )
    ids, xyz, sig = map_data
    leds = LedMap.from_ids(ids, xyz, sig, map_k)
    if len(leds.positions) != layout.n_leds:
        hint = (
            "; --scene SIM_OUT runs the simulated rig in the world the map was calibrated in"
            if rig is not None and rig.scene is None
            else ""
        )
        raise ValueError(
            f"{args.ceiling or 'the map'}: {len(leds.positions)} LEDs but the layout has "
            f"{layout.n_leds} (--rows/--strips){hint}"
        )
    opts = {"q_v": args.q_v, "q_omega": args.q_omega}
    if args.method == "isam2":
        opts.update(sightings_per_state=args.sightings_per_state, lag_s=args.lag)
        opts.update(motion_model=getattr(args, "motion_model", "cv"))
    tracker = make_tracker(args.method, model, leds, **opts)
    if controller is not None:
        virtual = rig is not None and args.sim_clock == "virtual"
        # the latency guard measures wall-clock waits: off on a virtual device clock
        opts_src = DeviceSourceOptions(max_unread_s=None) if virtual else DeviceSourceOptions()
        source = DeviceSource(controller, model, leds, layout, opts_src)
    pose_sinks = []
    if args.osc and args.osc != "off":
        host, port = parse_endpoint(args.osc)
        pose_sinks.append(OscPoseStream(host, port))
    out = out_target.path if out_target is not None else None
    if out is not None:
        start_working(out_target, ["poses.csv"], inputs)
        pose_sinks.append(PoseCsv(out / "poses.csv"))
    live = live_viewer(args)  # --spawn / --connect [URL] (a URL nobody listens at: refused)
    if live is not None or args.view_file:
        from hiball_graph.viz.live import LivePoseView

        pose_sinks.append(LivePoseView(leds.positions, live, args.view_file))
    if not getattr(args, "quiet", False):
        from hiball_graph.tracking.publish import StatusLine

        pose_sinks.append(StatusLine(sys.stderr))
    meter = None
    if rig is not None:  # a report against the rig's truth, after the fact: never fed back
        from hiball_graph.simulate.rig import TruthErrorMeter
        from hiball_graph.tracking.live import FLAG_PREDICTED

        meter = TruthErrorMeter(rig, split_flag=FLAG_PREDICTED)
        pose_sinks.append(meter)
    sighting_sinks = []
    dataset_id = None
    if record_dir is not None:
        from hiball_graph.tracking.recording import JOURNAL_NAME, Recorder, make_header

        dataset_id = new_run_id(f"record-sim{rig.seed}" if rig is not None else "record")
        header = make_header(
            dataset_id,
            f"hiball record (hiball-graph {__version__})",
            json.dumps(head_to_dict(model), indent=1) + "\n",
            layout,
            _ceiling_text(ids, xyz, sig),
            {"spec": str(args.device), **controller.info.to_dict()},
            {"method": args.method, "options": opts},
        )
        start_working(rec_target, [JOURNAL_NAME], inputs)
        sighting_sinks.append(Recorder.create(record_dir, header))
    names = ", ".join(type(x).__name__ for x in pose_sinks) or "nowhere"
    say(f"tracking live from {origin} with {args.method}; poses to {names}; Ctrl-C to stop")
    try:
        summary = run_live(
            tracker,
            source,
            pose_sinks,
            sighting_sinks,
            args.duration,
            predict=getattr(args, "predict", False),
        )
    finally:
        for s in pose_sinks + sighting_sinks:
            s.close()
        if controller is not None:
            controller.close()
    result = summary.to_dict()
    result.update(
        source=origin,
        method=args.method,
        head=head_src,
        ceiling=str(args.ceiling) if args.ceiling else "the recording's",
        scene=rig.scene.source if rig is not None and rig.scene is not None else None,
        tracker=dict(tracker.summary().__dict__),
        osc={"sent": pose_sinks[0].sent, "errors": pose_sinks[0].errors}
        if pose_sinks and isinstance(pose_sinks[0], OscPoseStream)
        else None,
    )
    if meter is not None:
        result["errors_vs_rig_truth"] = meter.summary()
    if controller is not None:
        result["controller"] = dict(controller.counters)
        result["device_source"] = dict(source.counters)
    if record_dir is not None:
        from hiball_graph.tracking.recording import finalize_recording

        with writing(OutputTarget(rec_target.path, "record", overwrite=True), inputs) as tmp:
            rec = finalize_recording(record_dir / JOURNAL_NAME, tmp / "measurements")
            if rig is not None:
                span = (summary.t_first - 0.01, summary.t_last + 0.01)
                rig.write_truth(tmp / "truth", dataset_id, t_span=span)
        result["recording"] = {"path": str(record_dir / "measurements"), **rec}
    if out is not None:
        atomic_write_text(out / "summary.json", json.dumps(json_safe(result), indent=2) + "\n")
        finish_working(out_target, inputs)
    lat = summary.latency
    print(
        f"live {args.method}: {summary.sightings} sightings, {summary.poses} poses over "
        f"{summary.device_span_s:.1f} s of device time in {summary.tracking_wall_s:.1f} s "
        f"(real-time x{summary.real_time_factor:.2f}; {summary.wall_s:.1f} s with the start); "
        f"frame-to-pose latency p50 "
        f"{lat['p50_ms']:.3f} / p99 {lat['p99_ms']:.3f} ms; {summary.gaps} gaps "
        f"{summary.gaps_by_cause}; memory {result['memory_mb']['start']:.0f} -> "
        f"{result['memory_mb']['end']:.0f} MB"
    )
    if summary.predicted:
        lp = summary.latency_predicted
        print(
            f"predicted poses (--predict, flag 4): {summary.predicted}; frame-to-pose latency "
            f"p50 {lp['p50_ms']:.3f} / p99 {lp['p99_ms']:.3f} ms"
        )
    err = result.get("errors_vs_rig_truth") or {}
    fl = err.get("flagged") or {}
    if fl.get("poses"):
        print(
            f"predicted poses vs the rig's truth: position RMS {fl['rms_pos_mm']:.3f} mm, "
            f"orientation RMS {fl['rms_rot_deg']:.4f} deg"
        )
    if err.get("poses"):
        print(
            f"vs the simulated rig's truth (a report; the tracker never sees it): position RMS "
            f"{err['rms_pos_mm']:.3f} mm (max {err['max_pos_mm']:.3f}), orientation RMS "
            f"{err['rms_rot_deg']:.4f} deg over {err['poses']} poses"
        )
    if record_dir is not None:
        print(
            f"recorded {result['recording']['sightings']} sightings to {record_dir}/measurements"
            + (f" (truth in {record_dir}/truth)" if rig is not None else "")
        )
    return 0
