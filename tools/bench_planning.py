"""Benchmark: the thesis's 22 bar positions vs 22 positions chosen by the planner, side by side.

For one seed (ceiling, bar and noise streams shared by both designs): plan 22 positions on the
nominal map with the nominal head (``hiball_graph.planning``, greedy from nothing (``--start cross``: from the thesis cross)),
simulate both campaigns, calibrate each with the free-pose method (``calibrate`` defaults), and
validate each as ``tools/reproduce_thesis_tables.py`` does: an independent validation bar set of
15 positions >= 1 m from the edges (bar metric) and 1000 random poses (errors against truth, raw
and after the rigid alignment of the map onto the true map). Also: flagged LEDs, LED shape error
(after rigid alignment) against truth, the planner's predicted coverage and run time.

Run: ``.venv/bin/python tools/bench_planning.py [--seed 11] [--positions 22] [--start empty|cross]
[--work DIR] [--json OUT.json]``. About 3-4 minutes per seed on the 2-core machine.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from hiball_graph.calibration.problem import campaign_from_dataset
from hiball_graph.calibration.solve import calibrate
from hiball_graph.ceiling import CeilingLayout
from hiball_graph.compare import align_maps
from hiball_graph.dataset import load_dataset
from hiball_graph.planning import PlanOptions, plan_campaign, predict_design
from hiball_graph.simulate.bar import BarPlacement, cross_positions, thesis_positions
from hiball_graph.simulate.static import StaticOptions, simulate_static, write_static_datasets

_HERE = Path(__file__).resolve().parent
_spec = importlib.util.spec_from_file_location(
    "_thesis_tables", _HERE / "reproduce_thesis_tables.py"
)
_tables = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_tables)
_score = _tables._score  # the validation of tools/reproduce_thesis_tables.py, reused as is

TARGETS = {"bar_max_mm": 0.10, "rand_pos_max_mm": 0.25, "rand_rot_max_deg": 0.05}


def _as_rows(placements) -> np.ndarray:
    return np.array([[p.x, p.y, p.yaw_rad, p.z] for p in placements])


def _simulate(root: Path, name: str, options: StaticOptions) -> tuple[Path, object]:
    sim = simulate_static(options)
    write_static_datasets(sim, root / name, f"bench-planning-{name}", overwrite=True)
    return root / name, sim


def _evaluate(camp: Path, val_bar: Path, val_rand: Path, layout: CeilingLayout) -> dict:
    truth = load_dataset(camp / "truth").table("truth_ceiling")
    truth_xyz = np.column_stack([truth[k] for k in "xyz"])
    t0 = time.perf_counter()
    result = calibrate(campaign_from_dataset(load_dataset(camp / "measurements")))
    row = {"calibration_s": time.perf_counter() - t0}
    row.update(_score(np.arange(layout.n_leds), result.leds, val_bar, val_rand, truth_xyz))
    R, t, _ = align_maps(result.leds, truth_xyz)
    shape = np.linalg.norm(result.leds @ R.T + t - truth_xyz, axis=1)
    raw = np.linalg.norm(result.leds - truth_xyz, axis=1)
    sig = result.led_sigma.max(axis=1)
    row.update(
        flagged=len(result.led_flags),
        shape_rms_mm=1e3 * float(np.sqrt(np.mean(shape**2))),
        shape_max_mm=1e3 * float(shape.max()),
        shape_over_025mm=int(np.count_nonzero(shape > 0.25e-3)),
        led0_error_mm=1e3 * float(raw[0]),
        led0_sigma_mm=1e3 * float(sig[0]),
        reported_sigma_median_mm=1e3 * float(np.median(sig)),
        reported_sigma_max_mm=1e3 * float(sig.max()),
    )
    return row


def _predicted(model, layout, rows: np.ndarray, opts: PlanOptions) -> dict:
    cov = predict_design(model, layout, rows, opts)
    s = np.sqrt(np.einsum("nii->ni", cov)).max(axis=1)
    return {
        "pred_above": int(np.count_nonzero(s > opts.sigma_threshold_m)),
        "pred_median_mm": 1e3 * float(np.median(s)),
        "pred_max_mm": 1e3 * float(s.max()),
        "pred_led0_mm": 1e3 * float(s[0]),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=11)
    parser.add_argument("--positions", type=int, default=22)
    parser.add_argument("--start", choices=("cross", "empty"), default="empty")
    parser.add_argument("--rows", type=int, default=35)
    parser.add_argument("--strips", type=int, default=10)
    parser.add_argument("--work", help="keep the datasets here (default: a temp dir)")
    parser.add_argument("--json", help="write the figures as JSON here")
    args = parser.parse_args()
    root = Path(args.work or tempfile.mkdtemp(prefix="bench-planning-"))
    root.mkdir(parents=True, exist_ok=True)
    layout = CeilingLayout(n_rows=args.rows, strips_per_row=args.strips)
    common = {"layout": layout, "seed": args.seed}
    opts = PlanOptions(n_positions=args.positions)
    z = -opts.head_depth_m
    extent = layout.extent_m()

    print(f"seed {args.seed}, {layout.n_leds} LEDs, work dir {root}", flush=True)
    val_bar, _ = _simulate(
        root, "valbar", StaticOptions(kind="validation", validation="bar", **common)
    )
    val_rand, _ = _simulate(root, "valrand", StaticOptions(kind="validation", **common))

    thesis = thesis_positions(extent, z, 22) if args.positions == 22 else None
    camp_t, sim_t = _simulate(root, "thesis", StaticOptions(n_bar_positions=22, **common))
    model = sim_t.head_model  # the head the simulation writes (what the user has)

    initial = _as_rows(cross_positions(extent, z)) if args.start == "cross" else np.zeros((0, 4))
    plan = plan_campaign(model, layout, opts, initial=initial)
    print(
        f"planner: {len(plan.placements)} positions from {plan.n_candidates} candidates "
        f"in {plan.runtime_s:.1f} s; predicted LEDs above {opts.sigma_threshold_m * 1e3:.2f} mm: "
        f"{plan.above_history[0]} -> {plan.n_above}",
        flush=True,
    )
    planned = tuple(BarPlacement(*map(float, r)) for r in plan.placements)
    camp_p, _ = _simulate(root, "planned", StaticOptions(placements=planned, **common))

    rows = {}
    for name, camp, placements in (
        ("thesis-22", camp_t, _as_rows(thesis)),
        ("planned", camp_p, plan.placements),
    ):
        row = _evaluate(camp, val_bar, val_rand, layout)
        row.update(_predicted(model, layout, placements, opts))
        rows[name] = row
        print(f"  {name}: calibrated in {row['calibration_s']:.1f} s", flush=True)

    keys = (
        ("bar max, mm (target <= 0.10)", "bar_max_mm", "{:.3f}"),
        ("bar RMS, mm", "bar_rms_mm", "{:.3f}"),
        ("random poses: max position, mm", "rand_pos_max_mm", "{:.3f}"),
        ("random poses: RMS position, mm", "rand_pos_rms_mm", "{:.3f}"),
        ("random poses: max orientation, deg", "rand_rot_max_deg", "{:.4f}"),
        ("aligned map: max position, mm (target <= 0.25)", "rand_pos_al_max_mm", "{:.3f}"),
        ("aligned map: RMS position, mm", "rand_pos_al_rms_mm", "{:.3f}"),
        ("aligned map: max orientation, deg (target <= 0.05)", "rand_rot_al_max_deg", "{:.4f}"),
        ("flagged LEDs", "flagged", "{}"),
        ("LED shape error RMS, mm", "shape_rms_mm", "{:.3f}"),
        ("LED shape error max, mm", "shape_max_mm", "{:.3f}"),
        ("LEDs with shape error > 0.25 mm", "shape_over_025mm", "{}"),
        ("LED 0 error / reported sigma, mm", ("led0_error_mm", "led0_sigma_mm"), "{:.3f} / {:.3f}"),
        ("predicted LEDs above 0.05 mm", "pred_above", "{}"),
        ("predicted sigma median / max, mm", ("pred_median_mm", "pred_max_mm"), "{:.4f} / {:.3f}"),
        ("predicted sigma of LED 0, mm", "pred_led0_mm", "{:.4f}"),
        ("calibration time, s", "calibration_s", "{:.1f}"),
    )
    lines = [f"| seed {args.seed} | thesis 22 | planned {len(plan.placements)} |", "|---|---|---|"]
    for label, key, fmt in keys:
        cells = []
        for r in rows.values():
            vals = [r[k] for k in key] if isinstance(key, tuple) else [r[key]]
            cells.append(fmt.format(*vals))
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines.append(f"| planner run time, s | | {plan.runtime_s:.1f} |")
    print("\n".join(lines))
    print("planned placements (x, y m, yaw deg):")
    for k, (x, y, a, _) in enumerate(plan.placements):
        print(f"  {k:2d} {x:6.3f} {y:6.3f} {np.degrees(a):6.1f}")
    if args.json:
        Path(args.json).write_text(
            json.dumps({"seed": args.seed, "planner_s": plan.runtime_s, "rows": rows}, indent=1)
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
