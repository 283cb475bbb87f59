"""Benchmark of the models beyond the thesis: LEDs that are not points, and the head refined
with the ceiling (docs/led_model.md, docs/head_refinement.md). Side by side in one run.

Part A, non-point LEDs (thesis scale by default: 2,800 LEDs, 22 bar positions, 1000 random
validation poses under the same ceiling): point LEDs calibrated with point LEDs (the baseline),
LEDs with k = --led-k calibrated as points (today's calibration) and with ``--led-model
shared``, and point LEDs calibrated with the shared model (what turning the model on costs):
as the CLI does it (the model kept only when its likelihood ratio fires, else the point map) and
with the fit kept (``--keep-led-model``). Reported: the calibration's own bar metric (max, RMS),
the validation poses' position error (max, RMS; raw, and after the rigid alignment of the map
onto the truth), orientation error (max, RMS; also with its constant part removed, and that
part), the coefficient (fitted, and whether the map keeps it), the tests.

Part B, false alarms: --far-seeds small point-LED campaigns (--far-rows x --far-strips, 14
positions), each calibrated with point LEDs (score test) and with the shared model (likelihood
ratio): how often each test fires at its level.

Part C, the head: a goniometer campaign (--gonio-step) and ``calibrate_intrinsics`` give the
goniometer head; the true head then changes (--lens-shift, --rotation; random directions, rigid
part removed, ``simulate.head_change``) and a bar campaign and a validation set are simulated
through it (the goniometer's true head and distortion). Calibrated with: the goniometer head
with the true change applied (the reference: what a perfect correction gives), the stale
goniometer head, and ``--refine-head`` from the goniometer head. Reported: recovery of every
parameter against its posterior sigma, the validation figures with each head, the tests, and the
joint problem's run time (wall and CPU). The same without a change: nothing significant.
With ``--previous-first-pass`` the changed head is also refined as before the run-time fix (a
30-iteration point-LED warm start, the first joint pass with the Cauchy kernel): its run time
side by side, and how far its solution is from the default path's (head change over its sigma,
LEDs, final cost, used sightings).

Seeds: development used 3-5, 21, 22, 31, 32 (campaigns) and 103, 105, 5 (head changes); the
defaults here (11, change seed 11, false-alarm seeds 201..) were not used while tuning; the
figures in the docs are from seeds 11-13 and false-alarm seeds 201-220 and 301-320.

Run: ``.venv/bin/python tools/bench_beyond.py [--part A B C] [--json out.json]``. Thesis scale
takes ~11 min (all parts) on the 2-core machine when it is otherwise idle, ~18 min when shared.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import scipy.stats as sps
from sim_campaign import campaign_data  # tools/, beside this script

from hiball_graph.calibration.head_refinement import rigid_basis, tangent_change
from hiball_graph.calibration.solve import CalibrationOptions, calibrate
from hiball_graph.ceiling import CeilingLayout
from hiball_graph.compare import align_maps
from hiball_graph.head import model_from_geometry, nominal_head
from hiball_graph.intrinsics.calibrate import (
    GoniometerData,
    IntrinsicsOptions,
    calibrate_intrinsics,
)
from hiball_graph.simulate.goniometer import (
    GoniometerOptions,
    simulate_goniometer,
    write_goniometer_datasets,
)
from hiball_graph.simulate.head_change import HeadChange, changed_head
from hiball_graph.simulate.led_emission import LedEmission
from hiball_graph.simulate.static import StaticOptions, simulate_static
from hiball_graph.validation import Sightings, pose_errors, solve_poses


def say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def validate(val, head, result, true_leds) -> dict:
    """Validation figures of a calibration's map on the random poses of ``val`` (mm, deg)."""
    s = Sightings(val.sighting_pose, val.sighting_led, val.sighting_view, val.uv, val.sem)
    out = {}
    R_al, t_al, _ = align_maps(result.leds, true_leds)
    for label, leds in (("raw", result.leds), ("aligned", result.leds @ R_al.T + t_al)):
        sol = solve_poses(
            head,
            s,
            np.arange(len(leds)),
            leds,
            map_sigma=result.led_sigma_shape,
            map_k=result.led_k,
        )
        ok = sol.converged
        ids = sol.pose_ids[ok]
        pe = pose_errors(sol.R[ok], sol.t[ok], val.true_R[ids], val.true_t[ids])
        pos = 1e3 * np.linalg.norm(pe.position_m, axis=1)
        rot = np.degrees(np.linalg.norm(pe.rotation_rad, axis=1))
        # the constant part of the body-frame rotation error (a rotation of the head's body
        # frame against the truth's: the ceiling cannot see it) and what is left without it
        mean_rot = pe.rotation_rad.mean(axis=0)
        rest = np.degrees(np.linalg.norm(pe.rotation_rad - mean_rot, axis=1))
        out[label] = {
            "pos_max_mm": float(pos.max()),
            "pos_rms_mm": float(np.sqrt(np.mean(pos**2))),
            "rot_max_deg": float(rot.max()),
            "rot_rms_deg": float(np.sqrt(np.mean(rot**2))),
            "rot_mean_urad": [1e6 * float(x) for x in mean_rot],
            "rot_max_demeaned_deg": float(rest.max()),
            "rot_rms_demeaned_deg": float(np.sqrt(np.mean(rest**2))),
            "failed": int((~ok).sum()),
        }
    return out


