"""Benchmark: simulate a thesis-scale campaign (2,800 LEDs, 27 bar positions x 16 poses, 100 DLD
readings averaged per sighting) and report the time per stage and the LEDs-per-pose distribution.

Target (issue 2): under 20 s on the project's 2-core machine. Run: ``.venv/bin/python
tools/bench_simulate.py [--positions 27] [--seed 0] [--write DIR]``.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np

from hiball_graph.ceiling import CeilingLayout
from hiball_graph.simulate.static import (
    StaticOptions,
    expected_leds_per_pose,
    simulate_static,
    write_static_datasets,
)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--positions", type=int, default=27, choices=(14, 22, 27))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--write", help="also write the datasets to this directory (timed)")
    args = parser.parse_args()

    stages: list[tuple[str, float]] = []
    start = time.perf_counter()

    def progress(step: str) -> None:
        stages.append((step, time.perf_counter()))

    options = StaticOptions(layout=CeilingLayout(), n_bar_positions=args.positions, seed=args.seed)
    sim = simulate_static(options, progress)
    t_sim = time.perf_counter() - start
    out = args.write or tempfile.mkdtemp(prefix="bench-sim-") + "/campaign"
    t0 = time.perf_counter()
    write_static_datasets(sim, out, f"bench-seed{args.seed}", overwrite=True)
    t_write = time.perf_counter() - t0

    print(f"campaign: {options.layout.n_leds} LEDs, {args.positions} bar positions x 16 poses")
    ends = [t for _, t in stages[1:]] + [start + t_sim]
    for (step, t_begin), t_end in zip(stages, ends, strict=True):
        print(f"  {t_end - t_begin:6.2f} s  {step}")
    print(f"simulation total: {t_sim:.2f} s (target < 20 s); writing: {t_write:.2f} s -> {out}")
    per_pose = expected_leds_per_pose(sim)
    pairs = np.bincount(sim.sighting_pose, minlength=len(sim.true_t))
    q = [0, 5, 25, 50, 75, 95, 100]
    print(f"sightings: {len(sim.uv)} (LEPD rejected {sim.dropped_sightings})")
    print(
        "distinct LEDs per pose  p0/p5/p25/p50/p75/p95/p100:",
        np.percentile(per_pose, q).astype(int),
    )
    print(
        "LED-view pairs per pose p0/p5/p25/p50/p75/p95/p100:", np.percentile(pairs, q).astype(int)
    )
    print(f"mean distinct LEDs per pose {per_pose.mean():.1f} (the thesis saw about 150)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
