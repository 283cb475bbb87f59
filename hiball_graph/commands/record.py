"""``hiball record --device DEVICE -o DIR [--duration S]``: record a live stream.

Tracks live (the tracker chooses the LEDs to read, as in ``hiball track --device``) and records
every sighting with its raw DLD phases into a trajectory dataset, DIR/measurements (journal
DIR/record.journal while recording: crash-safe). With a simulated rig DIR/truth holds its truth.
``--finalize`` turns the journal of an interrupted recording into the dataset. Poses still go to
the OSC stream (``--osc``) and the viewer (``--spawn``). Docs: docs/live_tracking.md.
"""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "record a live stream (raw DLD included) into a trajectory dataset"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from hiball_graph.commands.common import add_live_arguments, add_output_arguments
    from hiball_graph.commands.track_live import add_device_live_arguments

    add_output_arguments(
        parser, "measurements/ (+ truth/ with a simulated rig); record.journal while recording"
    )
    parser.add_argument(
        "--ceiling",
        metavar="FILE",
        help="ceiling map CSV (required with a real controller; default with a simulated rig: "
        "the rig's calibrated map)",
    )
    parser.add_argument(
        "--head",
        metavar="FILE",
        help="head model JSON (required with a real controller; default with a simulated rig: "
        "the rig's head)",
    )
    parser.add_argument(
        "--method",
        choices=("isam2", "scaat"),
        default="scaat",
        help="tracker that chooses the LEDs (SCAAT: the lightest)",
    )
    parser.add_argument("--q-v", type=float, default=0.03, help="white acceleration, (m/s)^2/s")
    parser.add_argument(
        "--q-omega", type=float, default=0.05, help="white angular acceleration, (rad/s)^2/s"
    )
    parser.add_argument(
        "--sightings-per-state", type=int, default=4, help="iSAM2: sightings per pose state"
    )
    parser.add_argument("--lag", type=float, default=0.05, help="iSAM2 smoother lag, s")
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
    if working_state(out, "record") == "working":
        raise ValueError(f"{out}: holds an interrupted recording; --finalize it first")
    return run_session(args, record_dir=out, session_out=None)
