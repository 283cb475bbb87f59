"""``hiball simulate {campaign,validation,trajectory,goniometer} -o DIR``.

Writes ``DIR/measurements`` (what a real system records) and ``DIR/truth`` (kept apart; only
reports read it), both or neither: they are written into a temporary sibling and moved into place
together (``hiball_graph.output``); the measurements' dataset id carries a random run nonce that
the truth names, so ``hiball check`` can tell runs apart. Every random stream is seeded from
``--seed``. The true head is chosen with ``--head-truth``; ``--head FILE`` is, as everywhere, a
head-model file (here the model the user has, written with the measurements). ``--scene OUT``
(campaign, validation, trajectory) simulates under the true ceiling and true head of an earlier
simulation, read from its truth (``hiball_graph.simulate.scene``), with its layout and head model.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from hiball_graph.commands.common import (
    HelpFormatter,
    add_output_arguments,
    common_options,
    progress_printer,
    show_bars,
)

HELP = "simulate a dataset (bar campaign, validation set, tracking stream, goniometer campaign)"
NESTED = True

_KINDS = {
    "campaign": "static bar campaign: 4 stations x 4 orientations per bar position",
    "validation": "validation set: random poses or bar positions near the edges",
    "trajectory": "tracking stream at 2,000 sightings/s",
    "goniometer": "goniometer campaign for the intrinsics",
}


def _add_common(p: argparse.ArgumentParser, seed: int) -> None:
    add_output_arguments(p, "DIR/measurements and DIR/truth")
    p.add_argument("--seed", type=int, default=seed, help="seed of every random stream")


DEFAULT_ROWS = 35
DEFAULT_STRIPS = 10


def _add_layout_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("ceiling layout")
    g.add_argument(
        "--rows", type=int, help=f"LED rows (default: {DEFAULT_ROWS}, with --scene the scene's)"
    )
    g.add_argument(
        "--strips",
        type=int,
        help=f"strips of 8 LEDs per row (default: {DEFAULT_STRIPS}, with --scene the scene's)",
    )
    g.add_argument(
        "--scene",
        metavar="SIM_OUT",
        help="simulate under the true ceiling and true head of an earlier `hiball simulate` "
        "output (read from SIM_OUT/truth; its layout and head model too), e.g. a campaign's, so "
        "that its calibrated map fits this dataset (default: a ceiling and head of this seed)",
    )


def _layout_and_scene(args: argparse.Namespace):
    """(layout, scene or None): the scene's layout, refused if --rows/--strips differ."""
    from hiball_graph.commands.common import layout_and_scene

    layout, scene = layout_and_scene(args, DEFAULT_ROWS, DEFAULT_STRIPS)
    if scene is None:
        return layout, None
    if getattr(args, "head_truth_from", None) or getattr(args, "head_truth", None) is not None:
        raise ValueError("--scene fixes the true head: leave out --head-truth / --head-truth-from")
    return layout, scene


def _add_emission_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("LEDs that are not points (docs/led_model.md; off by default)")
    g.add_argument(
        "--led-k",
        type=float,
        default=0.0,
        metavar="M",
        help="each LED is seen at p + k (in-plane part of the unit direction to the lens): the "
        "shared coefficient k, m (e.g. 0.0012)",
    )
    g.add_argument(
        "--led-k-spread",
        type=float,
        default=0.0,
        metavar="M",
        help="per-LED spread of k, m (1-sigma)",
    )
    g.add_argument(
        "--led-normal",
        type=float,
        default=0.0,
        metavar="M",
        help="offset along the LED's axis, times (1 - cos of the angle off the axis), m",
    )


def _emission(args: argparse.Namespace):
    from hiball_graph.simulate.led_emission import LedEmission

    return LedEmission(args.led_k, args.led_k_spread, args.led_normal)


