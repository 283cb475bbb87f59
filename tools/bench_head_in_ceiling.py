"""What the intrinsic calibration costs the ceiling calibration (issue 5, third target).

One run, one seed S:
(a) simulate a goniometer campaign with a perturbed true head (machining errors, lens and LEPD
    distortion, goniometer axis offset; ``hiball simulate goniometer --seed S``);
(b) calibrate the head from it (``calibrate_intrinsics``, default revised+axis with tables) ->
    the *estimated* head.json;
(c) build the *true* head as the estimator could best know it: the true pinhole model
    (head_truth.json) plus one correction table per view fitted noise-free, on a dense grid, to
    the true distortion function (``intrinsics.tables.tables_from_function``). This is the best
    head our model (pinhole + 25x25 bilinear tables) can represent; the exact true head (with its
    analytic distortion) is not representable, and the remaining table error is printed;
(d) simulate a 22-position bar campaign and an independent validation set (15 bar positions near
    the edges, plus random poses) under the same ceiling, measured through that very true head
    (``StaticOptions.true_head_path`` = ``--head-truth-from``), the user's head.json being the estimated
    head (it only sets the vendor pose guesses, the same for every column);
(e) calibrate the ceiling four times (``calibration.solve.calibrate`` on
    ``campaign_from_dataset(dataset, head=...)``, free poses, Dog-Leg): with the nominal head
    (no intrinsic calibration) and the estimated pinhole without its tables, for context, then
    the estimated head and the true head; each map is
    scored by the bar metric on the calibration set (``CalibrationResult.summary.bar_max_m``) and
    on the validation bar set (poses solved on the map with the same head, ``validation.solve_poses``
    then ``bar_metric``), and by the random validation poses against truth after rigid alignment
    of the map;
(f) print the columns side by side and the ratio estimated / true (target: <= 1.10).

Run: ``.venv/bin/python tools/bench_head_in_ceiling.py [--seed 0] [--rows 24 --strips 7 | --full]
[--work DIR] [--out FILE.md]``. The demo-size ceiling (24 x 7 = 1,344 LEDs) takes 1-2 min on
the 2-core machine, the full ceiling (35 x 10 = 2,800 LEDs) about 2 min. Exit code 0 when the
target is met.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from hiball_graph.calibration.problem import campaign_from_dataset
from hiball_graph.calibration.solve import CalibrationOptions, calibrate
from hiball_graph.ceiling import CeilingLayout
from hiball_graph.compare import align_maps
from hiball_graph.dataset import load_dataset, truth_poses
from hiball_graph.fileio import atomic_write_text
from hiball_graph.head import HeadModel, nominal_head, save_head
from hiball_graph.intrinsics.calibrate import (
    GoniometerData,
    IntrinsicsOptions,
    calibrate_intrinsics,
)
from hiball_graph.intrinsics.tables import tables_from_function
from hiball_graph.simulate.goniometer import (
    GoniometerOptions,
    simulate_goniometer,
    write_goniometer_datasets,
)
from hiball_graph.simulate.head_truth import load_goniometer_truth
from hiball_graph.simulate.static import StaticOptions, simulate_static, write_static_datasets
from hiball_graph.validation import (
    bar_metric_of_dataset,
    pose_errors,
    sightings_from_dataset,
    solve_poses,
)

HEADS = ("nominal", "estimated-no-tables", "estimated", "true")
LABELS = {
    "nominal": "nominal head (no intrinsics)",
    "estimated-no-tables": "estimated pinhole, tables dropped",
    "estimated": "estimated head (`hiball intrinsics`)",
    "true": "true head (pinhole + tables fitted to the true distortion)",
}


def _log(t0: float, msg: str) -> None:
    print(f"[{time.perf_counter() - t0:7.1f} s] {msg}", file=sys.stderr, flush=True)


def _table_error(true_head: HeadModel, distortion) -> tuple[float, float]:
    """(RMS, max) of ideal_from_measured(distort(ideal)) - ideal over the usable square."""
    rng = np.random.default_rng(0)
    errs = []
    for v in range(26):
        ideal = rng.uniform(-true_head.usable_limit, true_head.usable_limit, (2000, 2))
        views = np.full(len(ideal), v)
        errs.append(true_head.ideal_from_measured(views, distortion.apply(views, ideal)) - ideal)
    e = np.concatenate(errs)
    return float(np.sqrt(np.mean(e**2))), float(np.abs(e).max())


def _bar_errors(head: HeadModel, ds, ids: np.ndarray, leds: np.ndarray) -> tuple[np.ndarray, int]:
    """|known - estimated| station distances (m) of a bar dataset's poses solved on the map."""
    metric, solved = bar_metric_of_dataset(head, ds, ids, leds)
    return np.abs(metric.estimated_m - metric.known_m), len(solved.failed)


