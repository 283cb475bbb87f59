"""The live chain, measured end to end through the (simulated) device: capture -> calibrate ->
track live, and the cost of the map.

    .venv/bin/python tools/bench_live_chain.py [--scene datasets/demo] [--capture-seed 31]
        [--track-seeds 41,42,43] [--duration 20] [--positions 22] [--readings 100] [--keep DIR]

Everything goes through the command-line tools (``hiball_graph.cli.main``, as a user would) and,
for the device steps, through the simulated controller on the simulated USB bus (pyusb):

1. ``hiball capture --device sim:C --scene SCENE``: a bar campaign (the thesis's positions)
   captured through the controller under the scene's true ceiling and head;
2. ``hiball calibrate`` of that capture: the map;
3. for each track seed S: ``hiball track --device sim:S --scene SCENE --ceiling MAP`` live
   (iSAM2 and SCAAT, the device clock virtual: as fast as the host reads; the tracker chooses the
   LEDs from its own estimates, as in real time), once on the calibrated map and once on the
   truth-reference map of the same world (the true map + 0.05 mm independent noise per axis,
   ``SimRig.reference_map``: a benchmark's reference, made from the truth), each scored against
   the rig's truth (``errors_vs_rig_truth``, after the first 0.5 s).

The ratio calibrated / reference of the RMS position error is the cost of the map, end to end
through the device. ``--json PATH`` writes every figure, ``--plot PATH`` draws them (RMS
position error per seed and method, calibrated beside reference map); ``--keep DIR`` keeps the
outputs.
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

ROOT = Path(__file__).resolve().parents[1]


def _hiball(*argv: str) -> str:
    """Run one command in-process; returns its stdout; raises on a non-zero exit."""
    from hiball_graph.cli import main

    buf = io.StringIO()
    start = time.perf_counter()
    with contextlib.redirect_stdout(buf):
        rc = main([*map(str, argv), "-q"])
    out = buf.getvalue()
    print(f"  hiball {' '.join(map(str, argv))}  [{time.perf_counter() - start:.1f} s, exit {rc}]")
    if rc != 0:
        raise SystemExit(f"hiball {argv[0]} failed (exit {rc}):\n{out}")
    return out


def _reference_csv(scene_dir: str, seed: int, path: Path) -> Path:
    """The truth-reference map of the motion rig of ``seed`` under the scene (benchmark only)."""
    from hiball_graph.dataset import write_ceiling_csv
    from hiball_graph.simulate.rig import motion_rig
    from hiball_graph.simulate.scene import load_scene

    pos, sig = motion_rig(seed, realtime=False, scene=load_scene(scene_dir)).reference_map
    write_ceiling_csv(path, np.arange(len(pos)), pos, sig)
    return path


def _map_vs_truth_mm(map_csv: Path, scene_dir: str) -> dict:
    """RMS and max of |calibrated - true| over the LEDs (raw, in the map's own frame: what the
    tracker sees) and after the best rigid alignment (the shape alone)."""
    from hiball_graph.compare import align_maps
    from hiball_graph.dataset import read_ceiling_csv
    from hiball_graph.simulate.scene import load_scene

    ids, xyz, _ = read_ceiling_csv(map_csv)
    true = load_scene(scene_dir).true_leds[ids]
    d = np.linalg.norm(xyz - true, axis=1)
    R, t, _s = align_maps(xyz, true)
    da = np.linalg.norm(xyz @ R.T + t - true, axis=1)
    return {
        "raw_rms_mm": float(np.sqrt(np.mean(d**2)) * 1e3),
        "raw_max_mm": float(d.max() * 1e3),
        "aligned_rms_mm": float(np.sqrt(np.mean(da**2)) * 1e3),
    }


def run_chain(
    work: Path,
    scene: str = str(ROOT / "datasets" / "demo"),
    capture_seed: int = 31,
    track_seeds: tuple[int, ...] = (41, 42, 43),
    duration_s: float = 20.0,
    positions: int = 22,
    readings: int = 100,
    methods: tuple[str, ...] = ("isam2", "scaat"),
) -> dict:
    """The whole chain in ``work`` (module docstring); returns every figure."""
    work = Path(work)
    cap, cal = work / "capture", work / "calibration"
    print("1/3 capture through the simulated controller, under the scene")
    t0 = time.perf_counter()
    captured = _hiball(
        "capture",
        "--device",
        f"sim:{capture_seed}",
        "--scene",
        scene,
        "--positions",
        positions,
        "--readings",
        readings,
        "-o",
        cap,
    )
    capture_s = time.perf_counter() - t0
    print("2/3 calibrate the capture")
    _hiball("calibrate", cap, "-o", cal, "--no-rrd")
    report = json.loads((cal / "report.json").read_text())
    result = {
        "scene": str(scene),
        "capture": {
            "seed": capture_seed,
            "positions": positions,
            "readings": readings,
            "wall_s": capture_s,
            "printed": captured.strip().splitlines()[-1],
        },
        "calibration": {
            "grade": report.get("grade"),
            "map_vs_truth": _map_vs_truth_mm(cal / "ceiling.csv", scene),
        },
        "tracks": [],
    }
    print("3/3 track live through the simulated controller, on each map")
    for seed in track_seeds:
        ref = _reference_csv(scene, seed, work / f"reference_sim{seed}.csv")
        for method in methods:
            row = {"seed": seed, "method": method}
            for name, csv in (("calibrated", cal / "ceiling.csv"), ("reference", ref)):
                out = work / f"track_{method}_{seed}_{name}"
                _hiball(
                    "track",
                    "--device",
                    f"sim:{seed}",
                    "--scene",
                    scene,
                    "--ceiling",
                    csv,
                    "--method",
                    method,
                    "--sim-clock",
                    "virtual",
                    "--duration",
                    duration_s,
                    "--osc",
                    "off",
                    "-o",
                    out,
                )
                s = json.loads((out / "summary.json").read_text())
                row[name] = {
                    **s["errors_vs_rig_truth"],
                    "sightings": s["sightings"],
                    "gaps": s["gaps"],
                }
            row["cost_of_the_map"] = (
                row["calibrated"]["rms_pos_mm"] / row["reference"]["rms_pos_mm"]
            )
            result["tracks"].append(row)
            c, r = row["calibrated"], row["reference"]
            print(
                f"    seed {seed} {method:5}: calibrated map {c['rms_pos_mm']:.3f} mm / "
                f"{c['rms_rot_deg']:.4f} deg, reference map {r['rms_pos_mm']:.3f} mm / "
                f"{r['rms_rot_deg']:.4f} deg: cost x{row['cost_of_the_map']:.3f}"
            )
    return result


def plot(res: dict, path: Path) -> None:
    """Bars: RMS position error of each live run, calibrated map beside reference map."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = res["tracks"]
    x = np.arange(len(rows))
    cal = [r["calibrated"]["rms_pos_mm"] for r in rows]
    ref = [r["reference"]["rms_pos_mm"] for r in rows]
    fig, ax = plt.subplots(figsize=(1.2 * len(rows) + 3, 3.6))
    ax.bar(x - 0.2, cal, 0.4, label="calibrated map (hiball capture + calibrate)")
    ax.bar(x + 0.2, ref, 0.4, label="truth-reference map (true + 0.05 mm)")
    for i, r in enumerate(rows):
        ax.text(i, max(cal[i], ref[i]) * 1.02, f"x{r['cost_of_the_map']:.3f}", ha="center")
    ax.set_xticks(x, [f"{r['method']}\nseed {r['seed']}" for r in rows])
    ax.set_ylabel("live track, RMS position error (mm)")
    m = res["calibration"]["map_vs_truth"]
    ax.set_title(
        f"live through the simulated device, {Path(res['scene']).name} world; map vs truth "
        f"{m['raw_rms_mm']:.3f} mm RMS",
        fontsize=9,
    )
    ax.set_ylim(0, max(cal + ref) * 1.5)
    ax.legend(fontsize=7, loc="upper center", ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default=str(ROOT / "datasets" / "demo"))
    ap.add_argument("--capture-seed", type=int, default=31)
    ap.add_argument("--track-seeds", default="41,42,43")
    ap.add_argument("--duration", type=float, default=20.0, help="s of live tracking per run")
    ap.add_argument("--positions", type=int, default=22)
    ap.add_argument("--readings", type=int, default=100)
    ap.add_argument("--methods", default="isam2,scaat")
    ap.add_argument("--keep", type=Path, help="keep the outputs here (default: a temporary dir)")
    ap.add_argument("--json", type=Path, help="write every figure here")
    ap.add_argument("--plot", type=Path, help="draw the figures into this PNG")
    args = ap.parse_args()
    seeds = tuple(int(s) for s in args.track_seeds.split(","))
    start = time.perf_counter()
    load = os.getloadavg()
    with contextlib.ExitStack() as stack:
        work = args.keep or Path(stack.enter_context(tempfile.TemporaryDirectory()))
        res = run_chain(
            work,
            args.scene,
            args.capture_seed,
            seeds,
            args.duration,
            args.positions,
            args.readings,
            tuple(args.methods.split(",")),
        )
    res["wall_s"] = time.perf_counter() - start
    res["load"] = [load, os.getloadavg()]
    m = res["calibration"]["map_vs_truth"]
    print(
        f"\nscene {res['scene']}; capture {res['capture']['printed']}\n"
        f"map: grade {res['calibration']['grade']}, vs truth RMS {m['raw_rms_mm']:.3f} mm raw "
        f"(max {m['raw_max_mm']:.3f}), {m['aligned_rms_mm']:.3f} mm after rigid alignment"
    )
    print(f"{'seed':>4} {'method':6} {'calibrated mm':>13} {'reference mm':>12} {'cost':>6}")
    for row in res["tracks"]:
        print(
            f"{row['seed']:4} {row['method']:6} {row['calibrated']['rms_pos_mm']:13.3f} "
            f"{row['reference']['rms_pos_mm']:12.3f} {row['cost_of_the_map']:6.3f}"
        )
    for method in {r["method"] for r in res["tracks"]}:
        costs = [r["cost_of_the_map"] for r in res["tracks"] if r["method"] == method]
        print(f"{method}: cost of the map, mean over seeds x{np.mean(costs):.3f}")
    if args.json:
        args.json.write_text(json.dumps(res, indent=1) + "\n")
    if args.plot:
        plot(res, args.plot)
    return 0


if __name__ == "__main__":
    sys.exit(main())