def _add_static_arguments(p: argparse.ArgumentParser, kind: str) -> None:
    _add_common(p, 0)
    p.add_argument("--readings", type=int, default=100, help="DLD readings averaged per sighting")
    p.add_argument(
        "--head-truth",
        choices=("nominal", "perturbed"),
        help="true head: the nominal design, or one with machining errors and distortion "
        "(default: nominal, with --scene the scene's)",
    )
    p.add_argument(
        "--head-truth-from",
        metavar="GONIO_DIR",
        help="true head = that of a goniometer simulation (its DIR or DIR/truth: head_truth.json "
        "and the true distortion), instead of --head-truth; pair with --head FILE from "
        "`hiball intrinsics` on that simulation to study the estimated head (default: unused)",
    )
    p.add_argument(
        "--head",
        metavar="FILE",
        help="head model the user has (written with the measurements and used for the vendor "
        "pose guesses), e.g. DIR/head.json of `hiball intrinsics` (default: the true head's "
        "pinhole model)",
    )
    p.add_argument(
        "--perfect-bar",
        action="store_true",
        help="switch off the bar imperfections of thesis tables 5.3-5.4 (on by default)",
    )
    p.add_argument("--bar-spacing", type=float, default=0.25, help="bar station spacing, m")
    p.add_argument(
        "--head-change",
        type=float,
        nargs=2,
        metavar=("LENS_M", "ROT_RAD"),
        help="the true head changed after its goniometer calibration: every lens centre moved "
        "by LENS_M and every sensor turned by ROT_RAD (RMS, random directions, rigid part "
        "removed; docs/head_refinement.md) (default: unchanged)",
    )
    p.add_argument(
        "--head-change-seed",
        type=int,
        default=0,
        help="seed of the change's directions (the same for a campaign and its validation set)",
    )
    _add_emission_arguments(p)
    if kind == "campaign":
        p.add_argument(
            "--positions",
            type=int,
            default=22,
            help="number of bar positions: with --design thesis 14 (cross), 22 (cross + "
            "diagonals) or 27; with --design planned any number (>= 14: from the cross)",
        )
        p.add_argument(
            "--design",
            choices=("thesis", "planned"),
            default="thesis",
            help="bar positions: the thesis's sets, or chosen by the campaign planner on the "
            "nominal map (`hiball plan`)",
        )
        p.add_argument(
            "--plan",
            metavar="PLAN_CSV",
            help="bar positions from DIR/plan.csv of `hiball plan` (overrides --positions and "
            "--design; the file's z is used as is) (default: unused)",
        )
        p.add_argument("--depth", type=float, default=1.35, help="head below the ceiling, m")
    else:
        p.add_argument(
            "--set",
            choices=("random", "bar"),
            default="random",
            help="random poses, or 15 bar positions near the edges",
        )
        p.add_argument("--poses", type=int, default=1000, help="number of random poses")
        p.add_argument("--depth", type=float, default=1.5, help="head below the ceiling, m")
    _add_layout_arguments(p)


def _add_trajectory_arguments(p: argparse.ArgumentParser) -> None:
    _add_common(p, 1)
    p.add_argument("--duration", type=float, default=60.0, help="stream duration, s")
    p.add_argument("--rate", type=float, default=2000.0, help="sightings per second")
    p.add_argument(
        "--depth", type=float, default=1.5, help="mean depth of the head below the ceiling, m"
    )
    p.add_argument(
        "--occlusion",
        type=float,
        nargs=2,
        metavar=("START", "DUR"),
        help="no sightings from START for DUR seconds (default: none)",
    )
    p.add_argument(
        "--raw-dld", action="store_true", help="simulate and store the raw DLD phases of readings"
    )
    p.add_argument("--stationary", action="store_true", help="the head does not move")
    p.add_argument(
        "--motion",
        choices=("handheld", "agile", "jerk"),
        default="handheld",
        help="motion profile: slow sinusoids, fast sinusoids reaching the limits, or "
        "piecewise-constant jerk",
    )
    p.add_argument("--max-speed", type=float, default=1.0, help="speed limit of the head, m/s")
    p.add_argument("--max-rate", type=float, default=180.0, help="body rate limit, deg/s")
    p.add_argument(
        "--reflections", type=float, default=0.0, help="share of sightings that are reflections"
    )
    p.add_argument(
        "--moved-leds", type=int, default=0, help="LEDs moved after the map was made (truth only)"
    )
    p.add_argument("--moved-mm", type=float, default=5.0, help="how far they moved, mm")
    _add_layout_arguments(p)
    _add_emission_arguments(p)