def summary(result) -> dict:
    s = result.summary
    t = result.led_tests or {}
    score, lr = t.get("score"), t.get("likelihood_ratio")
    return {
        "bar_max_mm": 1e3 * s.bar_max_m,
        "bar_rms_mm": 1e3 * s.bar_rms_m,
        "whitened_rms": s.whitened_rms,
        "removed": s.n_removed,
        "k_mm": None if result.led_k is None else 1e3 * float(np.median(result.led_k)),
        "k_sigma_mm": None
        if result.led_k_sigma is None
        else 1e3 * float(np.nanmedian(result.led_k_sigma)),
        "selection": None if result.led_selection is None else result.led_selection.to_dict(),
        "score": None if score is None else score.to_dict(),
        "likelihood_ratio": None if lr is None else lr.to_dict(),
        "runtime_s": s.runtime_s.get("total"),
        "runtime_stages_s": dict(s.runtime_s),
    }


def timed_calibrate(data, options):
    w0, c0 = time.perf_counter(), time.process_time()
    r = calibrate(data, options)
    return r, time.perf_counter() - w0, time.process_time() - c0


def part_a(args) -> dict:
    layout = CeilingLayout(n_rows=args.rows, strips_per_row=args.strips)
    common = {"layout": layout, "seed": args.seed, "n_bar_positions": args.positions}
    em = LedEmission(args.led_k, args.led_k_spread, args.led_normal)
    say(f"A: simulating (k = {1e3 * args.led_k:g} mm, seed {args.seed})")
    camp_p = simulate_static(StaticOptions(**common))
    camp_k = simulate_static(StaticOptions(emission=em, **common))
    val_p = simulate_static(StaticOptions(kind="validation", n_random_poses=args.poses, **common))
    val_k = simulate_static(
        StaticOptions(kind="validation", n_random_poses=args.poses, emission=em, **common)
    )
    rows = {}
    for name, camp, val, model, select in (
        ("point LEDs, point model", camp_p, val_p, "point", True),
        ("non-point LEDs, point model", camp_k, val_k, "point", True),
        ("non-point LEDs, shared model", camp_k, val_k, "shared", True),
        ("point LEDs, shared model", camp_p, val_p, "shared", True),
        ("point LEDs, shared model kept (--keep-led-model)", camp_p, val_p, "shared", False),
    ):
        say(f"A: {name}")
        options = CalibrationOptions(led_model=model, led_model_select=select)
        r, wall, cpu = timed_calibrate(campaign_data(camp), options)
        rows[name] = {
            **summary(r),
            "validation": validate(val, camp.head_model, r, camp.true_leds),
            "wall_s": wall,
            "cpu_s": cpu,
        }
    base = rows["point LEDs, point model"]

    def ratio(name, *path):
        a, b = rows[name], base
        for p in path:
            a, b = a[p], b[p]
        return a / b

    checks = {}
    for name in list(rows)[1:]:
        checks[name] = {
            "bar_max": ratio(name, "bar_max_mm"),
            "val_pos_max": ratio(name, "validation", "raw", "pos_max_mm"),
            "val_pos_rms": ratio(name, "validation", "raw", "pos_rms_mm"),
            "val_rot_max": ratio(name, "validation", "raw", "rot_max_deg"),
            "val_pos_max_aligned": ratio(name, "validation", "aligned", "pos_max_mm"),
            "val_pos_rms_aligned": ratio(name, "validation", "aligned", "pos_rms_mm"),
            "val_rot_max_aligned": ratio(name, "validation", "aligned", "rot_max_deg"),
            "val_rot_rms_aligned": ratio(name, "validation", "aligned", "rot_rms_deg"),
        }
    return {"rows": rows, "ratios_to_point_baseline": checks}


