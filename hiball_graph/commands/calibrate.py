"""``hiball calibrate DATASET -o DIR``: ceiling calibration by bundle adjustment.

Reads a campaign dataset (DATASET or DATASET/measurements), checks it for plausibility
(``hiball_graph.plausibility``: pose guesses in the room and consistent with their sightings,
bar lengths, sigmas, enough bar positions; refused before solving, exit 2), calibrates, and
writes into DIR: ceiling.csv (led_id,x,y,z,sx,sy,sz in m, world frame; with ``--led-model``
other than point, the non-point coefficients k, sk too), with ``--refine-head`` the refined
head.json, ceiling_shape_sigma.csv
(same map, sigma of the shape after a rigid fit), ceiling_covariance.csv (per LED: campaign
poses that saw it, full shape and world covariances), report.json (docs/calibration_report.md),
PNG plots, calibration.rrd (rerun, with its review layout) and ceiling.ply (LED ids and sigmas
as vertex properties). ``--spawn`` / ``--connect [URL]`` stream the recording to a rerun viewer
while the solver runs.

A calibration that is not usable writes its report, plots and recording but no map (ceiling.csv,
ceiling_shape_sigma.csv, ceiling_covariance.csv, ceiling.ply) unless ``--force``, which writes
them with every covariance multiplied by max(1, whitened residual RMS)² (the measured misfit) and
``"usable": false`` in report.json; exit 1 either way. A solve that fails (a non-finite cost, an
indeterminate system that removing sightings does not cure) writes report.json with the reason,
exit 1. ``--validate DATASET``: that dataset's poses solved on the new map (held out: the grade
uses its bar metric and residuals; its truth, when beside it, only for the report).
DIR is written whole at the end (``hiball_graph.output``). Compares with the truth in
DATASET/../truth or --truth when present (report only; the estimator never sees it).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from contextlib import ExitStack
from pathlib import Path

import numpy as np

from hiball_graph.commands.common import (
    add_live_arguments,
    add_output_arguments,
    live_viewer,
    print_warnings,
    progress_printer,
)

HELP = "calibrate the ceiling LEDs of a static bar campaign (bundle adjustment)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dataset", help="campaign dataset directory (or its parent with measurements/)")
    add_output_arguments(
        p,
        "ceiling.csv, ceiling_shape_sigma.csv, ceiling_covariance.csv, report.json, plots, "
        "calibration.rrd, ceiling.ply",
    )
    p.add_argument(
        "--bar",
        choices=("free", "constrained", "off"),
        default="free",
        help="free: poses free, the bar sets the scale; constrained: station transforms shared "
        "by all bar positions (thesis eq. 4.26); off: bar unused",
    )
    p.add_argument(
        "--optimizer", choices=("dogleg", "lm"), default="dogleg", help="non-linear solver"
    )
    p.add_argument(
        "--robust",
        choices=("none", "huber", "cauchy", "geman-mcclure"),
        default="cauchy",
        help="robust kernel of the first solve (cauchy and geman-mcclure redescend); the "
        "later passes are plain least squares",
    )
    p.add_argument(
        "--robust-threshold", type=float, default=3.0, help="robust kernel threshold k, in sigma"
    )
    p.add_argument(
        "--gate-sigma",
        type=float,
        default=5.0,
        help="hold out of the first solve sightings this many installation sigmas from their "
        "prediction at the initial guess (0: no gate; re-admitted when they fit)",
    )
    p.add_argument(
        "--reject-sigma",
        type=float,
        default=4.0,
        help="after each pass keep the sightings within this whitened residual (re-admitting "
        "those that fit again) and solve again until the set is stable (0: off)",
    )
    p.add_argument(
        "--frame",
        choices=("nominal", "thesis"),
        default="nominal",
        help="world frame of the map: nominal (the rigid fit onto the nominal map, every LED "
        "alike) or thesis (LED 0, first row and column)",
    )
    p.add_argument(
        "--bar-play-mm",
        type=float,
        default=0.03,
        help="the bar's translation play per placement, peak to peak, mm (thesis §5.2)",
    )
    p.add_argument(
        "--validate",
        metavar="DATASET",
        help="held-out campaign or validation dataset solved on the new map for the grade "
        "(default: none)",
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="write the map even when the calibration is not usable (covariances inflated by "
        "the misfit; report says not usable)",
    )
    p.add_argument(
        "--gauge",
        choices=("led-priors", "first-pose"),
        default="led-priors",
        help="how the gauge is fixed: priors on the nominal LEDs, or the first pose held",
    )
    p.add_argument(
        "--covariance",
        choices=("schur", "gtsam", "none"),
        default="schur",
        help="LED marginal covariances: Schur complement, gtsam.Marginals, or none",
    )
    p.add_argument(
        "--max-iterations", type=int, default=100, help="iterations per solve pass at most"
    )
    p.add_argument(
        "--head",
        metavar="FILE",
        help="head-model JSON to use (default: the dataset's head.json)",
    )
    p.add_argument(
        "--led-model",
        choices=("point", "shared", "strip", "led"),
        default="point",
        help="LEDs that are not points (docs/led_model.md): a coefficient k (m) per group moves "
        "each LED's apparent point toward the viewer; one shared by all LEDs, one per strip, one "
        "per LED, or none (point LEDs). The map then carries k, sk columns",
    )
    p.add_argument(
        "--keep-led-model",
        action="store_true",
        help="keep the --led-model fit even when its likelihood-ratio test does not show "
        "non-point LEDs (by default the map then keeps point LEDs, k = 0, and the report gives "
        "the fitted k and its sigma)",
    )
    p.add_argument(
        "--led-prior-m",
        type=float,
        default=0.01,
        help="1-sigma (m) of each non-point coefficient's prior, mean 0",
    )
    p.add_argument(
        "--refine-head",
        action="store_true",
        help="refine the head's lens centres, sensor rotations and per-view intrinsics with the "
        "ceiling (correction tables held), the head given as a prior; writes the refined "
        "head.json and the change of each parameter (docs/head_refinement.md)",
    )
    p.add_argument(
        "--head-prior",
        nargs=5,
        type=float,
        metavar=("LENS_M", "ROT_RAD", "FOCAL_REL", "SKEW", "PRINCIPAL"),
        default=(1e-4, 1e-3, 1e-4, 1e-4, 1e-4),
        help="--refine-head: 1-sigma of how much the head may have changed since it was "
        "calibrated: lens centres (m), sensor rotations (rad), focal lengths (relative), skew "
        "and principal point (sensor units)",
    )
    p.add_argument(
        "--truth", help="truth dataset to compare with (default: DATASET/../truth if present)"
    )
    p.add_argument("--no-plots", action="store_true", help="do not write PNG plots")
    p.add_argument("--no-rrd", action="store_true", help="do not write calibration.rrd")
    add_live_arguments(p)


def _write_ceiling_csv(path: Path, leds: np.ndarray, sigma: np.ndarray, result=None) -> None:
    """A map file; with a non-point LED model (``result.led_k``) its k, sk columns too."""
    from hiball_graph.dataset import write_ceiling_csv

    k = sk = None
    if result is not None and result.led_k is not None and result.led_groups is not None:
        k = result.led_k
        prior = result.options.led_coefficient_prior_m
        sk = prior if result.led_k_sigma is None else result.led_k_sigma
        sk = np.where(np.isfinite(sk), np.maximum(sk, 1e-15), prior)
        sk = np.broadcast_to(sk, k.shape)
    write_ceiling_csv(path, np.arange(len(leds)), leds, sigma, k, sk)


def written_uncertainty(result) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    """(world sigma (n, 3), shape sigma (n, 3), world cov (n, 3, 3), shape cov (n, 3, 3), the
    inflation k) as written. A world sigma is never below the LED's shape sigma (in the thesis
    frame LED 0 is the origin by definition, exactly 0: what it is relative to the other LEDs
    is its shape sigma), and a world covariance that is not positive definite (that LED 0) is
    written as the shape covariance; unseen LEDs keep the prior in both. A result that is not
    usable (written with --force only) has every covariance multiplied by k² = max(1,
    whitened RMS)²: the measured misfit, a floor on how much the sigmas understate."""
    k = 1.0 if result.summary.usable else max(1.0, float(result.summary.whitened_rms))
    shape_cov = np.where(np.isfinite(result.led_cov_shape), result.led_cov_shape, result.led_cov)
    world_sig = np.maximum(result.led_sigma, result.led_sigma_shape) * k
    shape_sig = result.led_sigma_shape * k
    pd = np.all(np.linalg.eigvalsh(result.led_cov) > 0, axis=1)
    world_cov = np.where(pd[:, None, None], result.led_cov, shape_cov)
    return world_sig, shape_sig, world_cov * k**2, shape_cov * k**2, k


def run(args: argparse.Namespace) -> int:
    from hiball_graph.calibration.problem import campaign_from_dataset
    from hiball_graph.calibration.solve import CalibrationFailed, CalibrationOptions, calibrate
    from hiball_graph.dataset import load_dataset, resolve_dataset, truth_dataset
    from hiball_graph.inputs import head_for
    from hiball_graph.output import prepare_output
    from hiball_graph.plausibility import campaign_findings, refuse_or_warnings

    t_start = time.perf_counter()
    say = progress_printer(args)
    if not args.bar_play_mm >= 0:
        raise ValueError(f"--bar-play-mm {args.bar_play_mm}: a play is >= 0 mm")
    if not args.gate_sigma >= 0:
        raise ValueError(f"--gate-sigma {args.gate_sigma}: a gate is >= 0 (0: no gate)")
    mdir, truth_path = resolve_dataset(args.dataset, args.truth)
    inputs = [mdir, truth_path, args.head]
    held_out = None
    if args.validate:
        held_out = resolve_dataset(args.validate)
        inputs += list(held_out)
    target = prepare_output(args.out, "calibrate", overwrite=args.overwrite, inputs=inputs)
    live = live_viewer(args)
    dataset = load_dataset(mdir, expected_kind=("campaign", "validation"))
    head, head_source = head_for(args.head, dataset)
    if args.refine_head and (head.model != "revised" or np.any(head.roll != 0.0)):
        raise ValueError(
            f"{head_source}, field 'model': --refine-head refines a revised-model head (no "
            f"per-view roll); this one is {head.model!r}"
        )
    data = campaign_from_dataset(dataset, head=head)
    warnings = print_warnings(
        "calibrate", refuse_or_warnings(campaign_findings(data, bar=args.bar != "off"))
    )
    if held_out is not None:  # read and checked before any solve
        ho_ds = load_dataset(held_out[0], expected_kind=("campaign", "validation"))
        held_out = (ho_ds, truth_dataset(held_out[1], ho_ds) if held_out[1] else None)
    options = CalibrationOptions(
        bar=args.bar,
        optimizer=args.optimizer,
        robust=args.robust,
        robust_threshold=args.robust_threshold,
        gate_sigma=args.gate_sigma,
        reject_sigma=args.reject_sigma,
        gauge=args.gauge,
        frame=args.frame,
        bar_play_m=args.bar_play_mm * 1e-3,
        covariance=args.covariance,
        max_iterations=args.max_iterations,
        led_model=args.led_model,
        led_model_select=not args.keep_led_model,
        led_coefficient_prior_m=args.led_prior_m,
        refine_head=args.refine_head,
        head_prior_lens_m=args.head_prior[0],
        head_prior_rotation_rad=args.head_prior[1],
        head_prior_focal_rel=args.head_prior[2],
        head_prior_skew=args.head_prior[3],
        head_prior_principal=args.head_prior[4],
    )
    say(
        f"calibrate: {mdir}: {data.n_poses} poses, {data.n_sightings} sightings, "
        f"{data.n_leds} LEDs; bar {args.bar}, {args.optimizer}; LEDs {args.led_model}"
        + ("; head refined" if args.refine_head else "")
    )
    detail = progress_printer(args, detail=True)
    last = {"stage": None}

    def progress(stage: str, it: int, cost: float) -> None:
        # "solve N" stages carry an iteration's cost; any other stage is a notice
        line = f"{stage} iteration {it}: cost {cost:.8g}" if stage.startswith("solve ") else stage
        if stage != last["stage"]:
            last["stage"] = stage
            say(line)
        else:
            detail(line)

    with ExitStack() as stack:
        recorder = None
        if live is not None or not args.no_rrd:
            from hiball_graph.viz.calibration import CalibrationRecorder, calibration_blueprint
            from hiball_graph.viz.recording import Recording

            recording = stack.enter_context(
                Recording("hiball-calibration", calibration_blueprint(), live, not args.no_rrd)
            )
            recorder = CalibrationRecorder(recording)
            recorder.start(data)
            if live is not None:
                say(f"streaming to the rerun viewer at {live.url}")

        def progress_and_record(stage: str, it: int, cost: float) -> None:
            progress(stage, it, cost)
            if recorder is not None:
                recorder.progress(stage, it, cost)

        report_inputs = {
            "dataset": str(mdir),
            "dataset_id": dataset.dataset_id,
            "head": head_source,
            "truth": None if truth_path is None else str(truth_path),
            "validate": None if held_out is None else str(held_out[0]),
        }
        try:
            result = calibrate(data, options, progress_and_record)
        except CalibrationFailed as failure:
            return _failed(target, inputs, data, options, failure, report_inputs, warnings, say)
        report = _write(
            args,
            target,
            inputs,
            data,
            result,
            dataset,
            truth_path,
            report_inputs,
            warnings,
            t_start,
            say,
            recorder,
            held_out,
            head,
        )
    return _finish(args, target, result, report)


def _failed(target, inputs, data, options, failure, report_inputs, warnings, say) -> int:
    """A calibration that could not finish: report.json with the reason, exit 1."""
    from hiball_graph.calibration.report import failure_report
    from hiball_graph.fileio import atomic_write_text
    from hiball_graph.output import writing

    report = failure_report(data, options, failure, report_inputs)
    report["input_warnings"] = warnings
    say(f"writing {target.path}")
    with writing(target, inputs) as tmp:
        atomic_write_text(tmp / "report.json", json.dumps(report, indent=1, default=float) + "\n")
    print(f"grade D: the calibration failed: {failure.reason}")
    print(f"  written to {target.path}/ (report.json)")
    print(f"hiball calibrate: solver failed: {failure.reason}", file=sys.stderr)
    return 1


def _held_out(loaded, head, result, say) -> dict:
    """The held-out validation (``--validate``: its dataset and truth or None) on the new map:
    the grade's figures, and the truth's pose errors for the report when a truth is there."""
    from hiball_graph.calibration.report import held_out_fields
    from hiball_graph.validation import MIN_LED_POSES
    from hiball_graph.validation_report import validate_map

    ds, truth = loaded
    shape = np.where(np.isfinite(result.led_cov_shape), result.led_cov_shape, result.led_cov)
    rep = validate_map(
        ds,
        head,
        np.arange(len(result.leds)),
        result.leds,
        map_cov=shape,
        led_n_poses=result.led_n_poses,
        min_led_poses=MIN_LED_POSES,
        truth=truth,
        names={"map": "the new map", "head": "as calibrated", "truth": "beside it"},
        progress=say,
    ).report
    out = held_out_fields(rep)
    if "pose_errors" in rep:  # report only: the grade never uses truth
        pe = rep["pose_errors"]["position_error_m"]
        out["truth_position_max_mm"] = 1e3 * pe["max"]
        out["truth_position_rms_mm"] = 1e3 * pe["rms"]
    return out


def _write(
    args,
    target,
    inputs,
    data,
    result,
    dataset,
    truth_path,
    report_inputs,
    warnings,
    t_start,
    say,
    recorder,
    held_out=None,
    head=None,
) -> dict:
    """Report, review, plots, PLY and the recording (and the map files when usable or forced),
    written into DIR; returns the report."""
    from hiball_graph.calibration.evaluation import compare_to_truth, load_truth
    from hiball_graph.calibration.metrics import per_view_rms
    from hiball_graph.calibration.report import build_report
    from hiball_graph.calibration.review import review
    from hiball_graph.fileio import atomic_write_text
    from hiball_graph.output import writing

    comparison = None
    if truth_path is not None:
        comparison = compare_to_truth(result, data, load_truth(truth_path, dataset))
    ho = _held_out(held_out, head, result, say) if held_out is not None else None
    report = build_report(data, result, comparison, report_inputs, ho)
    report["input_warnings"] = warnings
    write_map = result.summary.usable or args.force
    world_sig, shape_sig, world_cov, shape_cov, k = written_uncertainty(result)
    report["map_written"] = {
        "written": bool(write_map),
        "why": "usable"
        if result.summary.usable
        else (
            f"--force: not usable; covariances multiplied by {k:.3g}²"
            if write_map
            else "not usable: no map without --force"
        ),
        "covariance_inflation": k,
    }

    rv = review(data, result)
    report["review"] = review_fields(data, result, rv)
    if recorder is not None:
        recorder.result(data, result, rv)
    say(f"writing {target.path}")
    from hiball_graph.viz import calibration as vc

    with writing(target, inputs) as tmp:
        if write_map:
            from hiball_graph.dataset import write_ceiling_covariance_csv

            ids = np.arange(len(result.leds))
            _write_ceiling_csv(tmp / "ceiling.csv", result.leds, world_sig, result)
            _write_ceiling_csv(tmp / "ceiling_shape_sigma.csv", result.leds, shape_sig, result)
            write_ceiling_covariance_csv(
                tmp / "ceiling_covariance.csv", ids, result.led_n_poses, shape_cov, world_cov
            )
            vc.write_ply(tmp / "ceiling.ply", result.leds, world_sig, result.led_seen, shape_sig)
            if result.head is not None:  # the refined head goes with the map it was solved with
                from hiball_graph.head import save_head

                save_head(result.head, tmp / "head.json")
        if not args.no_plots:
            views = per_view_rms(data, np.nan_to_num(result.residuals), result.used)
            vc.plot_residual_histogram(rv, tmp / "residual_histogram.png")
            vc.plot_residual_review(
                rv,
                result.leds,
                data.pose_index,
                data.led_id,
                data.sighting_ids,
                tmp / "residual_review.png",
            )
            vc.plot_per_view_rms(rv, [d["rms_urad"] for d in views], tmp / "per_view_rms.png")
            vc.plot_per_pose_rms(rv, data.bar_position, tmp / "per_pose_rms.png")
            vc.plot_led_sigma_map(
                result.leds, result.led_sigma, result.led_seen, tmp / "led_sigma_z.png"
            )
            vc.plot_cost(
                [(r.solve_pass, r.iteration, r.error) for r in result.history], tmp / "cost.png"
            )
            if result.led_tests is not None:
                from hiball_graph.viz.led_model import plot_nonpoint_residuals

                plot_nonpoint_residuals(result.led_tests, tmp / "led_model_residuals.png")
            if comparison and "_aligned_errors_m" in comparison:
                seen = result.led_seen & np.all(
                    np.isfinite(comparison["_aligned_errors_m"]), axis=1
                )
                vc.plot_truth_error_map(
                    result.leds, comparison["_aligned_errors_m"], seen, tmp / "truth_error_map.png"
                )
        if not args.no_rrd:
            recorder.recording.save(tmp / "calibration.rrd")
        report["runtime_s"]["command_total"] = time.perf_counter() - t_start
        atomic_write_text(tmp / "report.json", json.dumps(report, indent=1, default=float) + "\n")
    return report


def review_fields(data, result, rv, n: int = 20) -> dict:
    """report.json "review": the worst sightings and LEDs (docs/calibration_report.md)."""
    worst = rv.worst_sightings(n)
    leds = rv.worst_leds(n)
    return {
        "worst_sightings": [
            {
                "sighting_id": int(data.sighting_ids[k]),
                "pose_id": int(data.pose_ids[data.pose_index[k]]),
                "led_id": int(data.led_id[k]),
                "view": int(data.view[k]),
                "whitened_norm": float(rv.norm[k]),
                "whitened_uv": [float(x) for x in rv.whitened[k]],
                "used": bool(rv.used[k]),
                "reason": rv.reason[k],
            }
            for k in worst
        ],
        "worst_leds": [
            {
                "led_id": int(j),
                "whitened_rms_all": float(rv.led_rms_all[j]),
                "max_whitened_norm": float(rv.led_max_norm[j]),
                "n_used": int(rv.led_n[j]),
                "n_rejected": int(rv.led_rejected[j]),
            }
            for j in leds
        ],
        "per_pose_whitened_rms": [None if not np.isfinite(x) else float(x) for x in rv.pose_rms],
    }


def _finish(args, target, result, report: dict) -> int:
    from hiball_graph.calibration.report import human_summary

    print(human_summary(report))
    maps = (
        "ceiling.csv, ceiling_shape_sigma.csv, ceiling_covariance.csv, ceiling.ply, "
        if report["map_written"]["written"]
        else "no map: not usable (--force writes it), "
    )
    print(
        f"  written to {target.path}/ ({maps}report.json"
        f"{', head.json' if result.head is not None and report['map_written']['written'] else ''}"
        f"{'' if args.no_plots else ', *.png'}"
        f"{'' if args.no_rrd else ', calibration.rrd'})"
    )
    if not result.summary.usable:
        why = "; ".join(result.summary.reasons) or "see report.json"
        print(f"hiball calibrate: not usable: {why}", file=sys.stderr)
    return 0 if result.summary.usable else 1