def _add_goniometer_arguments(p: argparse.ArgumentParser) -> None:
    _add_common(p, 0)
    p.add_argument("--step-deg", type=float, default=0.1, help="angle step of the motors, deg")
    p.add_argument(
        "--axis-offset-m", type=float, default=5e-4, help="distance between the motor axes, m"
    )
    p.add_argument(
        "--distances", type=float, nargs="+", default=[0.6, 1.0, 1.4], help="LED distances, m"
    )
    p.add_argument("--readings", type=int, default=100, help="readings averaged per sighting")
    p.add_argument(
        "--head-truth",
        choices=("nominal", "perturbed"),
        default="perturbed",
        help="true head: the nominal design, or one with machining errors and distortion",
    )
    p.add_argument("--full-lepd", action="store_true", help="simulate every DLD reading (slow)")
    p.add_argument(
        "--no-thin-azimuth",
        action="store_true",
        help="literal step x step grid (many more readings near the pole)",
    )
    _add_emission_arguments(p)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="kind", metavar="KIND", required=True)
    common = common_options()
    adders = {
        "campaign": lambda p: _add_static_arguments(p, "campaign"),
        "validation": lambda p: _add_static_arguments(p, "validation"),
        "trajectory": _add_trajectory_arguments,
        "goniometer": _add_goniometer_arguments,
    }
    for kind, text in _KINDS.items():
        p = sub.add_parser(
            kind, help=text, description=text, formatter_class=HelpFormatter, parents=[common]
        )
        adders[kind](p)


def _prepare(args: argparse.Namespace, inputs=()):
    """Check -o before any work (``hiball_graph.output``)."""
    from hiball_graph.output import prepare_output

    return prepare_output(args.out, "simulate", overwrite=args.overwrite, inputs=inputs)


def _head_change(args: argparse.Namespace):
    from hiball_graph.simulate.head_change import HeadChange

    if not args.head_change:
        return HeadChange()
    return HeadChange(args.head_change[0], args.head_change[1], args.head_change_seed)


def _in_scene(scene) -> str:
    return "" if scene is None else f"; in the scene of {scene.source} (its ceiling and head)"


def _run_static(args: argparse.Namespace) -> int:
    from hiball_graph.simulate.static import (
        StaticOptions,
        expected_leds_per_pose,
        simulate_static,
        write_static_datasets,
    )

    _prepare(args, (args.head, args.head_truth_from, getattr(args, "plan", None), args.scene))
    layout, scene = _layout_and_scene(args)
    common = {
        "layout": layout,
        "scene": scene,
        "kind": args.kind,
        "n_readings": args.readings,
        "head": args.head_truth or "nominal",
        "bar_imperfect": not args.perfect_bar,
        "bar_spacing_m": args.bar_spacing,
        "seed": args.seed,
        "user_head_path": args.head,
        "true_head_path": args.head_truth_from,
        "emission": _emission(args),
        "head_change": _head_change(args),
    }
    if args.head:
        from hiball_graph.inputs import read_head

        read_head(args.head)  # refuse a bad head file before any work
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
    say = progress_printer(args)
    start = time.perf_counter()
    sim = simulate_static(options, say)
    say(f"writing {args.out}")
    write_static_datasets(sim, args.out, f"sim-{args.kind}-seed{args.seed}", args.overwrite)
    per_pose = expected_leds_per_pose(sim)
    print(
        f"{args.kind}: {len(sim.true_t)} poses, {len(sim.uv)} sightings "
        f"({sim.dropped_sightings} rejected by the LEPD), LEDs per pose "
        f"min/median/max {per_pose.min()}/{int(np.median(per_pose))}/{per_pose.max()}; "
        f"written to {args.out}/measurements and {args.out}/truth "
        f"in {time.perf_counter() - start:.1f} s" + _in_scene(scene)
    )
    return 0


