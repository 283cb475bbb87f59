"""``hiball simulate {campaign,validation,trajectory,goniometer} ... -o OUT``.

Writes ``OUT/measurements`` (what a real system records) and ``OUT/truth`` (kept apart; only
reports read it). Every random stream is seeded from ``--seed``.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import time

import numpy as np

HELP = "simulate a dataset (bar campaign, validation set, tracking stream, goniometer campaign)"

_EXTERNAL = {
    "trajectory": ("hiball_graph.simulate.trajectory", "tracking stream at 2,000 sightings/s"),
    "goniometer": ("hiball_graph.simulate.goniometer", "goniometer campaign for the intrinsics"),
}


def _add_layout_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("ceiling layout (SPEC §4)")
    g.add_argument("--rows", type=int, default=35, help="LED rows (default 35)")
    g.add_argument("--strips", type=int, default=10, help="strips of 8 LEDs per row (default 10)")


def _add_static_arguments(p: argparse.ArgumentParser, kind: str) -> None:
    p.add_argument(
        "-o", "--out", required=True, help="output directory (gets measurements/ and truth/)"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of every random stream (default 0)")
    p.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    p.add_argument(
        "--readings", type=int, default=100, help="DLD readings averaged per sighting (100)"
    )
    p.add_argument(
        "--head",
        choices=("nominal", "perturbed"),
        default="nominal",
        help="true head: the nominal design, or one with machining errors and distortion",
    )
    p.add_argument(
        "--head-model",
        metavar="HEAD_JSON",
        help="head model the user has (written with the measurements and used for the vendor "
        "pose guesses), e.g. from `hiball intrinsics`; default: the true head's pinhole model",
    )
    p.add_argument(
        "--true-head",
        metavar="GONIO_TRUTH_DIR",
        help="true head = that of a goniometer simulation (its OUT or OUT/truth: head_truth.json "
        "and the true distortion); replaces --head. Pair with --head-model HEAD_JSON from "
        "`hiball intrinsics` on that simulation to study the estimated head",
    )
    p.add_argument(
        "--perfect-bar",
        action="store_true",
        help="switch off the bar imperfections of thesis tables 5.3-5.4 (on by default)",
    )
    p.add_argument("--bar-spacing", type=float, default=0.25, help="station spacing, m (0.25)")
    if kind == "campaign":
        p.add_argument(
            "--positions",
            type=int,
            default=22,
            help="number of bar positions: with --design thesis 14 (cross), 22 (cross + "
            "diagonals, default) or 27; with --design planned any number (>= 14: from the cross)",
        )
        p.add_argument(
            "--design",
            choices=("thesis", "planned"),
            default="thesis",
            help="bar positions: the thesis's sets (default) or chosen by the campaign planner "
            "on the nominal map (`hiball plan`)",
        )
        p.add_argument(
            "--plan",
            metavar="PLAN_CSV",
            help="bar positions from a plan file written by `hiball plan` (overrides "
            "--positions and --design; the file's z is used as is)",
        )
        p.add_argument("--depth", type=float, default=1.35, help="head below the ceiling, m (1.35)")
    else:
        p.add_argument(
            "--set",
            choices=("random", "bar"),
            default="random",
            help="1000 random poses (default) or 15 bar positions near the edges",
        )
        p.add_argument("--poses", type=int, default=1000, help="number of random poses (1000)")
        p.add_argument("--depth", type=float, default=1.5, help="head below the ceiling, m (1.5)")
    _add_layout_arguments(p)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="kind", metavar="KIND", required=True)
    for kind, text in (
        ("campaign", "static bar campaign: 4 stations x 4 orientations per bar position"),
        ("validation", "validation set: random poses or bar positions near the edges"),
    ):
        p = sub.add_parser(kind, help=text, description=text)
        _add_static_arguments(p, kind)
    for kind, (module_name, text) in _EXTERNAL.items():
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name != module_name:
                raise
            continue
        p = sub.add_parser(kind, help=text, description=text)
        module.add_arguments(p)


def _run_static(args: argparse.Namespace) -> int:
    from hiball_graph.ceiling import CeilingLayout
    from hiball_graph.simulate.static import (
        StaticOptions,
        expected_leds_per_pose,
        simulate_static,
        write_static_datasets,
    )

    layout = CeilingLayout(n_rows=args.rows, strips_per_row=args.strips)
    common = {
        "layout": layout,
        "kind": args.kind,
        "n_readings": args.readings,
        "head": args.head,
        "bar_imperfect": not args.perfect_bar,
        "bar_spacing_m": args.bar_spacing,
        "seed": args.seed,
        "user_head_path": args.head_model,
        "true_head_path": args.true_head,
    }
    if args.kind == "campaign":
        placements = ()
        if args.plan:
            from hiball_graph.planning import read_plan_csv
            from hiball_graph.simulate.bar import BarPlacement

            placements = tuple(BarPlacement(*map(float, r)) for r in read_plan_csv(args.plan))
        elif args.design == "thesis" and args.positions not in (14, 22, 27):
            raise ValueError(f"--design thesis has 14, 22 or 27 positions, not {args.positions}")
        options = StaticOptions(
            n_bar_positions=args.positions,
            design=args.design,
            placements=placements,
            head_depth_m=args.depth,
            **common,
        )
    else:
        options = StaticOptions(
            validation=args.set, n_random_poses=args.poses, validation_depth_m=args.depth, **common
        )
    start = time.perf_counter()

    def progress(step: str) -> None:
        print(f"[{time.perf_counter() - start:6.1f} s] {step}", file=sys.stderr, flush=True)

    sim = simulate_static(options, progress)
    dataset_id = f"sim-{args.kind}-seed{args.seed}"
    progress(f"writing {args.out}")
    write_static_datasets(sim, args.out, dataset_id, overwrite=args.overwrite)
    per_pose = expected_leds_per_pose(sim)
    print(
        f"{args.kind}: {len(sim.true_t)} poses, {len(sim.uv)} sightings "
        f"({sim.dropped_sightings} rejected by the LEPD), LEDs per pose "
        f"min/median/max {per_pose.min()}/{int(np.median(per_pose))}/{per_pose.max()}; "
        f"written to {args.out}/measurements and {args.out}/truth "
        f"in {time.perf_counter() - start:.1f} s"
    )
    return 0


def run(args: argparse.Namespace) -> int:
    if args.kind in ("campaign", "validation"):
        return _run_static(args)
    module = importlib.import_module(_EXTERNAL[args.kind][0])
    return int(module.run(args) or 0)
