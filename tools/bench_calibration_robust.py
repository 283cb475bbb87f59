"""Calibration on data the product did not simulate: reflections, a wrong head, both designs.

    .venv/bin/python tools/bench_calibration_robust.py --seeds 101 102 103 [--json out.json]
        [--set sigma_uv=2e-4 ...]   (override simulator settings for every seed)

Worlds come from ``tools/independent_world.py`` (its own ceiling with strips displaced and
turned and a sagging ceiling, its own imperfect bar with station positions off their nominal
spacing and play, its own noise, initial poses resected on the nominal map; 2,800 LEDs, 22 bar
positions). For every seed (and the variant of the conditions that goes with it, see
``VARIANTS``) it runs, with the default options of ``calibrate`` (tolerances and thresholds
untouched):

- ``clean`` and ``reflections`` (1 % of the sightings doubled by a reflection: the LED being
  lit, at a random (u, v) in the view's usable square): no crash; LED RMS (world frame, seen
  LEDs), bar metric (in-sample, max) and 1000 validation poses solved on the map (max, no
  alignment) within 10 % of the clean run; outliers removed >= 99 %, inliers <= 0.1 %;
- ``wrong head`` (the user has the head's design model, the true head is machined): "not
  usable", and the map that would be written either absent (no map without --force) or with
  fewer than 50 % of its LEDs outside 3 sigma;
- ``planned``: the planner's 22 positions instead of the thesis's cross and diagonals;
- ``thesis frame``: the clean campaign in the thesis's frame (LED 0, first row and column),
  for comparison with the default nominal-fit frame;
- ``positions14``: the thesis's 14-position cross only (poorly covered corners), its validation
  solved four ways: per-axis or full 3 x 3 shape covariance, every LED or only those seen from
  at least 3 campaign poses (``hiball validate``'s default: full, >= 3).

Validation poses max <= 0.25 mm in the world frame without alignment (both designs, default
frame); the grade: A reached on the clean worlds (a real, imperfect bar), never A when the
validation poses exceed 0.5 mm; LEDs inside 3 sigma on all three axes at once (shape and
world). Seeds 0-2 were used while developing; report others.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from independent_world import WorldOptions, make_world

from hiball_graph.calibration.evaluation import compare_to_truth, frame_of_truth
from hiball_graph.calibration.optimize import CalibrationFailed
from hiball_graph.calibration.report import grade
from hiball_graph.calibration.solve import CalibrationOptions, calibrate
from hiball_graph.validation import Sightings, pose_errors, solve_poses

# conditions per seed (cycled): ceiling sag, bar station errors and play, head depth
VARIANTS = (
    {"sag_m": 0.003, "bar_length_sigma_m": 0.01e-3, "bar_play_m": 0.03e-3},
    {"sag_m": 0.006, "bar_length_sigma_m": 0.02e-3, "bar_play_m": 0.04e-3, "depth_m": 1.45},
    {
        "sag_m": 0.0,
        "bar_length_sigma_m": 0.005e-3,
        "bar_play_m": 0.02e-3,
        "strip_shift_sigma_m": 0.005,
    },
)


def _inside(err: np.ndarray, cov: np.ndarray) -> float:
    sig = np.sqrt(np.maximum(np.einsum("nii->ni", cov), 0))
    return float(np.mean(np.all(np.abs(err) < 3 * sig, axis=1)))


def run_case(world, options: CalibrationOptions, weightings: bool = False) -> dict:
    d = world.data
    t0 = time.perf_counter()
    try:
        r = calibrate(d, options)
    except CalibrationFailed as exc:
        return {"failed": str(exc), "seconds": time.perf_counter() - t0}
    except Exception as exc:  # a crash is a finding, not the end of the benchmark
        return {"crashed": f"{type(exc).__name__}: {exc}", "seconds": time.perf_counter() - t0}
    dt = time.perf_counter() - t0
    A, b = frame_of_truth(options.frame, world.true_leds, d)
    true = world.true_leds @ A.T + b
    cmp = compare_to_truth(r, d, {"leds": world.true_leds})
    seen = r.led_seen
    err = r.leds - true
    out = {
        "seconds": dt,
        "usable": r.summary.usable,
        "reasons": list(r.summary.reasons),
        "grade": grade(r)[0],
        "led_rms_mm": cmp["leds_ceiling_frame"]["rms_mm"],
        "led_rms_mm_3poses": float(
            1e3 * np.sqrt(np.mean(np.sum(err[r.led_n_poses >= 3] ** 2, axis=1)))
        ),
        "shape_rms_mm": cmp["leds_shape"]["rms_mm"],
        "inside_3sigma_world": _inside(err[seen], r.led_cov[seen]),
        "inside_3sigma_shape": cmp["leds_shape"]["fraction_inside_3sigma_all_axes"],
        "bar_max_mm": None if r.summary.bar_max_m is None else 1e3 * r.summary.bar_max_m,
        "bar_unexplained_mm": None if r.bar_evidence is None else 1e3 * r.bar_evidence.excess_rms_m,
        "scale": r.scale,
        "scale_applied": r.summary.bar_scale_applied,
        "removed": int((~r.used).sum()),
        "outliers_removed": int((~r.used & world.reflection).sum()),
        "outliers": int(world.reflection.sum()),
        "inliers_removed": int((~r.used & ~world.reflection).sum()),
        "inliers": int((~world.reflection).sum()),
        "predicted_max_mm": None
        if r.prediction is None
        else {
            "median": 1e3 * r.prediction.position_max(0.5),
            "p95": 1e3 * r.prediction.position_max(0.95),
        },
    }
    # the map that `hiball calibrate` would write (usable, else nothing without --force)
    out["map_written"] = bool(r.summary.usable)
    out["outside_3sigma_if_written"] = 1 - out["inside_3sigma_world"]
    vs = world.val_sightings
    S = Sightings(vs["pose_id"], vs["led_id"], vs["view"], vs["uv"], vs["sigma"])
    shape = np.where(np.isfinite(r.led_cov_shape), r.led_cov_shape, r.led_cov)
    sp = solve_poses(
        d.head,
        S,
        np.arange(d.n_leds),
        r.leds,
        np.arange(len(world.val_t)),
        map_cov=shape,
        led_n_poses=r.led_n_poses,
        min_led_poses=3,
    )
    ok = sp.converged
    vR, vt = A @ world.val_R, world.val_t @ A.T + b
    e = pose_errors(sp.R[ok], sp.t[ok], vR[ok], vt[ok])
    out["validation"] = {
        "n": int(ok.sum()),
        "max_mm": 1e3 * e.position["max"],
        "rms_mm": 1e3 * e.position["rms"],
        "rot_max_deg": float(np.degrees(e.orientation["max"])),
    }
    if weightings:  # the validation's choices side by side (hiball validate's default last)
        out["validation_weighting"] = {}
        choices = {
            "per-axis shape sigma, every LED": {"map_sigma": r.led_sigma_shape},
            "full shape covariance, every LED": {"map_cov": shape},
            "per-axis shape sigma, LEDs seen from >= 3 poses": {
                "map_sigma": r.led_sigma_shape,
                "led_n_poses": r.led_n_poses,
                "min_led_poses": 3,
            },
            "full shape covariance, LEDs seen from >= 3 poses (default)": {
                "map_cov": shape,
                "led_n_poses": r.led_n_poses,
                "min_led_poses": 3,
            },
        }
        for label, kw in choices.items():
            sp = solve_poses(
                d.head, S, np.arange(d.n_leds), r.leds, np.arange(len(world.val_t)), **kw
            )
            ok = sp.converged
            e = pose_errors(sp.R[ok], sp.t[ok], vR[ok], vt[ok])
            out["validation_weighting"][label] = {
                "max_mm": 1e3 * e.position["max"],
                "rms_mm": 1e3 * e.position["rms"],
            }
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[101, 102, 103])
    ap.add_argument(
        "--cases",
        nargs="+",
        default=["clean", "reflections", "wrong_head", "planned", "thesis_frame", "positions14"],
    )
    ap.add_argument(
        "--set",
        nargs="+",
        default=[],
        metavar="FIELD=VALUE",
        help="override simulator settings (WorldOptions fields, floats), e.g. sigma_uv=2e-4",
    )
    ap.add_argument("--json", help="write every figure here")
    args = ap.parse_args(argv)
    overrides = {}
    for item in args.set:
        key, _, value = item.partition("=")
        if key not in WorldOptions.__dataclass_fields__ or not value:
            ap.error(f"--set {item!r}: not a WorldOptions field=value")
        overrides[key] = float(value)
    rows: dict = {}
    for k, seed in enumerate(args.seeds):
        var = {**VARIANTS[k % len(VARIANTS)], **overrides}
        base = WorldOptions(seed=seed, **var)
        cases = {
            "clean": (base, CalibrationOptions()),
            "reflections": (base.with_(reflections=0.01), CalibrationOptions()),
            "wrong_head": (base.with_(head="wrong"), CalibrationOptions()),
            "planned": (base.with_(design="planned"), CalibrationOptions()),
            "thesis_frame": (base, CalibrationOptions(frame="thesis")),
            "positions14": (base.with_(n_positions=14), CalibrationOptions()),
        }
        rows[seed] = {"variant": var}
        worlds: dict = {}
        for name in args.cases:
            wo, opts = cases[name]
            if wo not in worlds:
                worlds[wo] = make_world(wo)
            res = run_case(worlds[wo], opts, weightings=name == "positions14")
            rows[seed][name] = res
            brief = {
                k2: (round(v, 4) if isinstance(v, float) else v)
                for k2, v in res.items()
                if k2
                in (
                    "usable",
                    "grade",
                    "led_rms_mm",
                    "bar_max_mm",
                    "validation",
                    "failed",
                    "crashed",
                    "seconds",
                )
            }
            print(f"seed {seed} {name}: {brief}", flush=True)
    print()
    print(summary_text(rows))
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1, default=float) + "\n")
    return 0


def _within(a: float, b: float, tol: float = 0.10) -> bool:
    return a <= b * (1 + tol)


def summary_text(rows: dict) -> str:
    lines = [
        "| seed | case | usable | grade | LED RMS mm | bar max mm | val max mm | val RMS mm | inside 3σ shape / world | s |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for seed, cases in rows.items():
        for name, r in cases.items():
            if name == "variant":
                continue
            if "failed" in r or "crashed" in r:
                lines.append(f"| {seed} | {name} | {r.get('failed') or r.get('crashed')} |")
                continue
            v = r["validation"]
            lines.append(
                f"| {seed} | {name} | {r['usable']} | {r['grade']} | {r['led_rms_mm']:.3f} | "
                f"{r['bar_max_mm']:.3f} | {v['max_mm']:.3f} | {v['rms_mm']:.3f} | "
                f"{100 * r['inside_3sigma_shape']:.2f} / {100 * r['inside_3sigma_world']:.2f} % | "
                f"{r['seconds']:.0f} |"
            )
    lines.append("")
    lines.append("targets:")
    for seed, c in rows.items():
        if "clean" in c and "reflections" in c and "validation" in c["reflections"]:
            a, b = c["reflections"], c["clean"]
            ok = (
                _within(a["led_rms_mm"], b["led_rms_mm"])
                and _within(a["bar_max_mm"], b["bar_max_mm"])
                and _within(a["validation"]["max_mm"], b["validation"]["max_mm"])
            )
            out_frac = a["outliers_removed"] / max(a["outliers"], 1)
            in_frac = a["inliers_removed"] / a["inliers"]
            lines.append(
                f"  seed {seed} reflections: within 10 % of clean {ok} (LED RMS "
                f"{a['led_rms_mm']:.3f}/{b['led_rms_mm']:.3f}, bar {a['bar_max_mm']:.3f}/"
                f"{b['bar_max_mm']:.3f}, val {a['validation']['max_mm']:.3f}/"
                f"{b['validation']['max_mm']:.3f} mm); outliers removed {100 * out_frac:.1f} % "
                f"(>= 99), inliers removed {100 * in_frac:.3f} % (<= 0.1)"
            )
        if "wrong_head" in c and "usable" in c["wrong_head"]:
            w = c["wrong_head"]
            lines.append(
                f"  seed {seed} wrong head: usable {w['usable']} (target False); map written "
                f"{w['map_written']}; LED RMS {w['led_rms_mm']:.1f} mm; outside 3 sigma if it "
                f"were written {100 * w['outside_3sigma_if_written']:.1f} %"
            )
        if "positions14" in c and "validation_weighting" in c["positions14"]:
            for label, v in c["positions14"]["validation_weighting"].items():
                lines.append(
                    f"  seed {seed} 14 positions, validation with {label}: max "
                    f"{v['max_mm']:.3f} mm, RMS {v['rms_mm']:.3f} mm"
                )
        for name in ("clean", "planned", "thesis_frame", "positions14"):
            if name in c and "validation" in c[name]:
                r = c[name]
                lines.append(
                    f"  seed {seed} {name}: validation max {r['validation']['max_mm']:.3f} mm "
                    f"(<= 0.25 in the default frame); grade {r['grade']}"
                    + (
                        " (A with poses > 0.5 mm!)"
                        if r["grade"] == "A" and r["validation"]["max_mm"] > 0.5
                        else ""
                    )
                )
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