def _random_pose_errors(head: HeadModel, ds, truth, ids, leds, R_al, t_al) -> np.ndarray:
    """Position errors (m) of random validation poses against truth, after the rigid alignment
    (R_al, t_al) of the map onto the true map (separates the map's shape from its frame)."""
    solved = solve_poses(head, sightings_from_dataset(ds), ids, leds)
    ok = np.isfinite(solved.t[:, 0])
    R_true, t_true = truth_poses(truth, solved.pose_ids[ok])
    t_est = solved.t[ok] @ R_al.T + t_al
    pe = pose_errors(R_al @ solved.R[ok], t_est, R_true, t_true)
    return np.linalg.norm(pe.position_m, axis=1)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0, help="seed S of every simulation (0)")
    parser.add_argument("--rows", type=int, default=24, help="LED rows (24, the demo dataset)")
    parser.add_argument("--strips", type=int, default=7, help="strips per row (7)")
    parser.add_argument("--full", action="store_true", help="the full 35 x 10 ceiling")
    parser.add_argument("--step-deg", type=float, default=0.1, help="goniometer step, deg (0.1)")
    parser.add_argument(
        "--model", default="revised+axis", choices=("unc", "revised", "revised+axis")
    )
    parser.add_argument("--random-poses", type=int, default=300, help="random validation poses")
    parser.add_argument("--work", help="keep the datasets and heads here (default: a temp dir)")
    parser.add_argument("--out", help="also write the Markdown table here")
    args = parser.parse_args()
    layout = CeilingLayout() if args.full else CeilingLayout(args.rows, args.strips)
    root = Path(args.work or tempfile.mkdtemp(prefix="head-in-ceiling-"))
    root.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    timings: dict[str, float] = {}

    # (a) goniometer campaign with a perturbed true head
    _log(t0, f"(a) goniometer campaign, seed {args.seed}, into {root}")
    gopts = GoniometerOptions(step_deg=args.step_deg, seed=args.seed)
    gsim = simulate_goniometer(gopts)
    write_goniometer_datasets(gsim, root / "gonio", f"bench-gonio-{args.seed}", overwrite=True)
    data = GoniometerData(gsim.view, gsim.azimuth, gsim.elevation, gsim.distance, gsim.uv, gsim.sem)
    floor = float(np.sqrt(np.mean(gsim.sem**2)))

    # (b) intrinsic calibration -> estimated head
    _log(t0, f"(b) intrinsic calibration ({args.model}, tables), {len(data)} readings")
    t1 = time.perf_counter()
    intr = calibrate_intrinsics(data, nominal_head(), IntrinsicsOptions(model=args.model))
    timings["intrinsics"] = time.perf_counter() - t1
    estimated = intr.head
    save_head(estimated, root / "head_estimated.json")

    # (c) the true head as the estimator could best know it
    _log(t0, "(c) true head: true pinhole + tables fitted to the true distortion")
    gtruth = load_goniometer_truth(root / "gonio")
    true_head = gtruth.pinhole.with_tables(tables_from_function(gtruth.distortion.apply))
    save_head(true_head, root / "head_true.json")
    table_rms, table_max = _table_error(true_head, gtruth.distortion)
    heads = {
        "nominal": nominal_head(),
        "estimated-no-tables": estimated.with_tables(()),
        "estimated": estimated,
        "true": true_head,
    }

    # (d) campaign and validation sets measured through the goniometer's true head
    _log(t0, f"(d) campaign + validation, {layout.n_leds} LEDs, true head of the goniometer")
    common = {
        "layout": layout,
        "seed": args.seed,
        "true_head_path": str(root / "gonio" / "truth"),
        "user_head_path": str(root / "head_estimated.json"),
    }
    sets = {
        "camp": StaticOptions(kind="campaign", n_bar_positions=22, **common),
        "valbar": StaticOptions(kind="validation", validation="bar", **common),
        "valrand": StaticOptions(
            kind="validation", validation="random", n_random_poses=args.random_poses, **common
        ),
    }
    for name, opts in sets.items():
        write_static_datasets(
            simulate_static(opts), root / name, f"bench-{name}-{args.seed}", overwrite=True
        )
    camp = load_dataset(root / "camp" / "measurements")
    valbar = load_dataset(root / "valbar" / "measurements")
    valrand = load_dataset(root / "valrand" / "measurements")
    valrand_truth = load_dataset(root / "valrand" / "truth")
    tc = load_dataset(root / "camp" / "truth").table("truth_ceiling")
    true_leds = np.column_stack([tc[k] for k in "xyz"])
    ids = np.arange(layout.n_leds)

    # (e) one ceiling calibration per head, each scored
    rows = {}
    for key in HEADS:
        _log(t0, f"(e) ceiling calibration with the {key} head")
        head = heads[key]
        t1 = time.perf_counter()
        result = calibrate(campaign_from_dataset(camp, head=head), CalibrationOptions())
        timings[f"calibrate {key}"] = time.perf_counter() - t1
        s = result.summary
        val_err, val_failed = _bar_errors(head, valbar, ids, result.leds)
        seen = result.led_seen
        R_al, t_al, _ = align_maps(result.leds[seen], true_leds[seen])
        pos = _random_pose_errors(head, valrand, valrand_truth, ids, result.leds, R_al, t_al)
        led_err = np.linalg.norm(result.leds @ R_al.T + t_al - true_leds, axis=1)[seen]
        rows[key] = {
            "cal_bar_max_mm": 1e3 * s.bar_max_m,
            "cal_bar_rms_mm": 1e3 * s.bar_rms_m,
            "val_bar_max_mm": 1e3 * float(val_err.max()),
            "val_bar_rms_mm": 1e3 * float(np.sqrt(np.mean(val_err**2))),
            "val_failed": val_failed,
            "rand_pos_max_mm": 1e3 * float(pos.max()),
            "rand_pos_rms_mm": 1e3 * float(np.sqrt(np.mean(pos**2))),
            "led_rms_mm": 1e3 * float(np.sqrt(np.mean(led_err**2))),
            "whitened_rms": s.whitened_rms,
            "removed": s.n_removed,
            "used": s.n_used,
            "usable": s.usable,
        }

    # (f) side by side
    def line(label: str, key: str, fmt: str = "{:.4f}") -> str:
        vals = [rows[h][key] for h in HEADS]
        true = rows["true"][key]
        ratio = rows["estimated"][key] / true if true else float("nan")
        return f"| {label} | " + " | ".join(fmt.format(x) for x in vals) + f" | **{ratio:.3f}** |"

    ratio_cal = rows["estimated"]["cal_bar_max_mm"] / rows["true"]["cal_bar_max_mm"]
    ratio_val = rows["estimated"]["val_bar_max_mm"] / rows["true"]["val_bar_max_mm"]
    ok = ratio_cal <= 1.10 and ratio_val <= 1.10
    lines = [
        f"`python tools/bench_head_in_ceiling.py --seed {args.seed}"
        + (" --full" if args.full else f" --rows {layout.n_rows} --strips {layout.strips_per_row}")
        + f"`: {layout.n_leds} LEDs, 22 bar positions, goniometer step {args.step_deg} deg "
        f"({len(data)} readings), intrinsics model {args.model}; "
        f"{time.perf_counter() - t0:.0f} s in all.",
        "",
        "| figure | " + " | ".join(LABELS[h] for h in HEADS) + " | estimated / true |",
        "|---|" + "---|" * (len(HEADS) + 1),
        line("bar metric, calibration set: max, mm", "cal_bar_max_mm"),
        line("bar metric, calibration set: RMS, mm", "cal_bar_rms_mm"),
        line("bar metric, validation bar set (15 edge positions): max, mm", "val_bar_max_mm"),
        line("bar metric, validation bar set: RMS, mm", "val_bar_rms_mm"),
        line(
            f"{args.random_poses} random poses, position error after rigid map alignment: max, mm",
            "rand_pos_max_mm",
        ),
        line("random poses: RMS, mm", "rand_pos_rms_mm"),
        line("LED error RMS after rigid alignment, mm", "led_rms_mm"),
        line("whitened residual RMS of the ceiling calibration", "whitened_rms", "{:.3f}"),
        line("sightings removed (4 sigma)", "removed", "{:d}"),
        "",
        f"Target (estimated / true <= 1.10 in the bar metric): calibration set {ratio_cal:.3f}, "
        f"validation bar set {ratio_val:.3f}: {'met' if ok else 'NOT met'}.",
        f"Intrinsics: RMS {intr.stats_no_tables.rms:.3e} without tables, "
        f"{intr.stats_tables.rms:.3e} with (noise floor {floor:.3e}); "
        + (
            f"axis offset {intr.axis_offset_m * 1e6:.2f} um (true {gopts.axis_offset_m * 1e6:.0f})"
            if intr.axis_offset_m is not None
            else "no axis offset"
        )
        + f". True-head tables vs the true distortion: RMS {table_rms:.2e}, max {table_max:.2e}"
        " (sensor units, usable square).",
        "Times (s): " + ", ".join(f"{k} {v:.1f}" for k, v in timings.items()) + ".",
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        atomic_write_text(args.out, text)
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