def part_b(args) -> dict:
    layout = CeilingLayout(n_rows=args.far_rows, strips_per_row=args.far_strips)
    out = {"seeds": [], "score_fires": 0, "lr_fires": 0, "model_kept": 0, "score_z": [], "lr": []}
    out["fitted_k_mm"] = []
    for seed in args.far_seeds:
        say(f"B: false alarms, seed {seed}")
        sim = simulate_static(StaticOptions(layout=layout, seed=seed, n_bar_positions=14))
        data = campaign_data(sim)
        score = calibrate(data).led_tests["score"]
        shared = calibrate(data, CalibrationOptions(led_model="shared"))
        lr = shared.led_tests["likelihood_ratio"]
        out["seeds"].append(seed)
        out["score_fires"] += int(score.fires)
        out["lr_fires"] += int(lr.fires)
        out["model_kept"] += int(shared.led_selection.kept)
        out["fitted_k_mm"].append(shared.led_selection.to_dict()["fitted_k_median_mm"])
        out["score_z"].append(score.z)
        out["lr"].append(lr.statistic)
    n = len(out["seeds"])
    out["n"] = n
    out["alpha"] = CalibrationOptions().led_test_alpha
    z = np.array(out["score_z"])
    lrs = np.array(out["lr"])
    out["score_z_rms"] = float(np.sqrt(np.mean(z**2)))  # 1 if the score test is calibrated
    out["score_z_mean"] = float(np.mean(z))  # 0 if k is not biased
    out["lr_mean"] = float(np.mean(lrs))  # 1 if the likelihood ratio is chi-square(1)
    out["fraction_above_chi2_1_90"] = float(np.mean(lrs > 2.706))  # 0.10 expected
    return out


def gauge_free_recovery(hc, truth_delta: np.ndarray, lens_centres: np.ndarray) -> dict:
    """Recovery error of the refined head with the rigid head motion projected out (in the
    prior's metric), judged against the covariance of that projection: the raw marginal sigmas
    are dominated by the rigid motion's prior (1/sqrt(6) of the per-lens prior), which no
    ceiling campaign can see, so error/sigma against them is a weak check."""
    G = rigid_basis(lens_centres)
    W = np.diag(1.0 / hc.prior_sigma**2)
    Pi = np.eye(166) - G @ np.linalg.solve(G.T @ W @ G, G.T @ W)
    e = Pi @ (hc.change - truth_delta)
    d = Pi @ truth_delta
    C = Pi @ hc.covariance @ Pi.T
    sig = np.sqrt(np.maximum(np.diag(C), 0.0))
    z = e / sig
    lam, U = np.linalg.eigh(0.5 * (C + C.T))
    keep = lam > 1e-9 * lam.max()
    chi2 = float(np.sum((U[:, keep].T @ e) ** 2 / lam[keep]))
    dof = int(keep.sum())

    def norm(v, sl):
        return float(np.linalg.norm(v[sl]))

    lens, rot = slice(0, 18), slice(18, 36)
    return {
        "max_abs_z": float(np.max(np.abs(z))),
        "n_above_3_sigma": int(np.sum(np.abs(z) > 3)),
        "chi2": chi2,
        "dof": dof,
        "p_value": float(sps.chi2.sf(chi2, dof)),
        "lens_error_max_um": 1e6 * float(np.max(np.abs(e[lens]))),
        "lens_sigma_median_um": 1e6 * float(np.median(sig[lens])),
        "lens_sigma_max_um": 1e6 * float(np.max(sig[lens])),
        "rotation_error_max_mrad": 1e3 * float(np.max(np.abs(e[rot]))),
        "rotation_sigma_median_mrad": 1e3 * float(np.median(sig[rot])),
        "lens_unrecovered_fraction": norm(e, lens) / norm(d, lens) if norm(d, lens) else None,
        "rotation_unrecovered_fraction": norm(e, rot) / norm(d, rot) if norm(d, rot) else None,
    }


