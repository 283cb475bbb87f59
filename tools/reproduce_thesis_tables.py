"""Reproduce the thesis's simulated tables 4.1, 5.1 and 5.5 (the thesis's own simulation figures) in one command.

For one seed: simulate the real ceiling, the bar (imperfections on unless --perfect-bar), a
14-position and a 22-position calibration campaign, and an independent validation set of 15 bar
positions near the edges plus 1000 random poses under the same ceiling. Then:
- "before calibration": validation poses solved on the nominal map;
- constrained bar (thesis eq. 4.26) with 14 and 22 positions;
- free poses (thesis §5.2) with 22 positions;
each scored by the bar metric of docs/system.md: validation (max translation error and per-axis orientation error
over all station pairs of the validation bar set) and by pose errors against truth on the random
validation poses. Prints the table beside the thesis's figures and writes it as Markdown.

Run: ``.venv/bin/python tools/reproduce_thesis_tables.py [--seed 11] [--perfect-bar]
[--out docs/thesis_tables.md]``. Takes a few minutes on the 2-core machine.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from hiball_graph.calibration.problem import campaign_from_dataset
from hiball_graph.calibration.solve import CalibrationOptions, calibrate
from hiball_graph.ceiling import CeilingLayout, nominal_map
from hiball_graph.compare import align_maps
from hiball_graph.dataset import load_dataset, truth_poses
from hiball_graph.fileio import atomic_write_text
from hiball_graph.head import load_head
from hiball_graph.simulate.static import StaticOptions, simulate_static, write_static_datasets
from hiball_graph.validation import (
    bar_metric_of_dataset,
    pose_errors,
    sightings_from_dataset,
    solve_poses,
)

# Thesis tables 4.1, 5.1, 5.5 (simulation): max translation error (mm), max orientation error (deg)
THESIS = {
    "before": (4.247, (0.002003, 0.001745, 0.000555)),
    "constrained-14": (0.376, (0.000183, 0.000138, 0.000077)),
    "constrained-22": (0.323, (0.000126, 0.000116, 0.000097)),
    "free-22": (0.170, None),
    "free-planned-22": (0.170, None),
}
LABELS = {
    "before": "before calibration (nominal map)",
    "constrained-14": "constrained bar, 14 positions",
    "constrained-22": "constrained bar, 22 positions",
    "free-22": "free poses, 22 positions",
    "free-planned-22": "free poses, 22 planned positions (hiball plan)",
}


def _simulate(root: Path, name: str, options: StaticOptions) -> Path:
    sim = simulate_static(options)
    write_static_datasets(sim, root / name, f"thesis-{name}", overwrite=True)
    return root / name


def _score(
    map_ids, map_xyz, val_bar: Path, val_rand: Path, truth_xyz: np.ndarray, map_sigma=None
) -> dict:
    out = {}
    # the gauge: the map's ceiling frame is defined by a few edge LEDs (docs/system.md: frames); to separate the
    # frame definition's error from the map's shape error, poses are also compared after the
    # rigid alignment of the map onto the true map
    R_al, t_al, _ = align_maps(map_xyz, truth_xyz)
    ds = load_dataset(val_bar / "measurements")
    head = load_head(ds.file_path("head"))
    metric, solved = bar_metric_of_dataset(head, ds, map_ids, map_xyz, map_sigma)
    err = np.abs(metric.estimated_m - metric.known_m)
    out["bar_max_mm"] = 1e3 * float(err.max())
    out["bar_rms_mm"] = 1e3 * float(np.sqrt(np.mean(err**2)))
    out["orient_max_deg"] = tuple(float(x) for x in np.degrees(np.abs(metric.rotation_rad).max(0)))
    out["bar_failed"] = len(solved.failed)

    ds = load_dataset(val_rand / "measurements")
    truth = load_dataset(val_rand / "truth")
    solved = solve_poses(head, sightings_from_dataset(ds), map_ids, map_xyz, map_sigma=map_sigma)
    ok = np.isfinite(solved.t[:, 0])
    R_true, t_true = truth_poses(truth, solved.pose_ids[ok])
    pe = pose_errors(solved.R[ok], solved.t[ok], R_true, t_true)
    pos = np.linalg.norm(pe.position_m, axis=1)
    rot = np.degrees(np.linalg.norm(pe.rotation_rad, axis=1))
    out["rand_pos_max_mm"] = 1e3 * float(pos.max())
    out["rand_pos_rms_mm"] = 1e3 * float(np.sqrt(np.mean(pos**2)))
    out["rand_rot_max_deg"] = float(rot.max())
    t_al_est = solved.t[ok] @ R_al.T + t_al
    pos_al = np.linalg.norm(t_al_est - t_true, axis=1)
    pe_al = pose_errors(R_al @ solved.R[ok], t_al_est, R_true, t_true)
    out["rand_pos_al_max_mm"] = 1e3 * float(pos_al.max())
    out["rand_pos_al_rms_mm"] = 1e3 * float(np.sqrt(np.mean(pos_al**2)))
    out["rand_rot_al_max_deg"] = float(np.degrees(np.linalg.norm(pe_al.rotation_rad, axis=1)).max())
    out["rand_failed"] = int(np.count_nonzero(~ok))
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=11, help="seed (not one the code was tuned on)")
    parser.add_argument("--perfect-bar", action="store_true", help="a perfect bar, as the thesis")
    parser.add_argument("--out", default="docs/thesis_tables.md", help="Markdown output")
    parser.add_argument("--work", help="keep the simulated datasets here (default: a temp dir)")
    args = parser.parse_args()
    root = Path(args.work or tempfile.mkdtemp(prefix="thesis-tables-"))
    layout = CeilingLayout()
    common = {"layout": layout, "seed": args.seed, "bar_imperfect": not args.perfect_bar}
    start = time.perf_counter()
    print(f"simulating into {root} ...", flush=True)
    camp14 = _simulate(root, "camp14", StaticOptions(n_bar_positions=14, **common))
    camp22 = _simulate(root, "camp22", StaticOptions(n_bar_positions=22, **common))
    planned = _simulate(
        root, "planned22", StaticOptions(design="planned", n_bar_positions=22, **common)
    )
    val_bar = _simulate(
        root, "valbar", StaticOptions(kind="validation", validation="bar", **common)
    )
    val_rand = _simulate(root, "valrand", StaticOptions(kind="validation", **common))

    rows = {}
    ids = np.arange(layout.n_leds)
    truth_leds = load_dataset(camp22 / "truth").table("truth_ceiling")
    truth_xyz = np.column_stack([truth_leds[k] for k in "xyz"])
    rows["before"] = _score(ids, nominal_map(layout), val_bar, val_rand, truth_xyz)
    timings = {}
    failures: dict[str, str] = {}
    for key, camp, bar in (
        ("free-22", camp22, "free"),
        ("free-planned-22", planned, "free"),
        ("constrained-14", camp14, "constrained"),
        ("constrained-22", camp22, "constrained"),
    ):
        t0 = time.perf_counter()
        data = campaign_from_dataset(load_dataset(camp / "measurements"))
        try:
            result = calibrate(data, CalibrationOptions(bar=bar))
        except RuntimeError as exc:
            print(f"  {key}: calibration failed: {exc}", flush=True)
            failures[key] = str(exc)
            continue
        timings[key] = time.perf_counter() - t0
        # validation weights each sighting by its LED's shape sigma, as `hiball validate` does
        shape = np.sqrt(np.maximum(np.einsum("nii->ni", result.led_cov_shape), 0.0))
        shape[~np.isfinite(shape)] = 0.0127
        rows[key] = _score(ids, result.leds, val_bar, val_rand, truth_xyz, shape)
        led_err = np.linalg.norm(
            result.leds - np.column_stack([truth_leds[k] for k in "xyz"]), axis=1
        )
        rows[key]["led_rms_mm"] = 1e3 * float(np.sqrt(np.mean(led_err[result.led_seen] ** 2)))
        print(f"  {key}: calibrated in {timings[key]:.1f} s", flush=True)

    bar_note = "perfect bar" if args.perfect_bar else "bar imperfections on (thesis tables 5.3-5.4)"
    lines = [
        "# The thesis's simulated tables 4.1, 5.1 and 5.5, reproduced",
        "",
        f"`python tools/reproduce_thesis_tables.py --seed {args.seed}"
        + (" --perfect-bar" if args.perfect_bar else "")
        + f"` ({layout.n_leds} LEDs, default noise, {bar_note}; "
        f"{time.perf_counter() - start:.0f} s in all).",
        "",
        "Validation on an independent set under the same ceiling: 15 bar positions near the edges "
        "(bar metric, docs/system.md: validation) and 1000 random poses (errors against truth).",
        "",
        "| method | max bar translation error, mm (thesis) | max orientation error x/y/z, deg (thesis) "
        "| random poses: max / RMS position error, mm | max orientation error, deg "
        "| same after rigid map alignment: max / RMS mm, max deg |",
        "|---|---|---|---|---|---|",
    ]
    for key, reason in failures.items():
        lines.append(f"| {LABELS[key]} | failed: {reason} | | | | |")
    for key, row in rows.items():
        th_t, th_o = THESIS[key]
        o = "/".join(f"{x:.6f}" for x in row["orient_max_deg"])
        tho = "/".join(f"{x:.6f}" for x in th_o) if th_o else "n/a"
        lines.append(
            f"| {LABELS[key]} | {row['bar_max_mm']:.3f} ({th_t:.3f}) | {o} ({tho}) | "
            f"{row['rand_pos_max_mm']:.3f} / {row['rand_pos_rms_mm']:.3f} | {row['rand_rot_max_deg']:.4f} | "
            f"{row['rand_pos_al_max_mm']:.3f} / {row['rand_pos_al_rms_mm']:.3f}, {row['rand_rot_al_max_deg']:.4f} |"
        )
    lines += [
        "",
        "LED error RMS against truth (mm): "
        + ", ".join(f"{LABELS[k]} {rows[k]['led_rms_mm']:.3f}" for k in timings)
        + ".",
        "Calibration time (s, this machine, covariances included): "
        + ", ".join(f"{k} {v:.1f}" for k, v in timings.items())
        + ".",
        "",
        "## Why the figures differ from the thesis",
        "",
        "- The orientation columns compare the relative rotation between stations with the identity:"
        " with bar imperfections on, they measure the bar's own 0.2-0.47 deg defects, not the "
        "calibration (the thesis's simulation assumed a perfect bar; run with `--perfect-bar` to "
        "compare like with like).",
        "- Our simulated head sees fewer LEDs per pose (about 60-100 distinct, thesis about 150) "
        "because only the linear 0.8 square of each LEPD is used and the 130 deg emission cone "
        "cuts the far half of the tilted views' footprints.",
        "- The thesis's constrained formulation suffered from the bar defects in experiment; in "
        "simulation, with defects on, the constrained bar forces a rigid translation that the "
        "real bar does not have, which is why the free-pose method wins (thesis §5.2).",
        "- Initial poses here are solved from each station's own sightings on the nominal map "
        "(docs/system.md: defaults), not truth plus noise as in thesis §4.3.",
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    atomic_write_text(args.out, text)
    print(
        f"written {args.out}; validation failures: "
        + ", ".join(f"{k} bar {r['bar_failed']} random {r['rand_failed']}" for k, r in rows.items())
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
