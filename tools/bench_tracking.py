"""Benchmark both trackers on the same simulated stream (SPEC §5 targets).

    .venv/bin/python tools/bench_tracking.py [--duration 60] [--rate 2000] [--seed 1]

Simulates one stream (truth first, then noise; ``hiball_graph.simulate.trajectory``), runs SCAAT
and iSAM2 on it in this process, one after the other, single-threaded, and prints a side-by-side
table: throughput (sightings/s; target iSAM2 >= 2,000 and real-time factor >= 1, SCAAT >= 20,000),
latency per sighting p50/p95/p99/max (goal p99 <= 1 ms), resident memory at start and end,
RMS / max position (mm) and orientation (deg) errors vs truth after 0.5 s (iSAM2 must be at or
below SCAAT). ``--json PATH`` also writes the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--rate", type=float, default=2000.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--q-v", type=float, default=1.0)
    ap.add_argument("--q-omega", type=float, default=5.0)
    ap.add_argument("--sightings-per-state", type=int, default=4)
    ap.add_argument("--lag", type=float, default=0.05)
    ap.add_argument("--json", help="write the figures to this JSON file")
    args = ap.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")

    from hiball_graph.simulate.trajectory import TrajectoryOptions, simulate_trajectory
    from hiball_graph.tracking.common import LedMap, iter_sightings
    from hiball_graph.tracking.evaluate import TruthTrajectory
    from hiball_graph.tracking.pipeline import make_tracker, summarize_run
    from hiball_graph.tracking.runner import run_tracker

    print(
        f"simulating {args.duration:g} s at {args.rate:g} sightings/s (seed {args.seed}) ...",
        flush=True,
    )
    sim = simulate_trajectory(
        TrajectoryOptions(duration_s=args.duration, rate_hz=args.rate, seed=args.seed),
        progress=sys.stderr.isatty(),
    )
    R, p, v, _ = sim.truth_samples()
    truth = TruthTrajectory(sim.truth_t, R, p, v)
    leds = LedMap(sim.calibrated_map, sim.calibrated_sigma)
    s = sim.stream
    common = {"q_v": args.q_v, "q_omega": args.q_omega}
    configs = {
        "scaat": common,
        "isam2": {**common, "sightings_per_state": args.sightings_per_state, "lag_s": args.lag},
    }
    res = {}
    for method, opts in configs.items():
        print(f"running {method} ...", flush=True)
        tracker = make_tracker(method, sim.head_model, leds, **opts)
        run = run_tracker(
            tracker,
            iter_sightings(s.t, s.led_id, s.view, s.uv, s.sigma),
            progress=sys.stderr.isatty(),
            total=len(s),
        )
        summ, _ = summarize_run(run, args.duration, truth)
        summ["tracker"] = dict(tracker.summary().__dict__)
        res[method] = summ

    rows = [
        ("throughput (sightings/s)", lambda r: f"{r['throughput_sightings_per_s']:.0f}"),
        ("real-time factor", lambda r: f"{r['real_time_factor']:.2f}"),
        ("latency p50 (ms)", lambda r: f"{r['latency']['p50_ms']:.3f}"),
        ("latency p95 (ms)", lambda r: f"{r['latency']['p95_ms']:.3f}"),
        ("latency p99 (ms)", lambda r: f"{r['latency']['p99_ms']:.3f}"),
        ("latency max (ms)", lambda r: f"{r['latency']['max_ms']:.2f}"),
        ("memory start (MB)", lambda r: f"{r['memory_mb']['start']:.0f}"),
        ("memory end (MB)", lambda r: f"{r['memory_mb']['end']:.0f}"),
        ("RMS position (mm)", lambda r: f"{r['errors_vs_truth']['rms_pos_mm']:.3f}"),
        ("max position (mm)", lambda r: f"{r['errors_vs_truth']['max_pos_mm']:.3f}"),
        ("RMS orientation (deg)", lambda r: f"{r['errors_vs_truth']['rms_rot_deg']:.4f}"),
        ("max orientation (deg)", lambda r: f"{r['errors_vs_truth']['max_rot_deg']:.4f}"),
        ("gated sightings", lambda r: f"{r['tracker']['gated']}"),
        ("initializations", lambda r: f"{r['tracker']['initializations']}"),
    ]
    print(f"\n{len(s)} sightings, {args.duration:g} s, seed {args.seed}")
    print(f"{'':28s}{'SCAAT':>14s}{'iSAM2':>14s}")
    for name, f in rows:
        print(f"{name:28s}{f(res['scaat']):>14s}{f(res['isam2']):>14s}")
    ok = (
        res["isam2"]["errors_vs_truth"]["rms_pos_mm"]
        <= res["scaat"]["errors_vs_truth"]["rms_pos_mm"] * 1.0 + 1e-9
    )
    print(f"\niSAM2 position RMS at or below SCAAT: {'yes' if ok else 'no'}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(res, fh, indent=2, default=float)
    _ = np
    return 0


if __name__ == "__main__":
    sys.exit(main())
