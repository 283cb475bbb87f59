"""One world, end to end: calibrate -> validate -> track, and the cost of the map.

    taskset -c 0 .venv/bin/python tools/bench_world.py --world 101 [--duration 60] [--keep DIR]

Runs the command-line tools (``hiball_graph.cli.main``, as a user would) on one simulated world:
1. ``hiball simulate campaign --seed W`` (the default thesis design: 22 positions): the world
   (ceiling and head); ``hiball plan`` + ``hiball simulate campaign --plan --scene`` (22 planned
   positions) under the same ceiling; ``hiball simulate validation --scene`` (1000 random poses)
   and ``hiball simulate trajectory --scene`` (the stream) under it too; seeds W, W+1, W+2, W+3.
2. ``hiball calibrate`` of each campaign; ``hiball validate`` of the validation set on each map.
3. ``hiball track --method isam2`` (default options) on the same stream with each calibrated map
   and with the truth's reference map (true map + 0.05 mm independent noise per axis).
The ratio of the calibrated map's iSAM2 RMS to the reference map's is the cost of the map
(target: <= 1.10 for both designs). To tell a frame error (the whole map rotated or shifted, e.g.
a weakly determined frame) from a shape error, the tracked poses are also compared after the
calibrated map's best rigid alignment onto the truth is applied to them ("aligned"): what the
RMS would be if the map's frame were the true one. ``--json PATH`` writes every figure.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _hiball(*argv: str) -> str:
    """Run one command in-process; returns its stdout; raises on a non-zero exit."""
    from hiball_graph.cli import main

    buf = io.StringIO()
    start = time.perf_counter()
    with contextlib.redirect_stdout(buf):
        rc = main([*map(str, argv), "-q"])
    out = buf.getvalue()
    print(f"  hiball {' '.join(map(str, argv))}  [{time.perf_counter() - start:.1f} s, exit {rc}]")
    if rc not in (0, 1):
        raise SystemExit(f"hiball {argv[0]} failed (exit {rc}):\n{out}")
    return out


def _aligned_track_errors(track_dir: Path, map_csv: Path, truth_dir: Path, settle_s: float):
    """iSAM2 errors vs truth after the map's best rigid alignment onto the true map is applied
    to the tracked poses (the frame part of the map's error removed)."""
    from hiball_graph.compare import align_maps
    from hiball_graph.dataset import load_dataset, read_ceiling_csv
    from hiball_graph.geometry import rotation_from_quat
    from hiball_graph.tracking.evaluate import TruthTrajectory, error_stats, pose_errors

    ids, xyz, _ = read_ceiling_csv(map_csv)
    tds = load_dataset(truth_dir, expected_kind="truth")
    tc = tds.table("truth_ceiling")
    true_xyz = np.empty((len(tc["led_id"]), 3))
    true_xyz[np.asarray(tc["led_id"])] = np.column_stack([tc["x"], tc["y"], tc["z"]])
    R_a, t_a, _ = align_maps(xyz, true_xyz[ids])
    truth = TruthTrajectory.from_table(tds.table("truth_trajectory"))
    rows = np.loadtxt(track_dir / "poses.csv", delimiter=",", skiprows=1, usecols=range(8))
    t = rows[:, 0]
    keep = (t >= t[0] + settle_s) & (t <= truth.t[-1])
    R = R_a @ rotation_from_quat(rows[keep, 4:8])
    p = rows[keep, 1:4] @ R_a.T + t_a
    return error_stats(*pose_errors(truth, t[keep], R, p)).to_dict()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--world", type=int, default=101, help="seed of the world (campaign)")
    ap.add_argument("--duration", type=float, default=60.0, help="stream duration, s")
    ap.add_argument("--positions", type=int, default=22, help="bar positions of both designs")
    ap.add_argument("--keep", type=Path, help="work directory to keep (default: a temporary one)")
    ap.add_argument("--json", help="write the figures to this JSON file")
    args = ap.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    with tempfile.TemporaryDirectory() as tmp:
        work = args.keep or Path(tmp)
        figures = run(work, args.world, args.duration, args.positions)
    if args.json:
        Path(args.json).write_text(json.dumps(figures, indent=2, default=float) + "\n")
    return 0 if figures["target_met"] else 1


def run(work: Path, world: int, duration: float, positions: int) -> dict:
    """The benchmark in ``work`` (module docstring); returns the figures and prints the table."""
    w = Path(work)
    w.mkdir(parents=True, exist_ok=True)
    print(f"world seed {world}, {positions} positions per design, {duration:g} s stream, in {w}")
    pos = ["--positions", str(positions)]
    _hiball("simulate", "campaign", "-o", w / "camp-thesis", "--seed", world, *pos)
    _hiball("plan", "-o", w / "plan", *pos)
    _hiball(
        "simulate", "campaign", "-o", w / "camp-planned", "--scene", w / "camp-thesis",
        "--plan", w / "plan" / "plan.csv", "--seed", world + 1,
    )  # fmt: skip
    _hiball(
        "simulate", "validation", "-o", w / "val", "--scene", w / "camp-thesis", "--seed", world + 2
    )
    _hiball(
        "simulate", "trajectory", "-o", w / "traj", "--scene", w / "camp-thesis",
        "--seed", world + 3, "--duration", duration,
    )  # fmt: skip
    maps = {"reference (truth + 0.05 mm)": w / "traj" / "truth" / "reference_ceiling.csv"}
    figures: dict = {"world_seed": world, "duration_s": duration, "maps": {}}
    for design in ("thesis", "planned"):
        cal = w / f"cal-{design}"
        _hiball("calibrate", w / f"camp-{design}", "-o", cal, "--no-rrd")
        _hiball(
            "validate", w / "val", "--ceiling", cal / "ceiling.csv", "-o", w / f"valid-{design}"
        )
        maps[f"calibrated, {design} design"] = cal / "ceiling.csv"
    for i, (name, csv) in enumerate(maps.items()):
        out = w / f"track-{i}"
        _hiball("track", w / "traj", "--ceiling", csv, "--method", "isam2", "-o", out, "--no-rrd")
        summary = json.loads((out / "summary.json").read_text())
        entry = {"map": str(csv), "track": summary["errors_vs_truth"]}
        entry["tracker"] = {
            k: summary["tracker"][k] for k in ("accepted", "gated", "initializations", "usable")
        }
        if i > 0:
            design = "thesis" if "thesis" in name else "planned"
            report = json.loads((w / f"cal-{design}" / "report.json").read_text())
            valid = json.loads((w / f"valid-{design}" / "validation.json").read_text())
            entry["calibration"] = {
                "grade": report["grade"],
                "leds_ceiling_frame_rms_mm": report["truth"]["leds_ceiling_frame"]["rms_mm"],
                "leds_shape_rms_mm": report["truth"]["leds_shape"]["rms_mm"],
                "bar_max_mm": report["bar"]["max_mm"],
            }
            entry["validation"] = {
                "pose_errors": valid["pose_errors"],
                "pose_errors_aligned": valid["pose_errors_aligned"],
            }
            entry["track_aligned"] = _aligned_track_errors(
                out, csv, w / "traj" / "truth", summary["errors_vs_truth"].get("settle_s", 0.5)
            )
        figures["maps"][name] = entry
    ref = figures["maps"]["reference (truth + 0.05 mm)"]["track"]["rms_pos_mm"]
    for entry in figures["maps"].values():
        entry["cost_of_the_map"] = entry["track"]["rms_pos_mm"] / ref - 1.0
    figures["target_met"] = all(
        e["cost_of_the_map"] <= 0.10 for k, e in figures["maps"].items() if k.startswith("cal")
    )
    _print_table(figures)
    return figures


def _print_table(figures: dict) -> None:
    print(
        f"\nworld seed {figures['world_seed']}, {figures['duration_s']:g} s stream, iSAM2 default "
        "options; map errors vs truth in the ceiling frame / after a rigid fit (shape)"
    )
    head = f"{'map':30s}{'map RMS mm':>16s}{'valid. max mm':>15s}{'iSAM2 RMS mm':>14s}"
    head += f"{'cost':>9s}{'aligned mm':>12s}{'gated':>8s}{'inits':>7s}"
    print(head)
    for name, e in figures["maps"].items():
        c = e.get("calibration")
        mp = (
            f"{c['leds_ceiling_frame_rms_mm']:.3f} / {c['leds_shape_rms_mm']:.3f}"
            if c
            else "0.087 (noise)"
        )
        v = e.get("validation")
        vm = f"{v['pose_errors']['position_error_m']['max'] * 1e3:.3f}" if v else "-"
        al = f"{e['track_aligned']['rms_pos_mm']:.3f}" if "track_aligned" in e else "-"
        print(
            f"{name:30s}{mp:>16s}{vm:>15s}{e['track']['rms_pos_mm']:>14.3f}"
            f"{e['cost_of_the_map'] * 100:>+8.1f}%{al:>12s}{e['tracker']['gated']:>8d}"
            f"{e['tracker']['initializations']:>7d}"
        )
    print(
        f"target (cost <= +10 % for both designs): {'met' if figures['target_met'] else 'NOT met'}"
    )


if __name__ == "__main__":
    sys.exit(main())
