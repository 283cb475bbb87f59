"""Benchmark: footprint search (thesis §4.3) vs brute force for "which LEDs does each view see".

Ceiling: the default 35 x 10-strip layout (2,800 LEDs), each LED displaced uniformly within
+-12 mm per axis. Poses (world_from_head, W = ceiling frame, z up): the thesis's validation set
(§4.3.1), 1.2-1.8 m below the ceiling, >= 1 m from the edges, tilt <= 30 deg, random yaw.
Prints the time per pose of both methods (batched and one pose at a time), their ratio, whether
the two sets agree, and the distribution of LED-view pairs and of distinct LEDs per pose.

    .venv/bin/python tools/bench_visibility.py [--poses 1000] [--seed 0] [--perturbed-head]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from hiball_graph.ceiling import CeilingLayout, nominal_map
from hiball_graph.geometry import rot_z, so3_exp
from hiball_graph.head import HeadGeometry, model_from_geometry, nominal_geometry, nominal_head
from hiball_graph.visibility import (
    brute_force_sightings,
    build_index,
    visible_sightings,
    visible_sightings_batch,
)


def _poses(n: int, layout: CeilingLayout, rng: np.random.Generator):
    ex, ey = layout.extent_m()
    t = np.stack(
        [rng.uniform(1.0, ex - 1.0, n), rng.uniform(1.0, ey - 1.0, n), -rng.uniform(1.2, 1.8, n)],
        axis=1,
    )
    az = rng.uniform(0, 2 * np.pi, n)
    tilt = np.radians(rng.uniform(0, 30, n))
    axis = np.stack([np.cos(az), np.sin(az), np.zeros(n)], axis=1)
    R = so3_exp(axis * tilt[:, None]) @ np.array([rot_z(y) for y in rng.uniform(0, 2 * np.pi, n)])
    return R, t


def _dist(name: str, x: np.ndarray) -> str:
    return (
        f"{name:<28s} min {x.min():5.0f}  median {np.median(x):6.1f}  mean {x.mean():6.1f}"
        f"  max {x.max():5.0f}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--perturbed-head", action="store_true")
    args = ap.parse_args()

    rng = np.random.default_rng(args.seed)
    layout = CeilingLayout()
    leds = nominal_map(layout) + rng.uniform(-0.012, 0.012, (layout.n_leds, 3))
    model = nominal_head()
    if args.perturbed_head:
        g = nominal_geometry()
        model = model_from_geometry(
            HeadGeometry(
                g.lens_centres + 3e-4 * rng.standard_normal((6, 3)),
                g.sensor_centres + 3e-4 * rng.standard_normal((6, 3)),
                g.sensor_u_axes + 7e-5 * rng.standard_normal((6, 3)),
                g.sensor_v_axes + 7e-5 * rng.standard_normal((6, 3)),
            )
        )
    R, t = _poses(args.poses, layout, rng)
    P = len(R)
    print(f"{P} poses, {layout.n_leds} LEDs, 26 views; head: {model.description}")

    index = build_index(leds, layout)
    visible_sightings_batch(model, R[:8], t[:8], leds, layout, index=index)  # warm-up

    t0 = time.perf_counter()
    fast = visible_sightings_batch(model, R, t, leds, layout, index=index)
    t_batch = time.perf_counter() - t0

    t0 = time.perf_counter()
    for i in range(P):
        visible_sightings(model, R[i], t[i], leds, layout, index=index)
    t_single = time.perf_counter() - t0

    t0 = time.perf_counter()
    ref = brute_force_sightings(model, R, t, leds)
    t_brute = time.perf_counter() - t0

    same = fast.pairs() == ref.pairs()
    uv_err = np.max(np.abs(fast.uv - ref.uv)) if same and len(ref) else float("nan")
    print(f"fast, batched        {1e3 * t_batch / P:8.3f} ms/pose  ({t_batch:.3f} s)")
    print(f"fast, one pose/call  {1e3 * t_single / P:8.3f} ms/pose  ({t_single:.3f} s)")
    print(f"brute force          {1e3 * t_brute / P:8.3f} ms/pose  ({t_brute:.3f} s)")
    print(f"speed-up: batched x{t_brute / t_batch:.0f}, one pose/call x{t_brute / t_single:.0f}")
    print(f"same (pose, LED, view) set as brute force: {same}; max |uv difference| {uv_err:.1e}")
    pairs = np.bincount(fast.pose_index, minlength=P)
    key = np.unique(fast.pose_index * (layout.n_leds + 1) + fast.led_ids)
    distinct = np.bincount(key // (layout.n_leds + 1), minlength=P)
    print(_dist("LED-view pairs per pose", pairs))
    print(_dist("distinct LEDs per pose", distinct))
    print(
        _dist(
            "views seeing >= 1 LED",
            np.array([len(np.unique(fast.views[fast.pose_index == i])) for i in range(P)]),
        )
    )
    per_view = np.bincount(fast.views, minlength=26) / P
    print("mean LEDs per pose by view:", " ".join(f"{x:.1f}" for x in per_view))


if __name__ == "__main__":
    main()
