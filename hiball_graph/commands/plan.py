"""``hiball plan -o plan.csv [--positions 22] [--rows 35 --strips 10] [--head head.json]``.

Plans a calibration campaign (``hiball_graph.planning``): bar positions chosen greedily, from the
thesis's 14-position cross by default, to minimize the predicted per-LED uncertainty on the
nominal map. Writes the placements as CSV (``bar_position,x,y,yaw_rad,z``; m, rad), which
``hiball simulate campaign --plan plan.csv`` reads back, and a PNG map of the predicted σ_z over
the ceiling with the bar positions drawn; prints the predicted coverage beside the thesis's
22-position design.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

HELP = "plan a calibration campaign: bar positions that minimize the predicted LED uncertainty"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("-o", "--out", required=True, help="plan file to write (CSV)")
    parser.add_argument("--positions", type=int, default=22, help="bar positions in all (22)")
    parser.add_argument(
        "--start",
        choices=("cross", "empty"),
        default="empty",
        help="start from nothing (default) or from the thesis's 14-position cross",
    )
    parser.add_argument("--head", metavar="HEAD_JSON", help="head model (default: nominal head)")
    parser.add_argument("--rows", type=int, default=35, help="LED rows (default 35)")
    parser.add_argument("--strips", type=int, default=10, help="strips of 8 LEDs per row (10)")
    parser.add_argument("--depth", type=float, default=1.35, help="head below the ceiling, m")
    parser.add_argument("--bar-spacing", type=float, default=0.25, help="station spacing, m")
    parser.add_argument(
        "--grid-step", type=float, default=0.25, help="spacing of candidate bar centres, m (0.25)"
    )
    parser.add_argument(
        "--threshold-mm", type=float, default=0.05, help="target LED 1-sigma, mm (0.05, §5.1)"
    )
    parser.add_argument("--png", help="σ_z map to write (default: the plan file with .png)")


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from hiball_graph.ceiling import CeilingLayout, nominal_map
    from hiball_graph.head import load_head, nominal_head
    from hiball_graph.planning import PlanOptions, plan_campaign, predict_design, write_plan_csv
    from hiball_graph.simulate.bar import cross_positions, thesis_positions
    from hiball_graph.viz.planning import plot_plan

    layout = CeilingLayout(n_rows=args.rows, strips_per_row=args.strips)
    model = load_head(args.head) if args.head else nominal_head()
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
    plan = plan_campaign(model, layout, opts, initial=initial)
    out = Path(args.out)
    write_plan_csv(out, plan.placements)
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
        f"in {plan.runtime_s:.1f} s; written to {out}"
    )
    print(summary("planned", plan.led_sigma))
    try:
        th = thesis_positions(extent, z, len(plan.placements))
    except ValueError:
        th = None
    if th is not None:
        cov = predict_design(
            model, layout, np.array([[p.x, p.y, p.yaw_rad, p.z] for p in th]), opts
        )
        print(summary(f"thesis {len(th)}", np.sqrt(np.einsum("nii->ni", cov))))
    png = Path(args.png) if args.png else out.with_suffix(".png")
    title = (
        f"predicted σ_z, {len(plan.placements)} planned bar positions "
        f"(red: max-axis σ > {thr * 1e3:.3f} mm)"
    )
    plot_plan(
        png,
        layout,
        nominal_map(layout),
        plan.led_sigma[:, 2],
        plan.placements,
        opts.bar_spacing_m,
        thr,
        title,
    )
    print(f"  σ_z map: {png}", file=sys.stdout)
    return 0
