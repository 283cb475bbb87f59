"""``hiball record --device DEVICE -o OUT [--duration S]``: record a live stream.

Tracks live (the tracker chooses the LEDs to read, as in ``hiball track --device``) and records
every sighting with its raw DLD phases into a trajectory dataset, OUT/measurements (journal
OUT/record.journal while recording; crash-safe). With ``--device sim[:SEED]`` OUT/truth holds
the simulated truth. ``--finalize`` turns the journal of an interrupted recording into the
dataset. Poses still go to the OSC stream (``--osc``) and the viewer (``--spawn``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "record a live stream (raw DLD included) into a trajectory dataset"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from hiball_graph.commands.track_live import add_live_arguments

    parser.add_argument(
        "-o",
        "--record-out",
        dest="record",
        required=True,
        type=Path,
        help="output directory (gets measurements/, and truth/ for sim)",
    )
    parser.add_argument("--ceiling", help="ceiling map CSV (default for sim: the rig's map)")
    parser.add_argument("--head", help="head model JSON (default for sim: the rig's head)")
    parser.add_argument(
        "--method",
        choices=("isam2", "scaat"),
        default="scaat",
        help="tracker that chooses the LEDs (default scaat: the lightest)",
    )
    parser.add_argument("--q-v", type=float, default=0.03)
    parser.add_argument("--q-omega", type=float, default=0.05)
    parser.add_argument("--sightings-per-state", type=int, default=4)
    parser.add_argument("--lag", type=float, default=0.05)
    parser.add_argument(
        "--finalize", action="store_true", help="only turn OUT/record.journal into the dataset"
    )
    add_live_arguments(parser, record=True)


def run(args: argparse.Namespace) -> int:
    from hiball_graph.commands.track_live import run_session
    from hiball_graph.tracking.recording import JOURNAL_NAME, finalize_recording

    out: Path = args.record
    if args.finalize:
        summary = finalize_recording(out / JOURNAL_NAME, out / "measurements")
        (out / JOURNAL_NAME).unlink()
        print(
            f"record: {summary['sightings']} sightings, {summary['gaps']} gaps -> "
            f"{out}/measurements"
        )
        return 0
    if not args.device:
        raise ValueError("--device DEVICE is required")
    if getattr(args, "replay", None):
        raise ValueError("hiball record takes --device, not --replay")
    if (out / JOURNAL_NAME).exists():
        raise FileExistsError(f"{out}/{JOURNAL_NAME}: an unfinished recording; --finalize it")
    args.out = None
    return run_session(args, out)
