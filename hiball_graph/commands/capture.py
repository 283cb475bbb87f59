"""``hiball capture --device DEVICE -o DIR [--plan FILE | --positions N] [--resume]``.

Static acquisition of a bar campaign through a controller (thesis §4.2.3;
``hiball_graph.device.capture``): at every station the operator mounts the head, the LEDs in view
are found and each is read ``--readings`` times. Results go to the journal DIR/capture.journal
as they come (crash-safe: after a crash or an unplug, rerun with ``--resume``); when every
station is done the journal becomes the dataset DIR/measurements (kind campaign, with gaps.csv
listing every fault) and is removed. With ``--device sim[:SEED]`` the simulated operator mounts
the head, and DIR/truth is written beside the measurements for reports; ``--scene SIM_OUT`` puts
the simulated rig under the true ceiling and head of an earlier simulation.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

HELP = "capture a bar campaign through a controller (static acquisition, crash-safe, resumable)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from hiball_graph.commands.common import add_output_arguments, add_rig_head_argument
    from hiball_graph.commands.device_options import add_device_arguments

    add_device_arguments(parser)
    add_output_arguments(
        parser, "measurements/ (+ truth/ with a simulated rig); capture.journal while capturing"
    )
    plan = parser.add_mutually_exclusive_group()
    plan.add_argument(
        "--plan",
        metavar="FILE",
        help="bar positions from `hiball plan` (default: the thesis's positions, --positions)",
    )
    plan.add_argument(
        "--positions",
        type=int,
        default=22,
        help="the thesis's bar positions: 14 (cross), 22 (cross + diagonals) or 27",
    )
    parser.add_argument("--depth", type=float, default=1.35, help="head below the ceiling, m")
    parser.add_argument(
        "--rows", type=int, help="LED rows of the ceiling (default: 35, with --scene the scene's)"
    )
    parser.add_argument(
        "--strips",
        type=int,
        help="strips of 8 LEDs per row (default: 10, with --scene the scene's)",
    )
    parser.add_argument("--readings", type=int, default=100, help="readings per sighting")
    parser.add_argument("--bar-spacing", type=float, default=0.25, help="station spacing, m")
    add_rig_head_argument(parser)
    parser.add_argument(
        "--exposure",
        choices=("auto", "fixed"),
        default="auto",
        help="LED current and integration time: automatic, or always nominal",
    )
    parser.add_argument(
        "--resume", action="store_true", help="continue the unfinished capture in DIR"
    )


def _placements(args, layout):
    import numpy as np

    if args.plan:
        from hiball_graph.planning import read_plan_csv

        return np.asarray(read_plan_csv(args.plan), dtype=float)
    from hiball_graph.simulate.bar import thesis_positions

    if args.positions not in (14, 22, 27):
        raise ValueError(f"--positions: the thesis's sets have 14, 22 or 27, not {args.positions}")
    return np.array(
        [
            (p.x, p.y, p.yaw_rad, p.z)
            for p in thesis_positions(layout.extent_m(), -args.depth, args.positions)
        ]
    )


def run(args: argparse.Namespace) -> int:
    from hiball_graph import __version__
    from hiball_graph.commands.device_options import (
        connect,
        device_layout,
        device_spec,
        sim_faults,
    )
    from hiball_graph.device.capture import (
        JOURNAL_NAME,
        CaptureError,
        CaptureOptions,
        PromptOperator,
        StaticCapture,
        check_resumable,
        finalize_capture,
        journal_state,
        make_header,
        plan_stations,
    )
    from hiball_graph.device.controller import DeviceLost
    from hiball_graph.device.exposure import ExposureOptions
    from hiball_graph.device.journal import Journal
    from hiball_graph.head import load_head
    from hiball_graph.output import (
        OutputTarget,
        new_run_id,
        prepare_output,
        start_working,
        working_state,
        writing,
    )

    spec = device_spec(args)
    out = Path(args.out)
    journal_path = out / JOURNAL_NAME
    inputs = [args.plan, args.head, getattr(args, "scene", None)]
    state = working_state(out, "capture")
    if args.resume:
        if state != "working" or not journal_path.exists():
            raise ValueError(f"{out}: no unfinished capture to resume (no {JOURNAL_NAME})")
        target = OutputTarget(out, "capture", overwrite=True)
    elif state == "working" and journal_path.exists():
        raise ValueError(f"{journal_path}: an unfinished capture is there; pass --resume")
    else:
        target = prepare_output(out, "capture", overwrite=args.overwrite, inputs=inputs)
    layout, scene = device_layout(args, spec)
    placements = _placements(args, layout)
    stations = plan_stations(placements, args.bar_spacing)
    options = CaptureOptions(
        n_readings=args.readings,
        exposure=ExposureOptions(mode=args.exposure, max_integration_s=800e-6),
        bar_spacing_m=args.bar_spacing,
    )

    def say(msg: str) -> None:
        if not getattr(args, "quiet", False):
            print(f"capture: {msg}", file=sys.stderr, flush=True)

    rig = None
    if spec.kind == "sim":
        from hiball_graph.simulate.bar import BarPlacement
        from hiball_graph.simulate.rig import static_rig

        say(
            f"building the simulated rig (seed {spec.seed}"
            + (f", in the scene of {scene.source})" if scene is not None else ")")
        )
        rig = static_rig(
            spec.seed,
            tuple(BarPlacement(*map(float, p)) for p in placements),
            layout,
            n_readings=args.readings,
            bar_spacing_m=args.bar_spacing,
            user_head_path=args.head,
            faults=sim_faults(args),
            scene=scene,
        )
        head = rig.user_head
        operator = rig.operator()
        dataset_id = new_run_id(f"capture-sim{spec.seed}")
    else:
        if not args.head:
            raise ValueError("--head HEAD_JSON is required with a real controller")
        head = load_head(args.head)
        operator = PromptOperator()
        dataset_id = new_run_id(f"capture-{time.strftime('%Y%m%dT%H%M%S', time.gmtime())}")
    controller = connect(args, spec, rig)
    info = controller.info
    device = {"spec": str(spec), "transport": controller.transport.description, **info.to_dict()}
    created_by = f"hiball capture (hiball-graph {__version__})"
    header = make_header(dataset_id, created_by, head, layout, stations, options, device)
    if args.resume:
        journal = Journal.open(journal_path)
        old, done, attempts = journal_state(journal.records)
        check_resumable(old, header, journal_path)
        dataset_id = old["dataset_id"]
        if journal.torn_tail:
            print(  # a warning: shown with -q too
                "capture: the journal's last record was cut by the interruption; it was dropped",
                file=sys.stderr,
            )
        say(f"resuming: {len(done)} of {len(stations)} stations already done")
    else:
        start_working(target, [JOURNAL_NAME], inputs)
        journal = Journal.create(journal_path, header)
        done, attempts = set(), {}
    capture = StaticCapture(
        controller, operator, head, layout, stations, journal, options, progress=say
    )
    start = time.perf_counter()
    try:
        counts = capture.run(done, attempts)
    except (CaptureError, DeviceLost) as exc:
        journal.close()
        controller.close()
        print(
            f"hiball capture: {exc}; everything measured so far is in {journal_path}: "
            "fix the cause and rerun with --resume",
            file=sys.stderr,
        )
        return 1
    except KeyboardInterrupt:
        journal.close()
        controller.close()
        print(
            f"hiball capture: interrupted; rerun with --resume to continue ({journal_path})",
            file=sys.stderr,
        )
        return 130
    journal.close()
    controller.close()
    # the complete output replaces the working directory (and its journal) whole
    with writing(OutputTarget(out, "capture", overwrite=True), inputs) as tmp:
        summary = finalize_capture(journal_path, tmp / "measurements")
        if rig is not None:
            import numpy as np

            rig.write_truth(tmp / "truth", dataset_id, np.array([s.pose_id for s in stations]))
    wall = time.perf_counter() - start
    print(
        f"capture: {summary['poses']} poses, {summary['sightings']} sightings, "
        f"{summary['gaps']} gap records ({summary['rejected_sightings']} sightings rejected), "
        f"{counts['retries']} readings retried, {controller.counters['frames']} frames in "
        f"{wall:.1f} s; wrote {out}/measurements" + (f" and {out}/truth" if rig else "")
    )
    return 0