PREVIOUS = "refined, previous first pass (30-iteration warm start, Cauchy first joint pass)"


def part_c(args) -> dict:
    work = Path(tempfile.mkdtemp(prefix="bench-beyond-"))
    say(f"C: goniometer campaign (step {args.gonio_step} deg), intrinsics")
    gsim = simulate_goniometer(GoniometerOptions(step_deg=args.gonio_step, seed=args.seed))
    write_goniometer_datasets(gsim, work / "gonio", "bench-gonio", overwrite=True)
    gdata = GoniometerData(
        gsim.view, gsim.azimuth, gsim.elevation, gsim.distance, gsim.uv, gsim.sem
    )
    t0 = time.perf_counter()
    intr = calibrate_intrinsics(gdata, nominal_head(), IntrinsicsOptions())
    gonio_head = intr.head
    say(f"C: intrinsics in {time.perf_counter() - t0:.0f} s")
    layout = CeilingLayout(n_rows=args.rows, strips_per_row=args.strips)
    out = {"intrinsics_s": time.perf_counter() - t0}
    for label, change in (
        ("changed", HeadChange(args.lens_shift, args.rotation, seed=args.change_seed)),
        ("unchanged", HeadChange()),
    ):
        common = {
            "layout": layout,
            "seed": args.seed,
            "n_bar_positions": args.positions,
            "true_head_path": str(work / "gonio" / "truth"),
            "head_change": change,
        }
        say(f"C: {label} head: simulating")
        camp = simulate_static(StaticOptions(**common))
        val = simulate_static(StaticOptions(kind="validation", n_random_poses=args.poses, **common))
        # the change is judged against the true change itself: the goniometer head is not the
        # true pinhole model (its tables and K' absorb the distortion), so refined - goniometer
        # must equal changed truth - truth
        before = model_from_geometry(camp.true_geometry)
        truth_delta = tangent_change(before, camp.true_pinhole)
        reference = changed_head(gonio_head, change) if change.active else gonio_head
        rows = {}
        heads = [("goniometer head with the true change (reference)", reference, False)]
        if change.active:
            heads.append(("stale goniometer head", gonio_head, False))
        heads.append(("refined from the goniometer head", gonio_head, True))
        if args.previous_first_pass and change.active:
            heads.append((PREVIOUS, gonio_head, True))
        for name, head, refine in heads:
            say(f"C: {label}: {name}")
            options = CalibrationOptions(refine_head=refine)
            if name == PREVIOUS:
                options = CalibrationOptions(
                    refine_head=True, head_warm_start_max_iterations=30, head_widen_first_pass=False
                )
            r, wall, cpu = timed_calibrate(campaign_data(camp, head), options)
            use = r.head if refine else head
            row = {
                **summary(r),
                "validation": validate(val, use, r, camp.true_leds),
                "wall_s": wall,
                "cpu_s": cpu,
            }
            if name == PREVIOUS:
                new = rows["refined from the goniometer head"]
                row["same_solution"] = {
                    "head_change_difference_over_sigma_max": float(
                        np.max(
                            np.abs(np.array(new["head_change"]) - r.head_change.change)
                            / r.head_change.posterior_sigma
                        )
                    ),
                    "led_difference_max_um": 1e6 * float(np.max(np.abs(new["leds"] - r.leds))),
                    "final_cost": r.summary.final_error,
                    "final_cost_new": new["final_cost"],
                    "n_used": r.summary.n_used,
                    "n_used_new": new["n_used"],
                }
            if refine:
                row["head_change"] = r.head_change.change.tolist()
                row["leds"] = r.leds
                row["final_cost"] = r.summary.final_error
                row["n_used"] = r.summary.n_used
                hc = r.head_change
                err = (hc.change - truth_delta) / hc.posterior_sigma
                n = len(err)
                row["recovery"] = {
                    "max_abs_error_over_sigma": float(np.max(np.abs(err))),
                    "n_above_3_sigma": int(np.sum(np.abs(err) > 3)),
                    "n_parameters": n,
                    "expected_above_3_sigma_if_gaussian": 0.0027 * n,
                    "lens_error_max_um": 1e6 * float(np.max(np.abs(hc.change - truth_delta)[:18])),
                    "rotation_error_max_mrad": 1e3
                    * float(np.max(np.abs(hc.change - truth_delta)[18:36])),
                    "lens_posterior_sigma_median_um": 1e6
                    * float(np.median(hc.posterior_sigma[:18])),
                    "rotation_posterior_sigma_median_mrad": 1e3
                    * float(np.median(hc.posterior_sigma[18:36])),
                }
                row["recovery_gauge_free"] = gauge_free_recovery(
                    hc, truth_delta, gonio_head.lens_centres
                )
                row["significance"] = {k: v for k, v in hc.to_dict().items() if k != "parameters"}
                row["frame_rotation_removed_urad"] = [1e6 * float(x) for x in hc.frame_rotation_rad]
            rows[name] = row
        for row in rows.values():
            row.pop("leds", None)
        ref = rows[heads[0][0]]["validation"]
        refined = rows["refined from the goniometer head"]["validation"]
        out[label] = {
            "rows": rows,
            "refined_over_reference": {
                f"{v}_{k}": refined[v][k] / ref[v][k]
                for v in ("raw", "aligned")
                for k in (
                    "pos_max_mm",
                    "pos_rms_mm",
                    "rot_max_deg",
                    "rot_rms_deg",
                    "rot_max_demeaned_deg",
                    "rot_rms_demeaned_deg",
                )
            },
            "true_change": change.to_dict(),
        }
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--part", nargs="+", default=["A", "B", "C"], choices=["A", "B", "C"])
    p.add_argument("--seed", type=int, default=11)
    p.add_argument("--rows", type=int, default=35)
    p.add_argument("--strips", type=int, default=10)
    p.add_argument("--positions", type=int, default=22)
    p.add_argument("--poses", type=int, default=1000, help="validation poses")
    p.add_argument("--led-k", type=float, default=1.2e-3)
    p.add_argument("--led-k-spread", type=float, default=0.0)
    p.add_argument("--led-normal", type=float, default=0.0)
    p.add_argument("--far-seeds", type=int, nargs="+", default=list(range(201, 221)))
    p.add_argument("--far-rows", type=int, default=14)
    p.add_argument("--far-strips", type=int, default=4)
    p.add_argument("--gonio-step", type=float, default=0.1)
    p.add_argument("--lens-shift", type=float, default=50e-6)
    p.add_argument("--rotation", type=float, default=0.5e-3)
    p.add_argument("--change-seed", type=int, default=11)
    p.add_argument(
        "--previous-first-pass",
        action="store_true",
        help="C: also refine the changed head as before (a 30-iteration point-LED warm start, "
        "the first joint pass with the Cauchy kernel): the run time side by side",
    )
    p.add_argument("--json", help="write the figures here")
    args = p.parse_args()
    t0 = time.perf_counter()
    out = {"args": vars(args)}
    if "A" in args.part:
        out["A"] = part_a(args)
    if "B" in args.part:
        out["B"] = part_b(args)
    if "C" in args.part:
        out["C"] = part_c(args)
    out["total_s"] = time.perf_counter() - t0
    text = json.dumps(out, indent=1, default=float)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