def _run_trajectory(args: argparse.Namespace) -> int:
    from hiball_graph.simulate.trajectory import (
        TrajectoryOptions,
        simulate_trajectory,
        write_trajectory_datasets,
    )

    _prepare(args, (args.scene,))
    layout, scene = _layout_and_scene(args)
    options = TrajectoryOptions(
        duration_s=args.duration,
        rate_hz=args.rate,
        seed=args.seed,
        depth_m=args.depth,
        occlusion=tuple(args.occlusion) if args.occlusion else None,
        raw_dld=args.raw_dld,
        stationary=args.stationary,
        emission=_emission(args),
        motion=args.motion,
        max_speed_mps=args.max_speed,
        max_rate_rad_s=math.radians(args.max_rate),
        reflections=args.reflections,
        moved_leds=args.moved_leds,
        moved_displacement_m=args.moved_mm * 1e-3,
    )
    say = progress_printer(args)
    say(f"simulating {options.duration_s:g} s at {options.rate_hz:g} sightings/s")
    if scene is None:
        sim = simulate_trajectory(options, layout=layout, progress=show_bars(args))
    else:
        sim = simulate_trajectory(options, scene=scene, progress=show_bars(args))
    say(f"writing {args.out}")
    meas, truth = write_trajectory_datasets(sim, args.out, overwrite=args.overwrite)
    _R, _p, v, w = sim.truth_samples()
    print(
        f"trajectory: {len(sim.stream)} sightings over {options.duration_s:g} s "
        f"({len(sim.stream) / options.duration_s:.0f}/s); peak speed "
        f"{np.linalg.norm(v, axis=1).max():.2f} m/s, peak rate "
        f"{math.degrees(np.linalg.norm(w, axis=1).max()):.0f} deg/s, max tilt "
        f"{math.degrees(sim.motion.tilt(sim.truth_t).max()):.1f} deg" + _in_scene(scene)
    )
    print(f"wrote {meas} and {truth}")
    return 0


def _run_goniometer(args: argparse.Namespace) -> int:
    from hiball_graph.head import N_VIEWS
    from hiball_graph.simulate.goniometer import (
        GoniometerOptions,
        simulate_goniometer,
        write_goniometer_datasets,
    )

    _prepare(args)
    opts = GoniometerOptions(
        step_deg=args.step_deg,
        distances_m=tuple(args.distances),
        axis_offset_m=args.axis_offset_m,
        n_readings=args.readings,
        head=args.head_truth,
        lepd="full" if args.full_lepd else "direct",
        thin_azimuth=not args.no_thin_azimuth,
        seed=args.seed,
        emission=_emission(args),
    )
    say = progress_printer(args)
    start = time.perf_counter()
    say(f"simulating the goniometer campaign ({opts.head} head, step {opts.step_deg:g} deg)")
    sim = simulate_goniometer(opts, progress=True if show_bars(args) else None)
    say(f"writing {args.out}")
    write_goniometer_datasets(sim, args.out, f"sim-goniometer-seed{args.seed}", args.overwrite)
    counts = np.bincount(sim.view, minlength=N_VIEWS)
    print(
        f"goniometer: {len(sim.view)} readings ({opts.head} head, axis offset "
        f"{opts.axis_offset_m * 1e3:.3f} mm), per view min/median/max "
        f"{counts.min()}/{int(np.median(counts))}/{counts.max()}; "
        f"written to {args.out}/measurements and {args.out}/truth in "
        f"{time.perf_counter() - start:.1f} s"
    )
    return 0


def run(args: argparse.Namespace) -> int:
    if args.kind in ("campaign", "validation"):
        return _run_static(args)
    if args.kind == "trajectory":
        return _run_trajectory(args)
    return _run_goniometer(args)
