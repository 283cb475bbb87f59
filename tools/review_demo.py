"""Review demo: a calibration with injected gross outliers, and whether the review shows them
first (docs/review.md).

Takes a campaign (default: the shipped ``datasets/demo``), injects, with a fixed seed,
``--outliers`` gross single-sighting outliers (30 to 60 sigma on u and v) and one bad LED (every
sighting of it off by 10 sigma in a random direction, a reflection-like fault), calibrates with
the default options, builds the review and checks that the injected sightings are the first
items of the worst-sightings list and the affected LEDs the first of the worst-LEDs list. Writes
the review's PNG plots (the ones ``hiball calibrate`` writes) into ``--out`` (default
``docs/review``) and, with ``--rrd FILE``, the rerun recording. Exit 0 when the injected items
come first, 1 otherwise.

    python tools/review_demo.py [--dataset datasets/demo] [--out docs/review] [--rrd FILE]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

from hiball_graph.calibration.metrics import per_view_rms
from hiball_graph.calibration.problem import campaign_from_dataset
from hiball_graph.calibration.review import review
from hiball_graph.calibration.solve import calibrate
from hiball_graph.dataset import load_dataset, resolve_dataset
from hiball_graph.viz import calibration as vc


def inject(data, n_outliers: int, seed: int):
    """(data with faults, injected sighting indices, the bad LED id)."""
    rng = np.random.default_rng(seed)
    uv = data.uv.copy()
    bad_led = int(rng.choice(np.unique(data.led_id)))
    of_led = np.flatnonzero(data.led_id == bad_led)
    direction = rng.normal(size=(len(of_led), 2))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    uv[of_led] += 10.0 * data.sigma[of_led] * direction
    candidates = np.flatnonzero(data.led_id != bad_led)
    picked = rng.choice(candidates, size=n_outliers, replace=False)
    size = rng.uniform(30, 60, size=(n_outliers, 1)) * rng.choice([-1.0, 1.0], (n_outliers, 2))
    uv[picked] += size * data.sigma[picked]
    return dataclasses.replace(data, uv=uv), picked, bad_led


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dataset", default="datasets/demo")
    p.add_argument("--out", default="docs/review", help="directory for the PNG plots")
    p.add_argument("--rrd", help="also write the rerun recording to this file")
    p.add_argument("--outliers", type=int, default=5)
    p.add_argument("--seed", type=int, default=11)
    args = p.parse_args(argv)

    mdir, _ = resolve_dataset(args.dataset, None)
    data = campaign_from_dataset(load_dataset(mdir, expected_kind=("campaign", "validation")))
    data, picked, bad_led = inject(data, args.outliers, args.seed)
    result = calibrate(data)
    rv = review(data, result)
    worst = rv.worst_sightings(args.outliers)
    out_leds = {int(j) for j in data.led_id[picked]} | {bad_led}
    worst_leds = rv.worst_leds(len(out_leds))
    print(f"{data.source}: {data.n_sightings} sightings, {data.n_leds} LEDs")
    print(
        f"injected sightings: {sorted(data.sighting_ids[picked].tolist())}; bad LED {bad_led} "
        f"({int(np.sum(data.led_id == bad_led))} sightings off by 10 sigma)"
    )
    print(f"rejected by the calibration: {result.summary.n_removed}")
    print("worst sightings (rank, sighting, LED, pose, view, |w| sigma, status):")
    for r, k in enumerate(rv.worst_sightings(args.outliers + 3)):
        status = "used" if rv.used[k] else f"rejected ({rv.reason[k]})"
        mark = " <- injected" if k in picked else ""
        print(
            f"  {r + 1:2d} s{data.sighting_ids[k]} L{data.led_id[k]} "
            f"P{data.pose_ids[data.pose_index[k]]} V{data.view[k]} {rv.norm[k]:7.1f}  "
            f"{status}{mark}"
        )
    print("worst LEDs (rank, LED, RMS of all its sightings, sightings, rejected):")
    for r, j in enumerate(rv.worst_leds(len(out_leds) + 3)):
        mark = (
            " <- bad LED"
            if j == bad_led
            else (" <- has an injected sighting" if j in out_leds else "")
        )
        print(
            f"  {r + 1:2d} L{j} {rv.led_rms_all[j]:6.2f}  {rv.led_n[j] + rv.led_rejected[j]} "
            f"{rv.led_rejected[j]}{mark}"
        )

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    d = data
    vc.plot_residual_review(
        rv, result.leds, d.pose_index, d.led_id, d.sighting_ids, out / "residual_review.png"
    )
    vc.plot_residual_histogram(rv, out / "residual_histogram.png")
    views = per_view_rms(d, np.nan_to_num(result.residuals), result.used)
    vc.plot_per_view_rms(rv, [x["rms_urad"] for x in views], out / "per_view_rms.png")
    vc.plot_per_pose_rms(rv, d.bar_position, out / "per_pose_rms.png")
    vc.plot_led_sigma_map(result.leds, result.led_sigma, result.led_seen, out / "led_sigma_z.png")
    vc.plot_cost([(r.solve_pass, r.iteration, r.error) for r in result.history], out / "cost.png")
    (out / "worst.md").write_text(vc.review_markdown(d, result, rv, 10))
    if args.rrd:
        vc.write_rrd(args.rrd, d, result, rv)
    print(f"wrote {out}/*.png, worst.md" + (f", {args.rrd}" if args.rrd else ""))
    ok_s = set(worst.tolist()) == set(picked.tolist())
    ok_l = set(worst_leds.tolist()) == out_leds
    print(f"injected sightings first: {ok_s}; affected LEDs first: {ok_l}")
    return 0 if ok_s and ok_l else 1


if __name__ == "__main__":
    sys.exit(main())
