"""``hiball plan -o DIR [--positions 22] [--rows 35 --strips 10] [--head FILE]``.

Plans a calibration campaign (``hiball_graph.planning``): bar positions chosen greedily, from
nothing or from the thesis's 14-position cross, to minimize the predicted per-LED uncertainty
on the nominal map. Writes into DIR, whole at the end: ``plan.csv`` (the placements:
``bar_position,x,y,yaw_rad,z``; m, rad), which ``hiball simulate campaign --plan DIR/plan.csv``
reads back, and ``plan.png`` (a map of the predicted sigma_z over the ceiling with the bar
positions drawn); prints the predicted coverage beside the thesis's design of the same size.
"""

from __future__ import annotations

import argparse

from hiball_graph.commands.common import add_output_arguments, progress_printer

HELP = "plan a calibration campaign: bar positions that minimize the predicted LED uncertainty"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_output_arguments(parser, "plan.csv (bar placements) and plan.png (predicted sigma_z)")
    parser.add_argument("--positions", type=int, default=22, help="bar positions in all")
    parser.add_argument(
        "--start",
        choices=("cross", "empty"),
        default="empty",
        help="start from nothing or from the thesis's 14-position cross",
    )
    parser.add_argument(
        "--head", metavar="FILE", help="head model JSON (default: the nominal head)"
    )
    parser.add_argument("--rows", type=int, default=35, help="LED rows")
    parser.add_argument("--strips", type=int, default=10, help="strips of 8 LEDs per row")
    parser.add_argument("--depth", type=float, default=1.35, help="head below the ceiling, m")
    parser.add_argument("--bar-spacing", type=float, default=0.25, help="station spacing, m")
    parser.add_argument(
        "--grid-step", type=float, default=0.25, help="spacing of candidate bar centres, m"
    )
    parser.add_argument(
        "--threshold-mm", type=float, default=0.05, help="target LED 1-sigma, mm (thesis §5.1)"
    )


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from hiball_graph.ceiling import CeilingLayout, nominal_map
    from hiball_graph.head import nominal_head
    from hiball_graph.inputs import read_head
    from hiball_graph.output import prepare_output, writing
    from hiball_graph.planning import PlanOptions, plan_campaign, predict_design, write_plan_csv
    from hiball_graph.simulate.bar import cross_positions, thesis_positions
    from hiball_graph.viz.planning import plot_plan

    say = progress_printer(args)
    if args.positions < 1:
        raise ValueError(f"--positions {args.positions}: a plan has at least 1 bar position")
    target = prepare_output(args.out, "plan", overwrite=args.overwrite, inputs=[args.head])
    layout = CeilingLayout(n_rows=args.rows, strips_per_row=args.strips)
    model = read_head(args.head) if args.head else nominal_head()
    opts = PlanOptions(
        n_positions=args.positions,
        head_depth_m=args.depth,
        bar_spacing_m=args.bar_spacing,
        grid_step_m=args.grid_step,
        sigma_threshold_m=args.threshold_mm * 1e-3,
    )
    extent, z = layout.extent_m(), -args.depth
    initial = np.zeros((0, 4))
    if args.start == "cross":
        initial = np.array([[p.x, p.y, p.yaw_rad, p.z] for p in cross_positions(extent, z)])
        if args.positions < len(initial):
            raise ValueError(f"--start cross needs --positions >= {len(initial)}")
    say(f"plan: {args.positions} bar positions on {layout.n_leds} LEDs")
    plan = plan_campaign(model, layout, opts, initial=initial, progress=say)
    thr = opts.sigma_threshold_m

    def summary(name, sig):
        m = sig.max(axis=1)
        return (
            f"  {name}: LEDs above {thr * 1e3:.3f} mm: {int(np.count_nonzero(m > thr))} of "
            f"{layout.n_leds}; max-axis σ median {np.median(m) * 1e3:.4f} mm, "
            f"max {m.max() * 1e3:.3f} mm; LED 0 {m[0] * 1e3:.4f} mm"
        )

    print(
        f"plan: {len(plan.placements)} bar positions ({plan.n_initial} given, "
        f"{len(plan.placements) - plan.n_initial} chosen from {plan.n_candidates} candidates) "
        f"in {plan.runtime_s:.1f} s"
    )
    print(summary("planned", plan.led_sigma))
    try:
        th = thesis_positions(extent, z, len(plan.placements))
    except ValueError:
        th = None
    if th is not None:
        say(f"predicting the thesis's {len(th)}-position design for comparison")
        cov = predict_design(
            model, layout, np.array([[p.x, p.y, p.yaw_rad, p.z] for p in th]), opts
        )
        print(summary(f"thesis {len(th)}", np.sqrt(np.einsum("nii->ni", cov))))
    title = (
        f"predicted σ_z, {len(plan.placements)} planned bar positions "
        f"(red: max-axis σ > {thr * 1e3:.3f} mm)"
    )
    with writing(target, [args.head]) as out:
        write_plan_csv(out / "plan.csv", plan.placements)
        plot_plan(
            out / "plan.png",
            layout,
            nominal_map(layout),
            plan.led_sigma[:, 2],
            plan.placements,
            opts.bar_spacing_m,
            thr,
            title,
        )
    print(f"  written to {target.path}/: plan.csv, plan.png (σ_z map)")
    return 0
