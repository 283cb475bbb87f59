"""``hiball record --device DEVICE -o DIR [--duration S]``: record a live stream.

Tracks live (the tracker chooses the LEDs to read, as in ``hiball track --device``) and records
every sighting with its raw DLD phases into a trajectory dataset, DIR/measurements (journal
DIR/record.journal while recording: crash-safe), with the map it tracked on (``--ceiling``, the
user's). With a simulated rig DIR/truth holds its truth, and there, labelled as such, the
truth-reference map for benchmarks (reference_ceiling.csv).
``--finalize`` turns the journal of an interrupted recording into the dataset. Poses still go to
the OSC stream (``--osc``) and the viewer (``--spawn``). Docs: docs/live_tracking.md.
"""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "record a live stream (raw DLD included) into a trajectory dataset"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from hiball_graph.commands.common import (
        add_live_arguments,
        add_motion_arguments,
        add_output_arguments,
        add_rig_head_argument,
    )
    from hiball_graph.commands.track_live import add_device_live_arguments

    add_output_arguments(
        parser, "measurements/ (+ truth/ with a simulated rig); record.journal while recording"
    )
    parser.add_argument(
        "--ceiling",
        metavar="FILE",
        help="ceiling map CSV to track on, e.g. from `hiball calibrate`, stored with the recording "
        "as the map used (no default: required, except with --finalize)",
    )
    add_rig_head_argument(parser)
    parser.add_argument(
        "--method",
        choices=("isam2", "scaat"),
        default="scaat",
        help="tracker that chooses the LEDs (SCAAT: the lightest)",
    )
    add_motion_arguments(parser)
    parser.add_argument(
        "--finalize",
        action="store_true",
        help="only turn DIR/record.journal (an interrupted recording) into the dataset",
    )
    add_live_arguments(parser)
    add_device_live_arguments(parser, record=True)


def run(args: argparse.Namespace) -> int:
    from hiball_graph.commands.track_live import run_session
    from hiball_graph.output import OutputTarget, working_state, writing
    from hiball_graph.tracking.recording import JOURNAL_NAME, finalize_recording

    out = Path(args.out)
    if args.finalize:
        if working_state(out, "record") != "working" or not (out / JOURNAL_NAME).exists():
            raise ValueError(f"{out}: no interrupted recording to finalize (no {JOURNAL_NAME})")
        with writing(OutputTarget(out, "record", overwrite=True)) as tmp:
            summary = finalize_recording(out / JOURNAL_NAME, tmp / "measurements")
        print(
            f"record: {summary['sightings']} sightings, {summary['gaps']} gaps -> {out}/measurements"
        )
        return 0
    if not args.device:
        raise ValueError("--device DEVICE is required")
    if not args.ceiling:
        raise ValueError("--ceiling MAP is required: the map to track on (`hiball calibrate`)")
    if working_state(out, "record") == "working":
        raise ValueError(f"{out}: holds an interrupted recording; --finalize it first")
    return run_session(args, record_dir=out, session_out=None)
